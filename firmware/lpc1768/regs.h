/* The LPC1768 registers this firmware touches, from the LPC176x/5x user manual (UM10360).
   Written for this firmware: addresses and bit positions only. */
#ifndef LABD_LPC1768_REGS_H
#define LABD_LPC1768_REGS_H

#include <stdint.h>

#define REG32(addr) (*(volatile uint32_t *)(addr))

/* System control (chapter 3, 4) */
#define FLASHCFG REG32(0x400FC000u)
#define PLL0CON REG32(0x400FC080u)
#define PLL0CFG REG32(0x400FC084u)
#define PLL0STAT REG32(0x400FC088u)
#define PLL0FEED REG32(0x400FC08Cu)
#define PCONP REG32(0x400FC0C4u)
#define CCLKCFG REG32(0x400FC104u)
#define CLKSRCSEL REG32(0x400FC10Cu)
#define RSID REG32(0x400FC180u)
#define SCS REG32(0x400FC1A0u)
#define PCLKSEL0 REG32(0x400FC1A8u)
#define PCLKSEL1 REG32(0x400FC1ACu)

#define SCS_OSCEN (1u << 5)
#define SCS_OSCSTAT (1u << 6)
#define PLL0STAT_PLOCK (1u << 26)
#define RSID_POR (1u << 0)
#define RSID_EXTR (1u << 1)
#define RSID_WDTR (1u << 2)
#define RSID_BODR (1u << 3)

#define PCONP_TIM1 (1u << 2)
#define PCONP_UART0 (1u << 3)
#define PCONP_PWM1 (1u << 6)
#define PCONP_ADC (1u << 12)

/* Pin connect block (chapter 8) */
#define PINSEL0 REG32(0x4002C000u)
#define PINSEL1 REG32(0x4002C004u)
#define PINSEL4 REG32(0x4002C010u)
#define PINMODE0 REG32(0x4002C040u)
#define PINMODE1 REG32(0x4002C044u)
#define PINMODE4 REG32(0x4002C050u)

/* GPIO (chapter 9) */
#define FIO0DIR REG32(0x2009C000u)
#define FIO0CLR REG32(0x2009C01Cu)
#define FIO2DIR REG32(0x2009C040u)
#define FIO2CLR REG32(0x2009C05Cu)

/* Watchdog (chapter 28): WDCLK = IRC 4 MHz by default, fixed divide by 4 */
#define WDMOD REG32(0x40000000u)
#define WDTC REG32(0x40000004u)
#define WDFEED REG32(0x40000008u)
#define WDCLKSEL REG32(0x40000010u)
#define WDMOD_WDEN (1u << 0)
#define WDMOD_WDRESET (1u << 1)

/* Timer 1 (chapter 21): the free-running microsecond clock */
#define T1TCR REG32(0x40008004u)
#define T1TC REG32(0x40008008u)
#define T1PR REG32(0x4000800Cu)

/* UART0 (chapter 14) */
#define U0RBR REG32(0x4000C000u)
#define U0THR REG32(0x4000C000u)
#define U0DLL REG32(0x4000C000u)
#define U0DLM REG32(0x4000C004u)
#define U0IER REG32(0x4000C004u)
#define U0IIR REG32(0x4000C008u)
#define U0FCR REG32(0x4000C008u)
#define U0LCR REG32(0x4000C00Cu)
#define U0LSR REG32(0x4000C014u)
#define U0FDR REG32(0x4000C028u)
#define LSR_RDR (1u << 0)
#define LSR_THRE (1u << 5)
#define IER_RBR (1u << 0)
#define IER_THRE (1u << 1)

/* PWM1 (chapter 24) */
#define PWM1TCR REG32(0x40018004u)
#define PWM1TC REG32(0x40018008u)
#define PWM1PR REG32(0x4001800Cu)
#define PWM1MCR REG32(0x40018014u)
#define PWM1MR0 REG32(0x40018018u)
#define PWM1MR5 REG32(0x40018044u)
#define PWM1MR6 REG32(0x40018048u)
#define PWM1PCR REG32(0x4001804Cu)
#define PWM1LER REG32(0x40018050u)
#define PWMTCR_ENABLE (1u << 0)
#define PWMTCR_RESET (1u << 1)
#define PWMTCR_PWM (1u << 3)
#define PWMMCR_MR0R (1u << 1)

/* ADC (chapter 29) */
#define AD0CR REG32(0x40034000u)
#define AD0DR(n) REG32(0x40034010u + 4u * (n))
#define ADCR_BURST (1u << 16)
#define ADCR_PDN (1u << 21)
#define ADDR_DONE (1u << 31)

/* DAC (chapter 30) */
#define DACR REG32(0x4008C000u)

/* Cortex-M3 core */
#define SYST_CSR REG32(0xE000E010u)
#define SYST_RVR REG32(0xE000E014u)
#define SYST_CVR REG32(0xE000E018u)
#define NVIC_ISER0 REG32(0xE000E100u)
#define SCB_SHPR3 REG32(0xE000ED20u)
#define IRQ_UART0 5u

#endif
