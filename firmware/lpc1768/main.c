/* The LPC1768 layer: clocks, UART0 (the mbed's USB serial), the outputs, the 1 kHz
   watchdog tick, the hardware watchdog backstop and the reset reason, around the core.

   Contexts: the main loop moves received bytes into the core with interrupts off (a frame
   takes tens of microseconds); SysTick (1 kHz) runs the core's watchdog, so a main loop
   stuck anywhere still vents on time; UART0's interrupt only moves bytes between the FIFOs
   and two ring buffers. The hardware watchdog (WDT, 0.5 s) is fed by the main loop only, and
   only when SysTick has ticked since the last feed: a main loop that hangs, or a tick that
   stopped, is reset, and the board boots TRIPPED with POWER_ON | INTERNAL. */
#include <stdbool.h>
#include <stdint.h>

#include "../core/board.h"
#include "outputs.h"
#include "regs.h"

#define CCLK_HZ 96000000u
#define HW_WATCHDOG_US 500000u /* WDCLK = IRC 4 MHz / 4 = 1 MHz: one count per microsecond */
/* A conversion takes 65 ADC clocks (5.4 us at 12 MHz); a round of three, 16 us: this bounds
   the wait for a fresh sample well above that at any clock, and below a millisecond. */
#define ADC_SPIN_LIMIT 2000u

static inline void irq_off(void) { __asm volatile("cpsid i" ::: "memory"); }
static inline void irq_on(void) { __asm volatile("cpsie i" ::: "memory"); }

/* -- clocks: 12 MHz crystal, PLL0 x24 / 1 -> 288 MHz, / 3 -> 96 MHz -------------------- */

static void pll0_feed(void)
{
    PLL0FEED = 0xAA;
    PLL0FEED = 0x55;
}

static void clock_init(void)
{
    SCS = SCS_OSCEN; /* main oscillator, 1-20 MHz range */
    while (!(SCS & SCS_OSCSTAT)) {
    }
    FLASHCFG = (FLASHCFG & 0x0FFFu) | (4u << 12); /* 5 CPU clocks per flash access, <= 100 MHz */
    PLL0CON = 0; /* disconnect and disable before changing the source */
    pll0_feed();
    /* Peripheral clocks before PLL0 is enabled (the LPC176x errata asks for this order):
       TIMER1 (bits 5:4), UART0 (7:6) and PWM1 (13:12) at CCLK; the ADC and the DAC keep the
       reset default, CCLK / 4. */
    PCLKSEL0 = (PCLKSEL0 & ~((3u << 4) | (3u << 6) | (3u << 12))) |
               (1u << 4) | (1u << 6) | (1u << 12);
    CLKSRCSEL = 1; /* main oscillator */
    /* FCCO = 2 M FIN / N = 2 x 12 x 12 MHz / 1 = 288 MHz (275..550 MHz) */
    PLL0CFG = (12u - 1u) | ((1u - 1u) << 16);
    pll0_feed();
    PLL0CON = 1; /* enable */
    pll0_feed();
    CCLKCFG = 3u - 1u; /* CCLK = FCCO / 3 = 96 MHz */
    while (!(PLL0STAT & PLL0STAT_PLOCK)) {
    }
    PLL0CON = 3; /* enable and connect */
    pll0_feed();
}

/* -- a free-running microsecond clock: TIMER1 at 1 MHz, widened to 64 bits ------------- */

static uint32_t clock_high, clock_last;

static void us_clock_init(void)
{
    PCONP |= PCONP_TIM1; /* PCLK = CCLK (clock_init) */
    T1PR = CCLK_HZ / 1000000u - 1u;
    T1TCR = 2; /* reset */
    T1TCR = 1; /* run */
}

/* Call with interrupts off (or from SysTick), at least once per 71 minutes. */
static uint64_t now_us(void)
{
    uint32_t tc = T1TC;
    if (tc < clock_last)
        clock_high++;
    clock_last = tc;
    return ((uint64_t)clock_high << 32) | tc;
}

/* -- UART0: 115200 8N1 on P0.2 / P0.3 (the mbed interface chip's virtual COM port) ----- */

#define RX_SIZE 256u /* powers of two */
#define TX_SIZE 512u
static volatile uint8_t rx_ring[RX_SIZE], tx_ring[TX_SIZE];
static volatile uint32_t rx_head, rx_tail, tx_head, tx_tail;

static void uart0_init(void)
{
    PCONP |= PCONP_UART0; /* PCLK = CCLK = 96 MHz (clock_init) */
    PINSEL0 = (PINSEL0 & ~(0xFu << 4)) | (1u << 4) | (1u << 6); /* TXD0, RXD0 */
    /* 96 MHz / (16 x 115200) = 52.08: DL 52 -> 115385 baud, +0.16 % (no fractional divider) */
    U0LCR = 0x83; /* 8N1, divisor latch access */
    U0DLL = 52;
    U0DLM = 0;
    U0FDR = 0x10; /* MULVAL 1, DIVADDVAL 0: fractional divider off */
    U0LCR = 0x03;
    /* FIFOs on and cleared, RX trigger at 1 byte: a short frame (a 9-byte SET_VOLTAGES)
       interrupts at once instead of after the 4-character time-out, so it feeds the
       protocol watchdog when it arrives. */
    U0FCR = 0x07;
    U0IER = IER_RBR;
    NVIC_ISER0 = 1u << IRQ_UART0;
}

/* With the TX FIFO empty (LSR THRE): move up to its 16 bytes from the ring into it, and
   ask for the THRE interrupt only while the ring still holds bytes. */
static void uart0_fill_tx(void)
{
    for (int n = 0; n < 16 && tx_tail != tx_head; n++) {
        U0THR = tx_ring[tx_tail];
        tx_tail = (tx_tail + 1u) & (TX_SIZE - 1u);
    }
    U0IER = tx_tail != tx_head ? IER_RBR | IER_THRE : IER_RBR;
}

void uart0_handler(void)
{
    while (U0LSR & LSR_RDR) {
        uint8_t byte = (uint8_t)U0RBR;
        uint32_t next = (rx_head + 1u) & (RX_SIZE - 1u);
        if (next != rx_tail) { /* full: the byte is lost; the frame's CRC catches it */
            rx_ring[rx_head] = byte;
            rx_head = next;
        }
    }
    if (U0LSR & LSR_THRE)
        uart0_fill_tx();
}

/* -- the core's hardware ----------------------------------------------------------------- */

static bool hal_drive(void *ctx, const uint16_t mv[BOARD_CHANNELS])
{
    (void)ctx;
    if (outputs_set(mv))
        return true;
    /* An output stage that failed may hold its pin anywhere (a stopped PWM freezes high):
       take the pins off it, to GPIO low, until the chip is reset. */
    outputs_force_zero();
    return false;
}

/* Called with interrupts off (main loop) or from SysTick. Drops what does not fit. */
static void hal_send(void *ctx, const uint8_t *bytes, size_t len)
{
    (void)ctx;
    uint32_t free_bytes = (tx_tail - tx_head - 1u) & (TX_SIZE - 1u);
    if (len > free_bytes)
        return; /* whole frames or nothing: a host that stopped reading loses frames */
    for (size_t i = 0; i < len; i++) {
        tx_ring[tx_head] = bytes[i];
        tx_head = (tx_head + 1u) & (TX_SIZE - 1u);
    }
    /* An idle transmitter is started here: the THRE interrupt comes when the FIFO
       becomes empty, and enabling it while the FIFO already is empty need not raise it. */
    if (U0LSR & LSR_THRE)
        uart0_fill_tx();
    else
        U0IER = IER_RBR | IER_THRE;
}

/* -- the regulators' pressure monitors: AD0.0-AD0.2 = P0.23-P0.25 = mbed p15-p17 --------- */

static void adc_init(void)
{
    PCONP |= PCONP_ADC;
    /* PCLK_ADC = CCLK / 4 = 24 MHz (the reset default), CLKDIV 1 -> 12 MHz (<= 13 MHz) */
    PINMODE1 = (PINMODE1 & ~(0x3Fu << 14)) | (0x2Au << 14); /* no pull-up or pull-down */
    PINSEL1 = (PINSEL1 & ~(0x3Fu << 14)) | (0x15u << 14);   /* function 01: AD0.0-AD0.2 */
    /* Burst: channels 0-2 converted one after the other, continuously (65 clocks each). */
    AD0CR = 0x07u | (1u << 8) | ADCR_BURST | ADCR_PDN;
}

/* The next conversion of channel i: reading AD0DR clears its DONE bit, so a read with DONE
   set is a sample not seen before. Bounded: a stopped ADC gives its last result. */
static uint32_t adc_fresh_sample(uint32_t i)
{
    uint32_t data = AD0DR(i);
    for (uint32_t spin = 0; spin < ADC_SPIN_LIMIT && !(data & ADDR_DONE); spin++)
        data = AD0DR(i);
    return (data >> 4) & 0xFFFu;
}

static uint32_t median3(uint32_t a, uint32_t b, uint32_t c)
{
    uint32_t lo = a < b ? a : b, hi = a < b ? b : a;
    return c < lo ? lo : (c > hi ? hi : c);
}

/* This ADC spikes now and then: each monitor is the median of three fresh conversions
   (three burst rounds, about 50 us at the 12 MHz ADC clock). */
static void hal_read_monitors(void *ctx, uint16_t mv[BOARD_CHANNELS])
{
    (void)ctx;
    for (uint32_t i = 0; i < BOARD_CHANNELS; i++)
        (void)AD0DR(i); /* drop what is there: it may be older than the last report */
    uint32_t samples[3][BOARD_CHANNELS];
    for (uint32_t k = 0; k < 3; k++)
        for (uint32_t i = 0; i < BOARD_CHANNELS; i++)
            samples[k][i] = adc_fresh_sample(i);
    for (uint32_t i = 0; i < BOARD_CHANNELS; i++) {
        uint32_t result = median3(samples[0][i], samples[1][i], samples[2][i]);
        mv[i] = (uint16_t)((result * BOARD_FULL_SCALE_MV + 2047u) / 4095u);
    }
}

static const struct board_hal hal = {
    .drive = hal_drive, .send = hal_send, .read_monitors = hal_read_monitors};
static struct board board;

/* -- 1 kHz tick: the protocol watchdog (docs/board-protocol.md section 6) ---------------- */

static volatile uint32_t ticks; /* SysTick interrupts since boot */

void systick_handler(void)
{
    ticks++;
    board_watchdog(&board, now_us()); /* vents at most 1 ms after its deadline */
}

static void systick_init(void)
{
    SYST_RVR = CCLK_HZ / 1000u - 1u;
    SYST_CVR = 0;
    /* SysTick at priority 0, as UART0 (the reset default): neither preempts the other,
       so the TX ring's interrupt enable is never lost between them. */
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu);
    SYST_CSR = 7; /* processor clock, interrupt, enable */
}

/* -- the hardware watchdog backstop and the reset reason --------------------------------- */

static uint16_t reset_faults(void)
{
    uint32_t reason = RSID;
    RSID = RSID_POR | RSID_EXTR | RSID_WDTR | RSID_BODR; /* write 1s to clear */
    /* Reset by the hardware watchdog: the firmware hung. Say so next to POWER_ON. */
    return (uint16_t)(FAULT_POWER_ON | ((reason & RSID_WDTR) ? FAULT_INTERNAL : 0));
}

static void hw_watchdog_init(void)
{
    WDCLKSEL = 0; /* IRC */
    WDTC = HW_WATCHDOG_US;
    WDMOD = WDMOD_WDEN | WDMOD_WDRESET;
    irq_off();
    WDFEED = 0xAA;
    WDFEED = 0x55;
    irq_on();
}

static void hw_watchdog_feed(void)
{
    irq_off(); /* nothing may touch the WDT between the two writes */
    WDFEED = 0xAA;
    WDFEED = 0x55;
    irq_on();
}

int main(void)
{
    uint16_t faults = reset_faults();
    clock_init();
    us_clock_init();
    outputs_init();
    adc_init();
    uart0_init();
    irq_off();
    board_boot(&board, &hal, now_us(), faults);
    irq_on();
    systick_init();
    hw_watchdog_init();
    uint32_t fed_at_tick = ticks;
    for (;;) {
        /* Fed only while the tick runs: with SysTick stopped the protocol watchdog is dead,
           and the WDT must then reset the chip. */
        uint32_t now_tick = ticks;
        if (now_tick != fed_at_tick) {
            fed_at_tick = now_tick;
            hw_watchdog_feed();
        }
        uint8_t chunk[16];
        size_t n = 0;
        while (n < sizeof chunk && rx_tail != rx_head) {
            chunk[n++] = rx_ring[rx_tail];
            rx_tail = (rx_tail + 1u) & (RX_SIZE - 1u);
        }
        if (n) {
            irq_off();
            board_receive(&board, chunk, n, now_us());
            irq_on();
        }
    }
}
