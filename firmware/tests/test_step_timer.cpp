/* The chip's step timer (ch32/step_timer.c) on the PC, against a tick-level model of TIM3 channel
 * 1 and the step/dir driver it feeds, with the real planner (core/pf_motion.c) behind it.
 *
 * The model is written from ../shared/specs/ch32v203.md §4.2 (STM32-style timer): with CEN set
 * the counter goes up by one per tick (PSC + 1 clocks: 1 µs at 96 MHz) and wraps from ATRLR to 0,
 * which raises UIF; in PWM mode 2 the output is active while CNT >= CH1CVR; the driver takes one
 * microstep on each rising edge of STEP, in the direction of the DIR pin. The update interrupt is
 * taken a few ticks after UIF rises, unless interrupts are masked. Compiled as C++ only so that
 * register writes can be intercepted; step_timer.c is the chip build's source file. */
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <vector>

#include "ch32_regs.h" /* the driver's bit names; the register accessors are replaced below */

namespace tim {

constexpr uint32_t CEN = 1u << 0, UIF = 1u << 0, UIE = 1u << 0, OC1M = 7u << 4, PWM2 = 7u << 4;
constexpr uint32_t CC1E = 1u << 0;
constexpr int ISR_LATENCY_TICKS = 2; /* an interrupt is taken this long after its flag rises */

uint32_t ctlr1, dmaintenr, intfr, swevgr, chctlr1, ccer, cnt, psc, atrlr, ch1cvr;
uint32_t apb1, ienr[8];
uint32_t gpio_out;     /* GPIOA output levels, set through BSHR/BCR */
uint32_t gpio_cfglr;
bool irq_on = true;    /* mstatus.MIE */
int pending_for = -1;  /* ticks UIF has been waiting for its interrupt, -1: none */
bool step_level;       /* the STEP output */
int32_t driver_usteps; /* microsteps the driver has made: ground truth */
uint64_t now_us;
std::vector<uint64_t> edges_us;

struct SetReg {
    bool reset;
    SetReg &operator=(uint32_t w)
    {
        uint32_t set = reset ? 0u : (w & 0xFFFFu), clr = reset ? (w & 0xFFFFu) : (w >> 16);
        gpio_out = (gpio_out | set) & ~clr;
        return *this;
    }
};

bool output()
{
    return (ccer & CC1E) && (chctlr1 & OC1M) == PWM2 && cnt >= ch1cvr;
}

} // namespace tim

#undef TIM_CTLR1
#undef TIM_DMAINTENR
#undef TIM_INTFR
#undef TIM_SWEVGR
#undef TIM_CHCTLR1
#undef TIM_CCER
#undef TIM_CNT
#undef TIM_PSC
#undef TIM_ATRLR
#undef TIM_CH1CVR
#undef RCC_APB1PCENR
#undef PFIC_IENR
#undef GPIO_BSHR
#undef GPIO_BCR
#define TIM_CTLR1(b) tim::ctlr1
#define TIM_DMAINTENR(b) tim::dmaintenr
#define TIM_INTFR(b) tim::intfr
#define TIM_SWEVGR(b) tim::swevgr
#define TIM_CHCTLR1(b) tim::chctlr1
#define TIM_CCER(b) tim::ccer
#define TIM_CNT(b) tim::cnt
#define TIM_PSC(b) tim::psc
#define TIM_ATRLR(b) tim::atrlr
#define TIM_CH1CVR(b) tim::ch1cvr
#define RCC_APB1PCENR tim::apb1
#define PFIC_IENR(n) tim::ienr[n]
#define GPIO_BSHR(b) (tim::SetReg{false})
#define GPIO_BCR(b) (tim::SetReg{true})

extern "C" {
#include "board.h"
#include "hal.h"
#include "pf_motion.h"
}

#include "../ch32/step_timer.c"

#include "ptest.h"

int ptest_failures;

namespace tim {

void edge_check()
{
    bool level = output();
    if (level && !step_level) {
        driver_usteps += (gpio_out & (1u << PIN_DIR)) ? 1 : -1;
        edges_us.push_back(now_us);
    }
    step_level = level;
}

/* One timer tick (1 µs): count, wrap, drive STEP, and take the interrupt when it is due. */
void tick()
{
    now_us++;
    if (ctlr1 & CEN) {
        if (cnt >= atrlr) {
            cnt = 0;
            intfr |= UIF;
        } else {
            cnt++;
        }
    }
    edge_check();
    if ((intfr & UIF) && (dmaintenr & UIE)) {
        pending_for = pending_for < 0 ? 0 : pending_for + 1;
        if (irq_on && pending_for >= ISR_LATENCY_TICKS) {
            pending_for = -1;
            step_timer_isr();
            edge_check();
        }
    }
}

void run_until_idle(uint64_t limit_us)
{
    for (uint64_t end = now_us + limit_us; pf_mot.running && now_us < end;) {
        tick();
    }
    for (int k = 0; k < 16; k++) {
        tick(); /* let a last pending interrupt stop the timer */
    }
}

} // namespace tim

/* ---- the rest of the board, for the planner ------------------------------------------------ */

extern "C" {
uint64_t hal_micros(void) { return tim::now_us; }
int hal_home_sensor(void) { return 0; }
uint32_t hal_irq_save(void)
{
    uint32_t was = tim::irq_on;
    tim::irq_on = false;
    return was;
}
void hal_irq_restore(uint32_t state) { tim::irq_on = state != 0; }
}

/* ---- tests --------------------------------------------------------------------------------- */

static void power_on()
{
    using namespace tim;
    ctlr1 = dmaintenr = intfr = swevgr = chctlr1 = ccer = cnt = psc = atrlr = ch1cvr = 0;
    gpio_out = 0;
    irq_on = true;
    pending_for = -1;
    step_level = false;
    driver_usteps = 0;
    now_us = 1000;
    edges_us.clear();
    pf_motion_init();
    step_timer_init();
}

/* Defaults of PROTOCOL.md §4: 3200 µsteps/s, 160000 µsteps/s². */
constexpr uint32_t V = 3200, A = 160000;

static void test_step_timer_emits_the_closed_form_profile()
{
    power_on();
    CHECK(tim::psc + 1u == 96u); /* 1 µs ticks from the 96 MHz timer clock (board.h) */
    for (int dir : {1, -1}) {
        tim::edges_us.clear();
        int32_t before = tim::driver_usteps;
        uint64_t t0 = tim::now_us;
        CHECK(pf_motion_start((int8_t)dir, 1600, V, A, PF_EDGE_IGNORE) == 0);
        tim::run_until_idle(2000000);
        CHECK(!pf_mot.running);
        CHECK(tim::driver_usteps - before == 1600 * dir);
        CHECK(pf_mot.pos == tim::driver_usteps);
        CHECK(tim::edges_us.size() == 1600u);
        /* each pulse rises STEP_PULSE_US before its step time t_k (PROTOCOL.md §5); 1 µs for
         * the tick the counter needs to wrap back to 0 at each period's start */
        int off = 0;
        for (uint32_t k = 1; k <= tim::edges_us.size(); k++) {
            int64_t want = (int64_t)(t0 + pf_profile_t_us(&pf_mot.prof, k)) - STEP_PULSE_US;
            int64_t d = (int64_t)tim::edges_us[k - 1] - want;
            off += d < -1 || d > 1;
        }
        CHECK_MSG(off == 0, "%d of 1600 pulses off their profile time by more than 1 µs", off);
    }
}

/* Regression: an abort (Ctrl-X) stopped the timer without counting a pulse that had already
 * reached the driver: one that had begun (count at or past the compare value) or whose update
 * interrupt was still pending. The position was then one microstep off. Abort at every tick of
 * one cruise period and compare the step count with the driver's. */
static void test_abort_counts_a_pulse_already_sent()
{
    int off = 0, tried = 0;
    for (uint32_t at = 0; at < 320; at++) {
        power_on();
        CHECK(pf_motion_start(1, 1600, V, A, PF_EDGE_IGNORE) == 0);
        /* into the cruise (from 0.5 s on the profile), then 'at' µs further */
        while (tim::now_us < 1000 + 300000 + at) {
            tim::tick();
        }
        pf_motion_abort();
        tried++;
        for (int k = 0; k < 400; k++) {
            tim::tick(); /* nothing more may come out */
        }
        off += pf_mot.pos != tim::driver_usteps;
        CHECK(!pf_mot.running);
    }
    CHECK_MSG(off == 0, "the count was off after %d of %d aborts", off, tried);
}

static const ptest_case tests_step_timer[] = {
    {"step_timer_emits_the_closed_form_profile", test_step_timer_emits_the_closed_form_profile},
    {"abort_counts_a_pulse_already_sent", test_abort_counts_a_pulse_already_sent},
    {nullptr, nullptr},
};

int main(int argc, char **argv)
{
    const ptest_case *tables[] = {tests_step_timer};
    return ptest_main(tables, 1, argc, argv);
}
