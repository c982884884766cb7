/* Settings kept in flash, the angle correction table, and the conversions between microsteps and
 * calibrated angles (PROTOCOL.md §4, "Calibration"). Angles are millidegrees. */
#ifndef PF_CAL_H
#define PF_CAL_H

#include <stdint.h>

#define PF_CAL_MAX 8
#define PF_MDEG_PER_REV 360000

typedef struct {
    int32_t target_mdeg; /* [0, 360000) */
    int32_t corr_mdeg;   /* [-5000, 5000] */
} pf_cal_entry;

typedef struct {
    uint32_t magic;
    uint16_t version;
    uint16_t size;
    uint32_t vmax;      /* µsteps/s */
    uint32_t amax;      /* µsteps/s² */
    uint32_t vhome;     /* µsteps/s */
    int32_t zero_mdeg;  /* optical 0° from the index */
    uint32_t ncal;
    pf_cal_entry cal[PF_CAL_MAX]; /* sorted by target */
    uint32_t crc;       /* CRC-32 of every byte before it */
} pf_settings;

/* Limits of the keys, PROTOCOL.md §4 "Keys". */
#define PF_VMAX_MIN 100u
#define PF_VMAX_MAX 20000u
#define PF_AMAX_MIN 1000u
#define PF_AMAX_MAX 1000000u
#define PF_VHOME_MIN 100u
#define PF_VHOME_MAX 6400u
#define PF_ZERO_LIMIT_MDEG 180000
#define PF_CORR_LIMIT_MDEG 5000

void pf_settings_defaults(pf_settings *s);
/* Returns 0 when flash held valid settings, 1 when the defaults were used. */
int pf_settings_load(pf_settings *s);
/* Returns 0, or PF_ERR_FLASH_FAILED (flash unchanged or holding the old copy). */
int pf_settings_save(pf_settings *s);
uint32_t pf_crc32(const void *data, uint32_t len);

/* Put (or replace) the entry for a target; 0 or PF_ERR_TABLE_FULL. */
int pf_cal_put(pf_settings *s, int32_t target_mdeg, int32_t corr_mdeg);
/* c(a): the table interpolated linearly and periodically; 0 when empty. */
int32_t pf_cal_correction(const pf_settings *s, int32_t angle_mdeg);

int32_t pf_wrap_mdeg(int64_t mdeg);        /* to [0, 360000) */
int32_t pf_usteps_to_mdeg(int32_t usteps); /* rounded; usteps in [0, 12800) */
int32_t pf_mdeg_to_usteps(int32_t mdeg);   /* rounded, in [0, 12800); mdeg in [0, 360000) */
/* Microstep from the index (0..12799) that puts the optical axis at target. */
int32_t pf_target_usteps(const pf_settings *s, int32_t target_mdeg);
/* Calibrated angle, [0, 360000), of the shaft at pos_from_index microsteps. */
int32_t pf_reported_mdeg(const pf_settings *s, int32_t pos_from_index);

#endif
