/* Garbage in: 10^5 random byte strings and 2000 over-long lines. The core must neither crash nor
 * hang, must answer every line exactly once and in order, and must answer every line that cannot
 * be a command with an error. The expected replies come from a line splitter written here from
 * PROTOCOL.md §2, not from the core's reader. */
#include <stdint.h>
#include <string.h>

#include "host_io.h"
#include "pf_host.h"
#include "ptest.h"

#define N_STRINGS 100000
#define N_LONG 2000

static uint64_t rng_state;
static uint32_t rnd(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

/* What the device must answer to each line: '-' error, '?' either (a line that might be a
 * command), counted in order. */
static char expect[1 << 20];
static size_t n_expect, n_seen;
static char line[1024];
static size_t line_len;
static int line_long, line_bad;

static const char *const command_words[] = {"hello", "version", "status", "move",  "home", "stop",
                                            "stream", "get",    "set",    "clear", "save"};

static int is_blank(char c)
{
    return c == ' ' || c == '\t';
}

static int word_is_command(const char *w, size_t n)
{
    for (unsigned i = 0; i < sizeof(command_words) / sizeof(command_words[0]); i++) {
        size_t k = strlen(command_words[i]);
        if (n != k) {
            continue;
        }
        size_t j = 0;
        while (j < k && (w[j] | 0x20) == command_words[i][j]) {
            j++;
        }
        if (j == k) {
            return 1;
        }
    }
    return 0;
}

static void end_line(void)
{
    int blank = 1;
    for (size_t i = 0; i < line_len; i++) {
        blank &= is_blank(line[i]);
    }
    if (!(blank && !line_long && !line_bad)) {
        int maybe = 0;
        if (!line_long && !line_bad) {
            /* any word, cut at '*', that names a command */
            size_t i = 0;
            while (i < line_len) {
                while (i < line_len && is_blank(line[i])) {
                    i++;
                }
                size_t j = i;
                while (j < line_len && !is_blank(line[j]) && line[j] != '*') {
                    j++;
                }
                maybe |= word_is_command(line + i, j - i);
                while (j < line_len && !is_blank(line[j])) {
                    j++;
                }
                i = j;
            }
        }
        if (n_expect < sizeof(expect)) {
            expect[n_expect++] = maybe ? '?' : '-';
        }
    }
    line_len = 0;
    line_long = line_bad = 0;
}

static void model_byte(uint8_t c)
{
    if (c == '?' || c == '!') {
        return;
    }
    if (c == 0x18) {
        line_len = 0;
        line_long = line_bad = 0;
        return;
    }
    if (c == '\r' || c == '\n') {
        end_line();
        return;
    }
    if ((c < 0x20 && c != '\t') || c >= 0x7F) {
        line_bad = 1;
    }
    if (line_len < 64) {
        line[line_len++] = (char)c;
    } else {
        line_long = 1;
    }
}

static int bad_output;

static void check_replies(void)
{
    const char *l;
    while ((l = hio_line()) != NULL) {
        if (l[0] == '<' || l[0] == '[' || strncmp(l, "POLCTL ", 7) == 0) {
            continue;
        }
        int is_ok = strncmp(l, "ok", 2) == 0 && (l[2] == '\0' || l[2] == ' ' || l[2] == '@');
        int is_err = strncmp(l, "err", 3) == 0 && (l[3] == ':' || l[3] == '@');
        if (!is_ok && !is_err) {
            bad_output++;
            fprintf(stderr, "malformed device line: '%s'\n", l);
            continue;
        }
        if (n_seen >= n_expect) {
            bad_output++;
            fprintf(stderr, "reply without a line: '%s'\n", l);
            continue;
        }
        char want = expect[n_seen++];
        if (want == '-' && !is_err) {
            bad_output++;
            fprintf(stderr, "garbage line %zu answered '%s'\n", n_seen, l);
        }
    }
}

static void feed(const uint8_t *buf, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        model_byte(buf[i]);
    }
    pf_host_rx(buf, n);
    hio_run_us(1000);
    check_replies();
}

static void test_fuzz_random_strings(void)
{
    rng_state = 0x2545F4914F6CDD1Dull;
    pf_host_flash_wipe();
    pf_host_set_home_sensor_present(1);
    pf_host_set_home_sensor_usteps(100);
    hio_boot(7, 1);
    hio_flush();
    n_expect = n_seen = 0;
    line_len = 0;
    line_long = line_bad = 0;
    bad_output = 0;
    uint8_t buf[128];
    for (int s = 0; s < N_STRINGS; s++) {
        size_t n = 1 + rnd() % 96;
        int printable = (s & 1) != 0; /* half of them printable: they reach the parser */
        for (size_t i = 0; i < n; i++) {
            uint32_t r = rnd();
            buf[i] = printable ? (uint8_t)(0x20 + r % 95) : (uint8_t)r;
        }
        if (rnd() % 4 != 0) {
            buf[n - 1] = '\n';
        }
        feed(buf, n);
    }
    for (int s = 0; s < N_LONG; s++) {
        size_t n = 65 + rnd() % 900;
        static uint8_t big[1024];
        for (size_t i = 0; i < n; i++) {
            big[i] = (uint8_t)(0x21 + rnd() % 94);
            if (big[i] == '?' || big[i] == '!') {
                big[i] = 'x';
            }
        }
        big[n] = '\n';
        size_t before = n_expect;
        feed(big, n + 1);
        CHECK(n_expect == before + 1);
    }
    feed((const uint8_t *)"\n", 1);
    CHECK_MSG(bad_output == 0, "%d wrong or malformed replies", bad_output);
    CHECK_MSG(n_seen == n_expect, "%zu lines, %zu replies", n_expect, n_seen);
    fprintf(stderr, "fuzz: %d strings + %d over-long lines, %zu lines answered\n", N_STRINGS,
            N_LONG, n_seen);
    /* still alive and sane afterwards */
    hio_flush();
    hio_send("\x18\n@1 HELLO\n");
    CHECK(hio_wait("ok@1 proto=1", 30000000ull) != NULL);
    hio_send("@2 STATUS\n");
    CHECK(hio_wait("ok@2 <", 0) != NULL);
}

const ptest_case tests_fuzz[] = {
    {"fuzz_random_strings", test_fuzz_random_strings},
    {NULL, NULL},
};
