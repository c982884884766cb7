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

/* Command-shaped input, valid and not, with time passing in between: moves, stops, aborts and
 * homing really run. Properties: one reply per line; a status never claims a position while
 * homed=0; and while homed=1 its pos agrees with the shaft (the host HAL's ground truth). */
#define FUZZ_HOME_AT 3001
#define N_COMMANDS 20000

static const char *pick(const char *const *list, unsigned n)
{
    return list[rnd() % n];
}

static int status_consistent(const char *l)
{
    /* hio_field's buffer is reused: compare each field before asking for the next */
    int homed = strcmp(hio_field(l, "homed"), "1") == 0;
    if (!homed) {
        return strcmp(hio_field(l, "homed"), "0") == 0 && strcmp(hio_field(l, "deg"), "?") == 0 &&
               strcmp(hio_field(l, "tgt"), "?") == 0;
    }
    long long pos = hio_field_ll(l, "pos");
    long long d = ((long long)pf_host_position_usteps() - FUZZ_HOME_AT - pos) % 12800;
    return d == 0 && strcmp(hio_field(l, "deg"), "?") != 0;
}

static void test_fuzz_command_sequences(void)
{
    /* verbs with their usual argument count and a weight: MOVE most often, HOME and STOP
     * rarely, so that homing (a few seconds) often gets to finish */
    static const struct {
        const char *verb;
        unsigned args, weight;
    } verbs[] = {{"MOVE", 1, 16}, {"move", 1, 4}, {"HOME", 0, 1},  {"STOP", 0, 1},
                 {"STATUS", 0, 2}, {"SET", 2, 2}, {"GET", 1, 2},   {"STREAM", 1, 1},
                 {"CLEAR", 1, 1},  {"HELLO", 0, 1}, {"SAVE", 0, 1}};
    unsigned total_weight = 0;
    for (unsigned k = 0; k < sizeof(verbs) / sizeof(verbs[0]); k++) {
        total_weight += verbs[k].weight;
    }
    static const char *const keys[] = {"vmax", "amax", "vhome", "zero", "cal", "err", "bogus"};
    static const char *const numbers[] = {"0", "45", "90.000", "135", "359.999", "360", "-1",
                                          "12.5", "1.2345", "x", "100", "20000", "1000000",
                                          "50", "3", "1600", "3200", "6400"};
    rng_state = 0x9E3779B97F4A7C15ull;
    pf_host_flash_wipe();
    pf_host_set_home_sensor_present(1);
    pf_host_set_position_usteps(0);
    pf_host_set_home_sensor_usteps(FUZZ_HOME_AT);
    hio_boot(9, 1);
    hio_flush();
    n_expect = n_seen = 0;
    bad_output = 0;
    int statuses = 0, inconsistent = 0, homed_seen = 0;
    char cmd[96];
    for (int i = 0; i < N_COMMANDS; i++) {
        unsigned v = 0;
        for (unsigned w = rnd() % total_weight; w >= verbs[v].weight; v++) {
            w -= verbs[v].weight;
        }
        int n = snprintf(cmd, sizeof(cmd), "@%d %s", i, verbs[v].verb);
        for (unsigned a = rnd() % 4 == 0 ? rnd() % 4 : verbs[v].args; a > 0; a--) {
            const char *word = rnd() % 2 ? pick(keys, sizeof(keys) / sizeof(keys[0])) : pick(numbers, sizeof(numbers) / sizeof(numbers[0]));
            n += snprintf(cmd + n, sizeof(cmd) - (size_t)n, " %s", word);
        }
        uint32_t r = rnd() % 256;
        if (r == 0) {
            cmd[n++] = '!';
        } else if (r == 1) {
            cmd[n++] = 0x18;
        }
        cmd[n++] = '\n';
        feed((const uint8_t *)cmd, (size_t)n);
        hio_run_us(1000u * (rnd() % 300)); /* up to 0.3 s between commands */
        snprintf(cmd, sizeof(cmd), "@%d STATUS\n", N_COMMANDS + i);
        for (const char *p = cmd; *p; p++) {
            model_byte((uint8_t)*p);
        }
        pf_host_rx((const uint8_t *)cmd, strlen(cmd));
        pf_host_step(hio_now_us);
        const char *l;
        while ((l = hio_line()) != NULL) {
            if (strncmp(l, "ok@", 3) == 0 && strstr(l, " <") != NULL) {
                statuses++;
                homed_seen += strcmp(hio_field(l, "homed"), "1") == 0;
                if (!status_consistent(l)) {
                    inconsistent++;
                    fprintf(stderr, "status against the shaft at %d: %s\n",
                            pf_host_position_usteps(), l);
                }
            }
            if ((l[0] == 'o' || l[0] == 'e') && n_seen < n_expect) {
                n_seen++;
            }
        }
    }
    feed((const uint8_t *)"\n", 1);
    CHECK_MSG(n_seen == n_expect, "%zu lines, %zu replies", n_expect, n_seen);
    CHECK(inconsistent == 0);
    CHECK(statuses >= N_COMMANDS); /* every STATUS of ours was answered */
    CHECK(homed_seen > N_COMMANDS / 10); /* the run spent real time homed */
    fprintf(stderr, "command fuzz: %d commands, %d statuses (%d homed)\n", N_COMMANDS, statuses,
            homed_seen);
}

const ptest_case tests_fuzz[] = {
    {"fuzz_random_strings", test_fuzz_random_strings},
    {"fuzz_command_sequences", test_fuzz_command_sequences},
    {NULL, NULL},
};
