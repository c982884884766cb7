#include "pf_cal.h"

#include "hal.h"
#include "pf_errors.h"
#include "pf_motion.h"

#define SETTINGS_MAGIC 0x50464331u /* "PFC1" */
#define SETTINGS_VERSION 1u

uint32_t pf_crc32(const void *data, uint32_t len)
{
    const uint8_t *p = data;
    uint32_t crc = 0xFFFFFFFFu;
    for (uint32_t i = 0; i < len; i++) {
        crc ^= p[i];
        for (int b = 0; b < 8; b++) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return ~crc;
}

static uint32_t settings_crc(const pf_settings *s)
{
    return pf_crc32(s, (uint32_t)((const uint8_t *)&s->crc - (const uint8_t *)s));
}

void pf_settings_defaults(pf_settings *s)
{
    pf_settings d = {0};
    d.magic = SETTINGS_MAGIC;
    d.version = SETTINGS_VERSION;
    d.size = (uint16_t)sizeof(pf_settings);
    d.vmax = 3200u;     /* 90°/s */
    d.amax = 160000u;   /* 4500°/s², near the mount's 87 rad/s² of physics.md §5.1 */
    d.vhome = 1600u;    /* 45°/s */
    *s = d;
}

static int settings_valid(const pf_settings *s)
{
    if (s->magic != SETTINGS_MAGIC || s->version != SETTINGS_VERSION ||
        s->size != sizeof(pf_settings) || s->crc != settings_crc(s)) {
        return 0;
    }
    /* Ranges too: a valid CRC over values this build refuses is still not usable. */
    if (s->vmax < PF_VMAX_MIN || s->vmax > PF_VMAX_MAX || s->amax < PF_AMAX_MIN ||
        s->amax > PF_AMAX_MAX || s->vhome < PF_VHOME_MIN || s->vhome > PF_VHOME_MAX ||
        s->zero_mdeg < -PF_ZERO_LIMIT_MDEG || s->zero_mdeg > PF_ZERO_LIMIT_MDEG ||
        s->ncal > PF_CAL_MAX) {
        return 0;
    }
    for (uint32_t i = 0; i < s->ncal; i++) {
        const pf_cal_entry *e = &s->cal[i];
        if (e->target_mdeg < 0 || e->target_mdeg >= PF_MDEG_PER_REV ||
            e->corr_mdeg < -PF_CORR_LIMIT_MDEG || e->corr_mdeg > PF_CORR_LIMIT_MDEG ||
            (i > 0 && e->target_mdeg <= s->cal[i - 1].target_mdeg)) {
            return 0;
        }
    }
    return 1;
}

int pf_settings_load(pf_settings *s)
{
    hal_flash_read(s, sizeof(*s));
    if (settings_valid(s)) {
        return 0;
    }
    pf_settings_defaults(s);
    return 1;
}

int pf_settings_save(pf_settings *s)
{
    s->crc = settings_crc(s);
    return hal_flash_write(s, sizeof(*s)) == 0 ? PF_OK : PF_ERR_FLASH_FAILED;
}

int pf_cal_put(pf_settings *s, int32_t target_mdeg, int32_t corr_mdeg)
{
    uint32_t i = 0;
    while (i < s->ncal && s->cal[i].target_mdeg < target_mdeg) {
        i++;
    }
    if (i < s->ncal && s->cal[i].target_mdeg == target_mdeg) {
        s->cal[i].corr_mdeg = corr_mdeg;
        return PF_OK;
    }
    if (s->ncal >= PF_CAL_MAX) {
        return PF_ERR_TABLE_FULL;
    }
    for (uint32_t j = s->ncal; j > i; j--) {
        s->cal[j] = s->cal[j - 1];
    }
    s->cal[i].target_mdeg = target_mdeg;
    s->cal[i].corr_mdeg = corr_mdeg;
    s->ncal++;
    return PF_OK;
}

int32_t pf_wrap_mdeg(int64_t mdeg)
{
    int64_t m = mdeg % PF_MDEG_PER_REV;
    return (int32_t)(m < 0 ? m + PF_MDEG_PER_REV : m);
}

int32_t pf_cal_correction(const pf_settings *s, int32_t angle_mdeg)
{
    uint32_t n = s->ncal;
    if (n == 0) {
        return 0;
    }
    if (n == 1) {
        return s->cal[0].corr_mdeg;
    }
    int32_t a = pf_wrap_mdeg(angle_mdeg);
    /* Segment [lo, hi) that holds a; the last one wraps around 360°. */
    uint32_t hi = 0;
    while (hi < n && s->cal[hi].target_mdeg <= a) {
        hi++;
    }
    const pf_cal_entry *lo_e = &s->cal[(hi + n - 1u) % n];
    const pf_cal_entry *hi_e = &s->cal[hi % n];
    int64_t span = pf_wrap_mdeg((int64_t)hi_e->target_mdeg - lo_e->target_mdeg);
    int64_t into = pf_wrap_mdeg((int64_t)a - lo_e->target_mdeg);
    int64_t dc = (int64_t)hi_e->corr_mdeg - lo_e->corr_mdeg;
    return (int32_t)(lo_e->corr_mdeg + dc * into / span);
}

int32_t pf_usteps_to_mdeg(int32_t usteps)
{
    /* 0.028125° = 225/8 mdeg per µstep; round half up */
    return (int32_t)(((int64_t)usteps * 225 + 4) / 8);
}

int32_t pf_mdeg_to_usteps(int32_t mdeg)
{
    int32_t u = (int32_t)(((int64_t)mdeg * 16 + 225) / 450);
    return u % PF_USTEPS_PER_REV;
}

int32_t pf_target_usteps(const pf_settings *s, int32_t target_mdeg)
{
    int64_t raw = (int64_t)target_mdeg + s->zero_mdeg + pf_cal_correction(s, target_mdeg);
    return pf_mdeg_to_usteps(pf_wrap_mdeg(raw));
}

int32_t pf_reported_mdeg(const pf_settings *s, int32_t pos_from_index)
{
    int32_t u = pos_from_index % PF_USTEPS_PER_REV;
    if (u < 0) {
        u += PF_USTEPS_PER_REV;
    }
    int32_t ang = pf_wrap_mdeg((int64_t)pf_usteps_to_mdeg(u) - s->zero_mdeg);
    return pf_wrap_mdeg((int64_t)ang - pf_cal_correction(s, ang));
}
