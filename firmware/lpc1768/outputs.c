#include "outputs.h"

#include "../core/board.h"
#include "regs.h"

#define P0_26 (1u << 26)
#define P2_4 (1u << 4)
#define P2_5 (1u << 5)

void outputs_force_zero(void)
{
    /* Pull-down first (PINMODE 11): from reset the pins are inputs with their pull-ups on,
       which lift a regulator's input into its working range. Then output low, then GPIO
       function: the DAC pin reads 0 V too (an idle DAC keeps its last value). */
    PINMODE1 |= 3u << 20;
    PINMODE4 |= (3u << 8) | (3u << 10);
    FIO0CLR = P0_26;
    FIO2CLR = P2_4 | P2_5;
    FIO0DIR |= P0_26;
    FIO2DIR |= P2_4 | P2_5;
    PINSEL1 &= ~(3u << 20);
    PINSEL4 &= ~((3u << 8) | (3u << 10));
}

void outputs_init(void)
{
    /* PWM1 at PCLK = CCLK (set in clock_init), single-edge, period MR0. */
    PCONP |= PCONP_PWM1;
    PWM1TCR = PWMTCR_RESET;
    PWM1PR = 0;
    PWM1MR0 = PWM_PERIOD_COUNTS;
    PWM1MR5 = 0;
    PWM1MR6 = 0;
    PWM1MCR = PWMMCR_MR0R;
    PWM1LER = (1u << 0) | (1u << 5) | (1u << 6);
    PWM1PCR = (1u << 13) | (1u << 14); /* PWMENA5, PWMENA6 */
    PWM1TCR = PWMTCR_ENABLE | PWMTCR_PWM;
    /* DAC at 0 (PCLK = CCLK / 4, the reset default, is within its limit). */
    DACR = 0;
    /* Hand the pins over: P0.26 function 10 (AOUT), P2.4/P2.5 function 01 (PWM1.5/1.6),
       neither pull-up nor pull-down (PINMODE 10). */
    PINMODE1 = (PINMODE1 & ~(3u << 20)) | (2u << 20);
    PINSEL1 = (PINSEL1 & ~(3u << 20)) | (2u << 20);
    PINMODE4 = (PINMODE4 & ~((3u << 8) | (3u << 10))) | (2u << 8) | (2u << 10);
    PINSEL4 = (PINSEL4 & ~((3u << 8) | (3u << 10))) | (1u << 8) | (1u << 10);
}

/* The match registers are shadows: what reaches the pins needs the PWM powered, counting
   (its counter moves between two reads, one count per CPU clock), in PWM mode with both
   outputs enabled, and the three pins on their output functions. */
static bool outputs_running(void)
{
    uint32_t before = PWM1TC;
    bool configured = (PCONP & PCONP_PWM1) &&
                      (PWM1TCR & (PWMTCR_ENABLE | PWMTCR_RESET | PWMTCR_PWM)) ==
                          (PWMTCR_ENABLE | PWMTCR_PWM) &&
                      (PWM1PCR & ((1u << 13) | (1u << 14))) == ((1u << 13) | (1u << 14)) &&
                      PWM1MR0 == PWM_PERIOD_COUNTS &&
                      (PINSEL4 & ((3u << 8) | (3u << 10))) == ((1u << 8) | (1u << 10)) &&
                      (PINSEL1 & (3u << 20)) == (2u << 20);
    return configured && PWM1TC != before;
}

/* A match at or past MR0 never falls: full scale is continuously high. */
static uint32_t pwm_match(uint16_t mv)
{
    uint32_t counts = board_mv_to_counts(mv, PWM_PERIOD_COUNTS);
    return counts >= PWM_PERIOD_COUNTS ? PWM_PERIOD_COUNTS + 1u : counts;
}

bool outputs_set(const uint16_t mv[3])
{
    uint32_t dac = board_mv_to_counts(mv[0], DAC_FULL_COUNTS);
    uint32_t pwm1 = pwm_match(mv[1]);
    uint32_t pwm2 = pwm_match(mv[2]);
    DACR = dac << 6; /* VALUE in bits 15:6, BIAS 0 (1 us settling) */
    PWM1MR6 = pwm1;  /* channel 1 on PWM1.6 (p21) */
    PWM1MR5 = pwm2;  /* channel 2 on PWM1.5 (p22) */
    PWM1LER = (1u << 5) | (1u << 6); /* take effect at the next period */
    /* Read back: a register that did not take its value, or an output stage that is not
       running, is an INTERNAL fault. */
    return ((DACR >> 6) & 0x3FFu) == dac && PWM1MR6 == pwm1 && PWM1MR5 == pwm2 &&
           outputs_running();
}
