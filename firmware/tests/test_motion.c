/* Pure parts of the core: number formats, integer square root, the trapezoid, calibration. */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "pf_cal.h"
#include "pf_errors.h"
#include "pf_fmt.h"
#include "pf_motion.h"
#include "ptest.h"

static uint64_t xs_state = 0x9E3779B97F4A7C15ull;
static uint64_t xs(void)
{
    xs_state ^= xs_state << 13;
    xs_state ^= xs_state >> 7;
    xs_state ^= xs_state << 17;
    return xs_state;
}

static void test_parse_mdeg(void)
{
    struct {
        const char *s;
        int rc;
        int32_t v;
    } cases[] = {
        {"45", PF_OK, 45000},       {"45.5", PF_OK, 45500},      {"45.000", PF_OK, 45000},
        {"-0.020", PF_OK, -20},     {"+1.2", PF_OK, 1200},       {"359.999", PF_OK, 359999},
        {"1234", PF_ERR_BAD_NUMBER, 0}, {"1.2345", PF_ERR_BAD_NUMBER, 0},
        {".5", PF_ERR_BAD_NUMBER, 0},   {"1.", PF_ERR_BAD_NUMBER, 0},
        {"", PF_ERR_BAD_NUMBER, 0},     {"-", PF_ERR_BAD_NUMBER, 0},
        {"4x", PF_ERR_BAD_NUMBER, 0},   {"1e3", PF_ERR_BAD_NUMBER, 0},
    };
    for (unsigned i = 0; i < sizeof(cases) / sizeof(cases[0]); i++) {
        int32_t v = 0;
        int rc = pf_parse_mdeg(cases[i].s, &v);
        CHECK_MSG(rc == cases[i].rc, "'%s' rc %d", cases[i].s, rc);
        if (rc == PF_OK) {
            CHECK_MSG(v == cases[i].v, "'%s' -> %d", cases[i].s, v);
        }
    }
    uint32_t u = 0;
    CHECK(pf_parse_u32("3200", &u) == PF_OK && u == 3200);
    CHECK(pf_parse_u32("1234567890", &u) == PF_ERR_BAD_NUMBER);
    CHECK(pf_parse_u32("-1", &u) == PF_ERR_BAD_NUMBER);
}

static void test_format_mdeg_round_trip(void)
{
    /* every angle the protocol can carry prints and parses back to itself */
    for (int32_t m = -360000; m <= 360000; m += 7) {
        pf_line l;
        ln_reset(&l);
        ln_mdeg(&l, m);
        l.buf[l.len] = '\0';
        int32_t back = 0;
        CHECK_MSG(pf_parse_mdeg(l.buf, &back) == PF_OK && back == m, "%d -> %s", m, l.buf);
    }
}

static void test_isqrt(void)
{
    for (int i = 0; i < 200000; i++) {
        uint64_t x = xs() >> (xs() % 64);
        uint64_t r = pf_isqrt64(x);
        /* floor(sqrt(x)): r² <= x < (r+1)², written without overflow */
        CHECK_MSG(r * r <= x && (r + 1) > x / (r + 1), "isqrt(%llu) = %llu",
                  (unsigned long long)x, (unsigned long long)r);
    }
}

/* The closed form of PROTOCOL.md §5 in double precision. */
static double ideal_t_s(double k, double d, double v, double a)
{
    if (d * a < v * v) {
        double t_total = 2.0 * sqrt(d / a);
        return k <= d / 2 ? sqrt(2 * k / a) : t_total - sqrt(2 * (d - k) / a);
    }
    double t_total = d / v + v / a;
    if (2 * a * k < v * v) {
        return sqrt(2 * k / a);
    }
    if (2 * a * (d - k) < v * v) {
        return t_total - sqrt(2 * (d - k) / a);
    }
    return k / v + v / (2 * a);
}

static void test_profile_matches_closed_form(void)
{
    const uint32_t dists[] = {1, 2, 3, 17, 200, 1600, 3200, 4800, 6400, 25600};
    const uint32_t speeds[] = {100, 1600, 3200, 20000};
    const uint32_t accels[] = {1000, 160000, 1000000};
    for (unsigned i = 0; i < sizeof(dists) / sizeof(dists[0]); i++) {
        for (unsigned j = 0; j < sizeof(speeds) / sizeof(speeds[0]); j++) {
            for (unsigned m = 0; m < sizeof(accels) / sizeof(accels[0]); m++) {
                uint32_t d = dists[i], v = speeds[j], a = accels[m];
                pf_profile p;
                pf_profile_plan(&p, d, v, a);
                double worst = 0, fastest = 0;
                uint64_t prev = 0;
                for (uint32_t k = 1; k <= d; k++) {
                    uint64_t t = pf_profile_t_us(&p, k);
                    double err = fabs((double)t - 1e6 * ideal_t_s(k, d, v, a));
                    worst = err > worst ? err : worst;
                    CHECK_MSG(t > prev, "D=%u V=%u A=%u: step %u not after step %u", d, v, a, k,
                              k - 1);
                    double rate = 1e6 / (double)(t - prev);
                    fastest = rate > fastest ? rate : fastest;
                    prev = t;
                }
                /* 1 µs: every time is one floor, or two (T and the square root) near the end */
                CHECK_MSG(worst <= 1.0 + 1e-9, "D=%u V=%u A=%u: off by %.2f us", d, v, a, worst);
                /* the step rate never exceeds V by more than the µs rounding of one interval */
                double iv = 1e6 / v;
                CHECK_MSG(fastest <= 1e6 / (iv - 2.0), "D=%u V=%u A=%u: %.1f steps/s", d, v, a,
                          fastest);
            }
        }
    }
}

/* PF_MOTION_MAX_STEPS is where the 64-bit products of the closed form would start to overflow:
 * at the limit, with the extreme speeds and accelerations the keys allow (and the unreachable
 * cruise speed a STOP ramp plans with), every time is still within the 1 µs of its rounding. */
static void test_profile_exact_at_the_step_limit(void)
{
    const uint32_t d = PF_MOTION_MAX_STEPS;
    const uint32_t speeds[] = {PF_VMAX_MIN, PF_VMAX_MAX, UINT32_MAX / 4u};
    const uint32_t accels[] = {PF_AMAX_MIN, PF_AMAX_MAX};
    for (unsigned j = 0; j < sizeof(speeds) / sizeof(speeds[0]); j++) {
        for (unsigned m = 0; m < sizeof(accels) / sizeof(accels[0]); m++) {
            uint32_t v = speeds[j], a = accels[m];
            pf_profile p;
            pf_profile_plan(&p, d, v, a);
            double worst = 0;
            for (uint32_t k = 1; k <= d + 996u; k += 997u) { /* every 997th step, then the last */
                uint32_t kk = k < d ? k : d;
                double err = fabs((double)pf_profile_t_us(&p, kk) - 1e6 * ideal_t_s(kk, d, v, a));
                worst = err > worst ? err : worst;
            }
            CHECK_MSG(worst <= 1.0 + 1e-6, "D=%u V=%u A=%u: off by %.3f us", d, v, a, worst);
        }
    }
}

static void test_default_move_time(void)
{
    /* 45° at the defaults: T = 1600/3200 + 3200/160000 s, the example of PROTOCOL.md §5 */
    pf_profile p;
    pf_profile_plan(&p, 1600, 3200, 160000);
    CHECK(p.total_us == 520000);
    CHECK(!p.triangle);
}

static void test_angle_conversions(void)
{
    CHECK(pf_mdeg_to_usteps(45000) == 1600);
    CHECK(pf_mdeg_to_usteps(90000) == 3200);
    CHECK(pf_mdeg_to_usteps(135000) == 4800);
    CHECK(pf_mdeg_to_usteps(359999) == 0); /* rounds onto the next revolution's 0 */
    CHECK(pf_usteps_to_mdeg(1) == 28);
    pf_settings s;
    pf_settings_defaults(&s);
    for (int32_t m = 0; m < PF_MDEG_PER_REV; m += 1) {
        int32_t u = pf_target_usteps(&s, m);
        int32_t back = pf_reported_mdeg(&s, u);
        int32_t err = back - m;
        err = err > 180000 ? err - 360000 : err < -180000 ? err + 360000 : err;
        /* half a microstep, 14.0625 mdeg, plus the 0.5 mdeg output rounding */
        CHECK_MSG(err >= -15 && err <= 15, "%d mdeg -> %d usteps -> %d mdeg", m, u, back);
        if (err < -15 || err > 15) {
            break;
        }
    }
}

static void test_every_microstep_is_a_move_target(void)
{
    /* three decimals are finer than a microstep: MOVE round(N × 28.125 mdeg) reaches step N, so a
     * calibration sweep needs no raw-step command */
    pf_settings s;
    pf_settings_defaults(&s);
    for (int32_t n = 0; n < PF_USTEPS_PER_REV; n++) {
        int32_t mdeg = (int32_t)((n * 225 + 4) / 8);
        if (mdeg >= PF_MDEG_PER_REV) {
            continue;
        }
        CHECK_MSG(pf_target_usteps(&s, mdeg) == n, "step %d via %d mdeg", n, mdeg);
    }
}

static void test_cal_interpolation(void)
{
    pf_settings s;
    pf_settings_defaults(&s);
    CHECK(pf_cal_correction(&s, 12345) == 0);
    CHECK(pf_cal_put(&s, 45000, 20) == PF_OK);
    CHECK(pf_cal_correction(&s, 300000) == 20); /* one entry: constant */
    CHECK(pf_cal_put(&s, 0, -10) == PF_OK);
    CHECK(pf_cal_put(&s, 90000, 40) == PF_OK);
    CHECK(pf_cal_put(&s, 135000, 0) == PF_OK);
    CHECK(s.ncal == 4 && s.cal[0].target_mdeg == 0 && s.cal[3].target_mdeg == 135000);
    CHECK(pf_cal_correction(&s, 45000) == 20);
    CHECK(pf_cal_correction(&s, 67500) == 30);  /* halfway 20 -> 40 */
    CHECK(pf_cal_correction(&s, 247500) == -5); /* halfway 135° (0) -> 360° (-10), wrapped */
    CHECK(pf_cal_correction(&s, -45000) == pf_cal_correction(&s, 315000));
    CHECK(pf_cal_put(&s, 45000, 25) == PF_OK && s.ncal == 4); /* replaces */
    for (int i = 0; i < 4; i++) {
        CHECK(pf_cal_put(&s, 200000 + i, 1) == PF_OK);
    }
    CHECK(pf_cal_put(&s, 300000, 1) == PF_ERR_TABLE_FULL);
}

static void test_crc32_known_value(void)
{
    /* the CRC-32 check value of "123456789" */
    CHECK(pf_crc32("123456789", 9) == 0xCBF43926u);
}

const ptest_case tests_motion[] = {
    {"parse_mdeg", test_parse_mdeg},
    {"format_mdeg_round_trip", test_format_mdeg_round_trip},
    {"isqrt", test_isqrt},
    {"profile_matches_closed_form", test_profile_matches_closed_form},
    {"profile_exact_at_the_step_limit", test_profile_exact_at_the_step_limit},
    {"default_move_time", test_default_move_time},
    {"angle_conversions", test_angle_conversions},
    {"every_microstep_is_a_move_target", test_every_microstep_is_a_move_target},
    {"cal_interpolation", test_cal_interpolation},
    {"crc32_known_value", test_crc32_known_value},
    {NULL, NULL},
};
