#include "pf_motion.h"

#include "hal.h"

pf_motion pf_mot;

#define US_PER_S 1000000ull
#define US2_PER_S2 1000000000000ull
#define INDEX_TOLERANCE_USTEPS 8 /* PROTOCOL.md §4 HOME: lost-step check */

uint64_t pf_isqrt64(uint64_t x)
{
    uint64_t res = 0;
    uint64_t bit = 1ull << 62;
    while (bit > x) {
        bit >>= 2;
    }
    while (bit != 0) {
        if (x >= res + bit) {
            x -= res + bit;
            res = (res >> 1) + bit;
        } else {
            res >>= 1;
        }
        bit >>= 2;
    }
    return res;
}

void pf_profile_plan(pf_profile *p, uint32_t steps, uint32_t v, uint32_t a)
{
    p->steps = steps;
    p->v = v;
    p->a = a;
    p->triangle = (uint64_t)steps * a < (uint64_t)v * v;
    if (p->triangle) {
        /* T = 2·sqrt(D/A) */
        p->total_us = pf_isqrt64(4ull * steps * US2_PER_S2 / a);
    } else {
        /* T = D/V + V/A, one rounding */
        p->total_us = ((uint64_t)steps * US_PER_S * a + (uint64_t)v * v * US_PER_S) /
                      ((uint64_t)v * a);
    }
}

/* sqrt(2n/A) in µs */
static uint64_t ramp_us(uint32_t n, uint32_t a)
{
    return pf_isqrt64(2ull * n * US2_PER_S2 / a);
}

uint64_t pf_profile_t_us(const pf_profile *p, uint32_t k)
{
    if (k == 0) {
        return 0;
    }
    if (k >= p->steps) {
        return p->total_us;
    }
    uint32_t rest = p->steps - k;
    if (p->triangle) {
        return 2ull * k <= p->steps ? ramp_us(k, p->a) : p->total_us - ramp_us(rest, p->a);
    }
    uint64_t v2 = (uint64_t)p->v * p->v;
    if (2ull * p->a * k < v2) {
        return ramp_us(k, p->a);
    }
    if (2ull * p->a * rest < v2) {
        return p->total_us - ramp_us(rest, p->a);
    }
    /* cruise: t = k/V + V/(2A) */
    return ((uint64_t)k * 2u * p->a * US_PER_S + v2 * US_PER_S) / (2ull * p->a * p->v);
}

void pf_motion_init(void)
{
    pf_motion zero = {0};
    pf_mot = zero;
}

static uint32_t next_interval(void)
{
    uint64_t t_next = (uint64_t)((int64_t)pf_profile_t_us(&pf_mot.prof, pf_mot.k + 1u) +
                                 pf_mot.t_off_us);
    uint64_t iv = t_next > pf_mot.t_prev_us ? t_next - pf_mot.t_prev_us : 1u;
    pf_mot.t_prev_us = t_next;
    pf_mot.last_iv_us = (uint32_t)iv;
    return (uint32_t)iv;
}

int pf_motion_start(int8_t dir, uint32_t steps, uint32_t v, uint32_t a, uint8_t edge_action)
{
    if (pf_mot.running || steps == 0 || steps > PF_MOTION_MAX_STEPS || v == 0 || a == 0 ||
        (dir != 1 && dir != -1)) {
        return -1;
    }
    pf_profile_plan(&pf_mot.prof, steps, v, a);
    pf_mot.dir = dir;
    pf_mot.k = 0;
    pf_mot.t_off_us = 0;
    pf_mot.t_prev_us = 0;
    pf_mot.stop_req = 0;
    pf_mot.stopped_early = 0;
    pf_mot.edge_seen = 0;
    pf_mot.edge_action = edge_action;
    /* A flag already in the sensor is not an edge. */
    pf_mot.prev_sensor = (uint8_t)(hal_home_sensor() != 0);
    pf_mot.start_us = hal_micros();
    pf_mot.end_us = pf_mot.start_us;
    pf_mot.running = 1;
    hal_motion_start(dir, next_interval());
    return 0;
}

void pf_motion_request_stop(void)
{
    pf_mot.stop_req = 1;
}

void pf_motion_abort(void)
{
    uint32_t s = hal_irq_save();
    hal_motion_stop();
    if (pf_mot.running) {
        pf_mot.running = 0;
        pf_mot.stopped_early = 1;
        pf_mot.end_us = hal_micros();
    }
    hal_irq_restore(s);
}

/* Replace the rest of the run by a ramp down from the present speed: the second half of a
 * triangle of 2s steps, shifted in time so that it continues from the last step. */
static void plan_stop(void)
{
    uint64_t v = US_PER_S / (pf_mot.last_iv_us ? pf_mot.last_iv_us : 1u);
    uint32_t a = pf_mot.prof.a;
    uint32_t s = (uint32_t)((v * v + 2ull * a - 1u) / (2ull * a));
    if (s == 0) {
        s = 1;
    }
    uint32_t rest = pf_mot.prof.steps - pf_mot.k;
    if (s >= rest) {
        return; /* already ramping down within the rest of the run */
    }
    pf_profile p;
    /* A cruise speed no move reaches makes the plan a triangle. */
    pf_profile_plan(&p, 2u * s, UINT32_MAX / 4u, a);
    pf_mot.t_off_us = (int64_t)pf_mot.t_prev_us - (int64_t)pf_profile_t_us(&p, s);
    pf_mot.prof = p;
    pf_mot.k = s;
    pf_mot.stopped_early = 1;
}

uint32_t pf_motion_on_step(void)
{
    if (!pf_mot.running) {
        return 0;
    }
    pf_mot.pos += pf_mot.dir;
    pf_mot.k++;
    uint8_t sensor = (uint8_t)(hal_home_sensor() != 0);
    if (sensor && !pf_mot.prev_sensor && pf_mot.dir > 0) {
        if (pf_mot.edge_action != PF_EDGE_IGNORE && !pf_mot.edge_seen) {
            pf_mot.edge_seen = 1;
            pf_mot.edge_pos = pf_mot.pos;
            if (pf_mot.edge_action == PF_EDGE_HALT) {
                pf_mot.stopped_early = pf_mot.k < pf_mot.prof.steps;
                pf_mot.k = pf_mot.prof.steps;
            } else {
                pf_mot.stop_req = 1;
            }
        } else if (pf_mot.check_index) {
            int32_t d = (pf_mot.pos - pf_mot.origin) % PF_USTEPS_PER_REV;
            if (d >= PF_USTEPS_PER_REV / 2) {
                d -= PF_USTEPS_PER_REV;
            } else if (d < -PF_USTEPS_PER_REV / 2) {
                d += PF_USTEPS_PER_REV;
            }
            if (d > INDEX_TOLERANCE_USTEPS || d < -INDEX_TOLERANCE_USTEPS) {
                pf_mot.lost_steps = 1;
            }
        }
    }
    pf_mot.prev_sensor = sensor;
    if (pf_mot.stop_req) {
        pf_mot.stop_req = 0;
        if (pf_mot.k < pf_mot.prof.steps) {
            plan_stop();
        }
    }
    if (pf_mot.k >= pf_mot.prof.steps) {
        pf_mot.running = 0;
        pf_mot.end_us = hal_micros();
        return 0;
    }
    return next_interval();
}
