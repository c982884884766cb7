/* The line reader and the command table (PROTOCOL.md §2 and §4). Each handler gets the reply
 * already started as "ok[@tag]", appends its fields, and returns 0 or an error code; one place
 * (run_line) turns a code into the "err" reply. */
#include "hal.h"
#include "pf_core.h"
#include "pf_errors.h"
#include "pf_motion.h"
#include "pf_state.h"

#define LF_TOO_LONG 0x01u
#define LF_BAD_CHAR 0x02u
#define LF_LOST 0x04u
#define MAX_WORDS 5 /* command + 4 arguments */
#define STREAM_MAX_HZ 50u

typedef struct {
    int argc;           /* words after the command */
    char *argv[MAX_WORDS - 1];
    pf_line *out;
    uint8_t done_now;   /* send [EV:DONE] after the reply */
} cmd_ctx;

typedef int (*cmd_fn)(cmd_ctx *c);

typedef struct {
    const char *name;
    cmd_fn fn;
    int8_t min_args, max_args;
} cmd_def;

static int is_blank(char c)
{
    return c == ' ' || c == '\t';
}

static int busy(void)
{
    return pf_st.mode != PF_IDLE;
}

/* ---- handlers ------------------------------------------------------------------------------ */

static int cmd_hello(cmd_ctx *c)
{
    pf_st.stream_hz = 0;
    pf_send_banner();
    ln_key(c->out, "proto");
    ln_u64(c->out, PF_PROTO_VERSION);
    return PF_OK;
}

static int cmd_version(cmd_ctx *c)
{
    ln_str(c->out, " fw=" PF_FW_VERSION);
    ln_key(c->out, "proto");
    ln_u64(c->out, PF_PROTO_VERSION);
    ln_key(c->out, "serial");
    for (int i = 0; i < 3; i++) {
        ln_hex32(c->out, pf_st.uid[i]);
    }
    ln_key(c->out, "boot");
    ln_u64(c->out, pf_st.boot);
    return PF_OK;
}

static int cmd_status(cmd_ctx *c)
{
    ln_char(c->out, ' ');
    pf_format_frame(c->out);
    return PF_OK;
}

static int cmd_move(cmd_ctx *c)
{
    int32_t mdeg;
    int rc = pf_parse_mdeg(c->argv[0], &mdeg);
    if (rc != PF_OK) {
        return rc;
    }
    if (mdeg < 0 || mdeg >= PF_MDEG_PER_REV) {
        return PF_ERR_OUT_OF_RANGE;
    }
    if (pf_st.mode == PF_HOMING) {
        return PF_ERR_BUSY;
    }
    if (!pf_st.homed) {
        return PF_ERR_NOT_HOMED;
    }
    uint64_t us = 0;
    int32_t steps = 0;
    if (pf_st.mode == PF_MOVING) {
        /* a retry of the running move changes nothing; another target must STOP first */
        if (mdeg != pf_st.tgt_mdeg || pf_st.stopping) {
            return PF_ERR_BUSY;
        }
    } else {
        steps = pf_start_move(mdeg, &us);
        c->done_now = steps == 0;
    }
    ln_key(c->out, "tgt");
    ln_mdeg(c->out, mdeg);
    ln_key(c->out, "steps");
    ln_i32(c->out, steps);
    ln_key(c->out, "us");
    ln_u64(c->out, us);
    if (pf_st.mode == PF_MOVING && steps == 0) {
        ln_str(c->out, " dup=1");
    }
    return PF_OK;
}

static int cmd_home(cmd_ctx *c)
{
    (void)c;
    if (pf_st.mode == PF_MOVING) {
        return PF_ERR_BUSY;
    }
    if (pf_st.mode == PF_IDLE) {
        pf_start_homing();
    }
    return PF_OK;
}

static int cmd_stop(cmd_ctx *c)
{
    (void)c;
    pf_core_rx_byte('!'); /* the same path as the real-time byte */
    return PF_OK;
}

static int cmd_stream(cmd_ctx *c)
{
    uint32_t hz;
    int rc = pf_parse_u32(c->argv[0], &hz);
    if (rc != PF_OK) {
        return rc;
    }
    if (hz > STREAM_MAX_HZ) {
        return PF_ERR_OUT_OF_RANGE;
    }
    pf_st.stream_hz = hz;
    pf_st.next_frame_ms = hal_micros() / 1000u;
    ln_key(c->out, "hz");
    ln_u64(c->out, hz);
    return PF_OK;
}

/* ---- keys ---------------------------------------------------------------------------------- */

typedef struct {
    const char *name;
    uint8_t is_angle; /* degrees on the wire, millidegrees inside */
    int32_t min, max;
} key_def;

static const key_def keys[] = {
    {"vmax", 0, PF_VMAX_MIN, PF_VMAX_MAX},
    {"amax", 0, PF_AMAX_MIN, PF_AMAX_MAX},
    {"vhome", 0, PF_VHOME_MIN, PF_VHOME_MAX},
    {"zero", 1, -PF_ZERO_LIMIT_MDEG, PF_ZERO_LIMIT_MDEG},
};
#define NKEYS ((int)(sizeof(keys) / sizeof(keys[0])))

static int32_t *key_slot(int i)
{
    switch (i) {
    case 0:
        return (int32_t *)&pf_st.set.vmax;
    case 1:
        return (int32_t *)&pf_st.set.amax;
    case 2:
        return (int32_t *)&pf_st.set.vhome;
    default:
        return &pf_st.set.zero_mdeg;
    }
}

static int find_key(const char *name)
{
    for (int i = 0; i < NKEYS; i++) {
        if (pf_streq_ci(name, keys[i].name)) {
            return i;
        }
    }
    return -1;
}

static void put_key(pf_line *l, int i)
{
    ln_key(l, keys[i].name);
    if (keys[i].is_angle) {
        ln_mdeg(l, *key_slot(i));
    } else {
        ln_i32(l, *key_slot(i));
    }
}

static void put_cal(pf_line *l)
{
    ln_key(l, "cal");
    ln_u64(l, pf_st.set.ncal);
    for (uint32_t i = 0; i < pf_st.set.ncal; i++) {
        ln_char(l, ' ');
        ln_mdeg(l, pf_st.set.cal[i].target_mdeg);
        ln_char(l, ':');
        ln_mdeg(l, pf_st.set.cal[i].corr_mdeg);
    }
}

static int cmd_get(cmd_ctx *c)
{
    if (c->argc == 0) {
        for (int i = 0; i < NKEYS; i++) {
            put_key(c->out, i);
        }
        ln_key(c->out, "ncal");
        ln_u64(c->out, pf_st.set.ncal);
        return PF_OK;
    }
    if (pf_streq_ci(c->argv[0], "cal")) {
        put_cal(c->out);
        return PF_OK;
    }
    int i = find_key(c->argv[0]);
    if (i < 0) {
        return PF_ERR_UNKNOWN_KEY;
    }
    put_key(c->out, i);
    return PF_OK;
}

static int parse_value(const key_def *k, const char *s, int32_t *v)
{
    if (k->is_angle) {
        return pf_parse_mdeg(s, v);
    }
    uint32_t u;
    int rc = pf_parse_u32(s, &u);
    *v = (int32_t)u;
    return rc;
}

static int set_cal(cmd_ctx *c)
{
    if (c->argc != 3) {
        return PF_ERR_BAD_SYNTAX;
    }
    int32_t t, corr;
    int rc = pf_parse_mdeg(c->argv[1], &t);
    if (rc == PF_OK) {
        rc = pf_parse_mdeg(c->argv[2], &corr);
    }
    if (rc != PF_OK) {
        return rc;
    }
    if (t < 0 || t >= PF_MDEG_PER_REV || corr < -PF_CORR_LIMIT_MDEG || corr > PF_CORR_LIMIT_MDEG) {
        return PF_ERR_OUT_OF_RANGE;
    }
    if (busy()) {
        return PF_ERR_BUSY;
    }
    rc = pf_cal_put(&pf_st.set, t, corr);
    if (rc == PF_OK) {
        ln_key(c->out, "cal");
        ln_u64(c->out, pf_st.set.ncal);
    }
    return rc;
}

static int cmd_set(cmd_ctx *c)
{
    if (pf_streq_ci(c->argv[0], "cal")) {
        return set_cal(c);
    }
    int i = find_key(c->argv[0]);
    if (i < 0) {
        return PF_ERR_UNKNOWN_KEY;
    }
    if (c->argc != 2) {
        return PF_ERR_BAD_SYNTAX;
    }
    int32_t v;
    int rc = parse_value(&keys[i], c->argv[1], &v);
    if (rc != PF_OK) {
        return rc;
    }
    if (v < keys[i].min || v > keys[i].max) {
        return PF_ERR_OUT_OF_RANGE;
    }
    if (busy()) {
        return PF_ERR_BUSY;
    }
    *key_slot(i) = v;
    put_key(c->out, i);
    return PF_OK;
}

static int cmd_clear(cmd_ctx *c)
{
    if (pf_streq_ci(c->argv[0], "err")) {
        pf_st.err = 0;
        pf_st.flags &= (uint8_t)~PF_FLAG_LOST_STEPS;
        return PF_OK;
    }
    if (!pf_streq_ci(c->argv[0], "cal")) {
        return PF_ERR_UNKNOWN_KEY;
    }
    if (busy()) {
        return PF_ERR_BUSY;
    }
    pf_st.set.ncal = 0;
    ln_str(c->out, " cal=0");
    return PF_OK;
}

static int cmd_save(cmd_ctx *c)
{
    (void)c;
    if (busy()) {
        return PF_ERR_BUSY;
    }
    int rc = pf_settings_save(&pf_st.set);
    if (rc == PF_OK) {
        pf_st.flags &= (uint8_t)~PF_FLAG_DEFAULTS;
    }
    return rc;
}

static const cmd_def commands[] = {
    {"HELLO", cmd_hello, 0, 0},   {"VERSION", cmd_version, 0, 0}, {"STATUS", cmd_status, 0, 0},
    {"MOVE", cmd_move, 1, 1},     {"HOME", cmd_home, 0, 0},       {"STOP", cmd_stop, 0, 0},
    {"STREAM", cmd_stream, 1, 1}, {"GET", cmd_get, 0, 1},         {"SET", cmd_set, 2, 3},
    {"CLEAR", cmd_clear, 1, 1},   {"SAVE", cmd_save, 0, 0},
};

/* ---- line reader --------------------------------------------------------------------------- */

static int hex_val(char ch)
{
    if (ch >= '0' && ch <= '9') {
        return ch - '0';
    }
    if (ch >= 'a' && ch <= 'f') {
        return ch - 'a' + 10;
    }
    if (ch >= 'A' && ch <= 'F') {
        return ch - 'A' + 10;
    }
    return -1;
}

/* Strip a trailing "*HH" after checking it. Returns 0 or PF_ERR_BAD_CHECKSUM. */
static int check_sum(char *s, int len)
{
    int star = -1;
    for (int i = 0; i < len; i++) {
        if (s[i] == '*') {
            star = i;
        }
    }
    if (star < 0) {
        return PF_OK;
    }
    int end = len;
    while (end > star + 1 && is_blank(s[end - 1])) {
        end--;
    }
    if (end != star + 3 || hex_val(s[star + 1]) < 0 || hex_val(s[star + 2]) < 0) {
        return PF_ERR_BAD_CHECKSUM;
    }
    uint8_t x = 0;
    for (int i = 0; i < star; i++) {
        x ^= (uint8_t)s[i];
    }
    if (x != (uint8_t)(hex_val(s[star + 1]) * 16 + hex_val(s[star + 2]))) {
        return PF_ERR_BAD_CHECKSUM;
    }
    s[star] = '\0';
    return PF_OK;
}

/* Parse "@TAG" at s[*i]; returns 1 with a tag, 0 without, -1 for a malformed one. */
static int parse_tag(const char *s, int *i, uint32_t *tag)
{
    if (s[*i] != '@') {
        return 0;
    }
    int j = *i + 1;
    uint32_t v = 0;
    int n = 0;
    while (s[j] >= '0' && s[j] <= '9' && n < 10) {
        v = v * 10u + (uint32_t)(s[j++] - '0');
        n++;
    }
    if (n < 1 || n > 9 || (s[j] != '\0' && !is_blank(s[j]) && s[j] != '*')) {
        return -1;
    }
    *i = j;
    *tag = v;
    return 1;
}

static void reply_start(pf_line *l, const char *word, int has_tag, uint32_t tag)
{
    ln_reset(l);
    ln_str(l, word);
    if (has_tag) {
        ln_char(l, '@');
        ln_u64(l, tag);
    }
}

static void reply_err(int has_tag, uint32_t tag, int code)
{
    pf_line l;
    reply_start(&l, "err", has_tag, tag);
    ln_char(&l, ':');
    ln_u64(&l, (uint64_t)code);
    ln_char(&l, ' ');
    ln_str(&l, pf_err_text(code));
    pf_tx_line(&l, PF_PRIO_HIGH);
}

static int split_words(char *s, char **words)
{
    int n = 0;
    while (*s) {
        while (is_blank(*s)) {
            *s++ = '\0';
        }
        if (!*s) {
            break;
        }
        if (n == MAX_WORDS) {
            return MAX_WORDS + 1;
        }
        words[n++] = s;
        while (*s && !is_blank(*s)) {
            s++;
        }
    }
    return n;
}

static int dispatch(char *text, cmd_ctx *c)
{
    char *words[MAX_WORDS];
    int n = split_words(text, words);
    if (n == 0) {
        return PF_ERR_BAD_SYNTAX;
    }
    for (unsigned i = 0; i < sizeof(commands) / sizeof(commands[0]); i++) {
        const cmd_def *d = &commands[i];
        if (!pf_streq_ci(words[0], d->name)) {
            continue;
        }
        c->argc = n - 1;
        if (c->argc < d->min_args || c->argc > d->max_args) {
            return PF_ERR_BAD_SYNTAX;
        }
        for (int k = 0; k < c->argc; k++) {
            c->argv[k] = words[k + 1];
        }
        return d->fn(c);
    }
    return PF_ERR_UNKNOWN_COMMAND;
}

static void run_line(char *s, int len, uint8_t flags)
{
    s[len] = '\0';
    int i = 0;
    while (is_blank(s[i])) {
        i++;
    }
    if (s[i] == '\0' && flags == 0) {
        return; /* blank: no reply */
    }
    uint32_t tag = 0;
    int tagged = parse_tag(s, &i, &tag);
    int has_tag = tagged > 0;
    int rc = PF_OK;
    if (flags & LF_LOST) {
        rc = PF_ERR_RX_OVERFLOW;
    } else if (flags & LF_TOO_LONG) {
        rc = PF_ERR_LINE_TOO_LONG;
    } else if (flags & LF_BAD_CHAR) {
        rc = PF_ERR_BAD_CHAR;
    } else if (tagged < 0) {
        rc = PF_ERR_BAD_TAG;
    } else {
        rc = check_sum(s, len);
    }
    if (rc != PF_OK) {
        reply_err(has_tag, tag, rc);
        return;
    }
    pf_line out;
    reply_start(&out, "ok", has_tag, tag);
    cmd_ctx c = {0};
    c.out = &out;
    rc = dispatch(s + i, &c);
    if (rc != PF_OK) {
        reply_err(has_tag, tag, rc);
        return;
    }
    pf_tx_line(&out, PF_PRIO_HIGH);
    if (c.done_now) {
        pf_event_done();
    }
}

void pf_cmds_byte(uint8_t c)
{
    switch (c) {
    case 0x00: /* bytes were lost before this one */
        pf_st.line_flags |= LF_LOST;
        return;
    case 0x18: /* Ctrl-X: drop the partial line */
        pf_st.line_len = 0;
        pf_st.line_flags = 0;
        return;
    case '\r':
    case '\n':
        run_line(pf_st.line, pf_st.line_len, pf_st.line_flags);
        pf_st.line_len = 0;
        pf_st.line_flags = 0;
        return;
    default:
        break;
    }
    if ((c < 0x20 && c != '\t') || c >= 0x7F) {
        pf_st.line_flags |= LF_BAD_CHAR;
    }
    if (pf_st.line_len < PF_LINE_IN_MAX) {
        pf_st.line[pf_st.line_len++] = (char)c;
    } else {
        pf_st.line_flags |= LF_TOO_LONG;
    }
}
