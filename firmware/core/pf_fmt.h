/* Building output lines and parsing numbers, without libc: the chip build links no printf. */
#ifndef PF_FMT_H
#define PF_FMT_H

#include <stdint.h>

#define PF_LINE_OUT_MAX 160 /* longest device line, "\r\n" included (PROTOCOL.md §3) */

typedef struct {
    char buf[PF_LINE_OUT_MAX];
    uint16_t len;
    uint8_t truncated; /* set when an append did not fit; the line is then cut, never overrun */
} pf_line;

void ln_reset(pf_line *l);
void ln_char(pf_line *l, char c);
void ln_str(pf_line *l, const char *s);
void ln_u64(pf_line *l, uint64_t v);
void ln_i32(pf_line *l, int32_t v);
void ln_hex8(pf_line *l, uint8_t v);   /* two upper-case hex digits */
void ln_hex32(pf_line *l, uint32_t v); /* eight upper-case hex digits */
/* Millidegrees as degrees with exactly three decimals: -20 -> "-0.020". */
void ln_mdeg(pf_line *l, int32_t mdeg);
/* " key=" then the value, the usual field form of replies and events. */
void ln_key(pf_line *l, const char *key);

/* Degrees with up to three decimals ("-?D{1,3}(.D{1,3})?") to millidegrees.
 * Returns 0 or PF_ERR_BAD_NUMBER. */
int pf_parse_mdeg(const char *s, int32_t *mdeg);
/* 1..9 decimal digits. Returns 0 or PF_ERR_BAD_NUMBER. */
int pf_parse_u32(const char *s, uint32_t *v);
/* ASCII case-insensitive equality. */
int pf_streq_ci(const char *a, const char *b);

#endif
