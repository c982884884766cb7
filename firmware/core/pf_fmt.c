#include "pf_fmt.h"

#include "pf_errors.h"

void ln_reset(pf_line *l)
{
    l->len = 0;
    l->truncated = 0;
}

void ln_char(pf_line *l, char c)
{
    /* Two bytes stay free for the "\r\n" that ends every line. */
    if (l->len + 2u < PF_LINE_OUT_MAX) {
        l->buf[l->len++] = c;
    } else {
        l->truncated = 1;
    }
}

void ln_str(pf_line *l, const char *s)
{
    while (*s) {
        ln_char(l, *s++);
    }
}

void ln_u64(pf_line *l, uint64_t v)
{
    char tmp[20];
    int n = 0;
    do {
        tmp[n++] = (char)('0' + (int)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (n > 0) {
        ln_char(l, tmp[--n]);
    }
}

void ln_i32(pf_line *l, int32_t v)
{
    if (v < 0) {
        ln_char(l, '-');
        ln_u64(l, (uint64_t)(-(int64_t)v));
    } else {
        ln_u64(l, (uint64_t)v);
    }
}

static char hex_digit(unsigned v)
{
    return (char)(v < 10u ? '0' + v : 'A' + v - 10u);
}

void ln_hex8(pf_line *l, uint8_t v)
{
    ln_char(l, hex_digit(v >> 4));
    ln_char(l, hex_digit(v & 0xFu));
}

void ln_hex32(pf_line *l, uint32_t v)
{
    for (int shift = 28; shift >= 0; shift -= 4) {
        ln_char(l, hex_digit((v >> shift) & 0xFu));
    }
}

void ln_mdeg(pf_line *l, int32_t mdeg)
{
    int64_t m = mdeg;
    if (m < 0) {
        ln_char(l, '-');
        m = -m;
    }
    ln_u64(l, (uint64_t)(m / 1000));
    ln_char(l, '.');
    uint32_t frac = (uint32_t)(m % 1000);
    ln_char(l, (char)('0' + frac / 100u));
    ln_char(l, (char)('0' + frac / 10u % 10u));
    ln_char(l, (char)('0' + frac % 10u));
}

void ln_key(pf_line *l, const char *key)
{
    ln_char(l, ' ');
    ln_str(l, key);
    ln_char(l, '=');
}

static int is_digit(char c)
{
    return c >= '0' && c <= '9';
}

/* A run of at most max decimal digits at *s, advancing *s. Returns how many (0: none), or -1 when
 * the run is longer than max. */
static int digit_run(const char **s, int max, uint32_t *v)
{
    uint32_t acc = 0;
    int n = 0;
    while (is_digit(**s)) {
        if (++n > max) {
            return -1;
        }
        acc = acc * 10u + (uint32_t)(*(*s)++ - '0');
    }
    *v = acc;
    return n;
}

int pf_parse_mdeg(const char *s, int32_t *mdeg)
{
    int neg = 0;
    if (*s == '-' || *s == '+') {
        neg = *s == '-';
        s++;
    }
    uint32_t whole, frac = 0;
    if (digit_run(&s, 3, &whole) <= 0) {
        return PF_ERR_BAD_NUMBER;
    }
    int nf = 0;
    if (*s == '.') {
        s++;
        nf = digit_run(&s, 3, &frac);
        if (nf <= 0) {
            return PF_ERR_BAD_NUMBER;
        }
    }
    if (*s != '\0') {
        return PF_ERR_BAD_NUMBER;
    }
    for (; nf < 3; nf++) {
        frac *= 10u;
    }
    int32_t v = (int32_t)(whole * 1000u + frac);
    *mdeg = neg ? -v : v;
    return PF_OK;
}

int pf_parse_u32(const char *s, uint32_t *v)
{
    uint32_t acc;
    if (digit_run(&s, 9, &acc) <= 0 || *s != '\0') {
        return PF_ERR_BAD_NUMBER;
    }
    *v = acc;
    return PF_OK;
}

static char lower(char c)
{
    return (c >= 'A' && c <= 'Z') ? (char)(c - 'A' + 'a') : c;
}

int pf_streq_ci(const char *a, const char *b)
{
    while (*a && lower(*a) == lower(*b)) {
        a++;
        b++;
    }
    return lower(*a) == lower(*b);
}
