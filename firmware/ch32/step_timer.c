/* The step timer: TIM3 channel 1 makes the STEP pulses on PA6, its update interrupt runs the
 * planner's step callback (hal.h: hal_motion_start, hal_motion_stop). */
#include "board.h"
#include "ch32_regs.h"
#include "hal.h"
#include "pf_motion.h"

/* TIM3 counts µs. PWM mode 2 puts the STEP pulse at the end of each period, so the update
 * interrupt comes just after a pulse: it counts that step and sets the next period. No preload:
 * the new period applies to the one that has just begun. */
void step_timer_init(void)
{
    RCC_APB1PCENR |= RCC_APB1_TIM3;
    TIM_CTLR1(TIM3_BASE) = TIM_URS; /* only overflows raise the interrupt, not UG */
    TIM_PSC(TIM3_BASE) = TIM3_CLK_HZ / 1000000u - 1u;
    TIM_CHCTLR1(TIM3_BASE) = TIM_OC1M_PWM2;
    TIM_CCER(TIM3_BASE) = TIM_CC1E;
    TIM_DMAINTENR(TIM3_BASE) = TIM_UIE;
    PFIC_IENR(IRQ_TIM3 / 32) = 1u << (IRQ_TIM3 % 32);
}

static void set_period(uint32_t interval_us)
{
    if (interval_us > 65536u) {
        interval_us = 65536u; /* the limits keep every interval under 45 ms; never wrap */
    }
    if (interval_us < STEP_PULSE_US + 2u) {
        interval_us = STEP_PULSE_US + 2u;
    }
    TIM_ATRLR(TIM3_BASE) = interval_us - 1u;
    TIM_CH1CVR(TIM3_BASE) = interval_us - STEP_PULSE_US;
}

void hal_motion_start(int8_t dir, uint32_t interval_us)
{
    if (dir > 0) {
        GPIO_BSHR(GPIOA_BASE) = 1u << PIN_DIR;
    } else {
        GPIO_BCR(GPIOA_BASE) = 1u << PIN_DIR;
    }
    /* DIR settles long before the first pulse: it comes interval_us - 5 µs from now */
    set_period(interval_us);
    TIM_CNT(TIM3_BASE) = 0;
    TIM_SWEVGR(TIM3_BASE) = TIM_UG;
    TIM_INTFR(TIM3_BASE) = 0;
    TIM_CTLR1(TIM3_BASE) |= TIM_CEN;
}

void hal_motion_stop(void)
{
    TIM_CTLR1(TIM3_BASE) &= ~TIM_CEN;
    /* A pulse that has begun (the count at or past the compare value), or has ended with its
     * update interrupt still pending, has reached the driver: count it as the interrupt would,
     * or an abort leaves the position one microstep off. */
    if ((TIM_INTFR(TIM3_BASE) & TIM_UIF) || TIM_CNT(TIM3_BASE) >= TIM_CH1CVR(TIM3_BASE)) {
        (void)pf_motion_on_step();
    }
    TIM_INTFR(TIM3_BASE) = 0;
}

void step_timer_isr(void)
{
    TIM_INTFR(TIM3_BASE) = 0;
    uint32_t next = pf_motion_on_step();
    if (next == 0) {
        /* stopped below the compare value: the output stays low, no runt pulse */
        TIM_CTLR1(TIM3_BASE) &= ~TIM_CEN;
    } else {
        set_period(next);
    }
}
