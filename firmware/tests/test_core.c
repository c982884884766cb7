/* The core through the host HAL, as the simulator sees it: lines in, lines and steps out. */
#include <stdlib.h>
#include <string.h>

#include "host_io.h"
#include "pf_core.h"
#include "pf_fmt.h"
#include "pf_host.h"
#include "ptest.h"

#define HOME_AT 4417 /* shaft µstep where the flag trips, an arbitrary place */
#define S 1000000ull

static void fresh(void)
{
    pf_host_flash_wipe();
    pf_host_set_home_sensor_present(1);
    pf_host_set_position_usteps(0);
    pf_host_set_home_sensor_usteps(HOME_AT);
    hio_boot(42, 1);
}

static const char *ask(const char *text, const char *prefix)
{
    hio_flush();
    hio_send(text);
    return hio_wait(prefix, 0);
}

static void home(void)
{
    hio_flush();
    hio_send("HOME\n");
    const char *l = hio_wait("[EV:HOMED", 20 * S);
    CHECK(l != NULL);
}

static void test_banner_on_reset(void)
{
    pf_host_flash_wipe();
    pf_host_init(42, 9);
    pf_host_step(hio_now_us);
    const char *l = hio_line();
    CHECK(l && strncmp(l, "POLCTL fw=", 10) == 0);
    CHECK(l && strcmp(hio_field(l, "boot"), "9") == 0);
    CHECK(l && strlen(hio_field(l, "serial")) == 24);
    CHECK(l && strcmp(hio_field(l, "proto"), "1") == 0);
}

static void test_hello_banner_then_ok(void)
{
    fresh();
    hio_flush();
    hio_send("@1 HELLO\n");
    const char *l = hio_line();
    CHECK(l && strncmp(l, "POLCTL ", 7) == 0);
    l = hio_line();
    CHECK(l && strcmp(l, "ok@1 proto=1") == 0);
}

static void test_unhomed_claims_no_position(void)
{
    fresh();
    const char *l = ask("@2 STATUS\n", "ok@2");
    CHECK(l && strcmp(hio_field(l, "deg"), "?") == 0 && strcmp(hio_field(l, "tgt"), "?") == 0);
    CHECK(l && strcmp(hio_field(l, "homed"), "0") == 0);
    CHECK(l && strcmp(hio_field(l, "flags"), "0x01") == 0); /* wiped flash: defaults */
    l = ask("@3 MOVE 45\n", "err@3");
    CHECK(l && strncmp(l, "err@3:9 ", 8) == 0);
    CHECK(pf_host_position_usteps() == 0);
}

static void test_home_finds_the_flag(void)
{
    fresh();
    pf_host_set_position_usteps(-777); /* the shaft is wherever it was left */
    hio_boot(42, 1);
    home();
    /* the index is the flag's + edge; 0° (zero 0, no table) is exactly on it */
    CHECK(pf_host_position_usteps() == HOME_AT);
    const char *l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "deg"), "0.000") == 0);
    CHECK(l && strcmp(hio_field(l, "homed"), "1") == 0 && strcmp(hio_field(l, "pos"), "0") == 0);
}

static void test_home_starting_on_the_flag(void)
{
    fresh();
    pf_host_set_position_usteps(HOME_AT + 10); /* inside the 64-µstep flag */
    hio_boot(42, 1);
    home();
    /* it backed off and came back to the same edge, not one turn further */
    CHECK(pf_host_position_usteps() == HOME_AT);
}

static void test_home_without_sensor_fails(void)
{
    fresh();
    pf_host_set_home_sensor_present(0);
    hio_send("HOME\n");
    const char *l = hio_wait("[EV:FAULT", 30 * S);
    CHECK(l && strcmp(hio_field(l, "code"), "14") == 0);
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "homed"), "0") == 0 && strcmp(hio_field(l, "err"), "14") == 0);
    /* it gave up after two revolutions, plus the ramp down */
    CHECK(pf_host_position_usteps() >= 25600 && pf_host_position_usteps() < 25700);
}

/* Move and check the steps against the profile the ok line promised. */
static void move_and_check(const char *deg, int32_t expect_steps)
{
    int32_t start = pf_host_position_usteps();
    uint64_t t[8192];
    int8_t d[8192];
    while (pf_host_step_log(t, d, 8192) > 0) {
    }
    char cmd[32];
    snprintf(cmd, sizeof(cmd), "@5 MOVE %s\n", deg);
    uint64_t t_cmd = hio_now_us;
    const char *l = ask(cmd, "ok@5");
    CHECK_MSG(l && hio_field_ll(l, "steps") == expect_steps, "%s: %s", deg, l ? l : "(none)");
    long long planned_us = l ? hio_field_ll(l, "us") : 0;
    l = hio_wait("[EV:DONE", 5 * S);
    CHECK(l != NULL);
    CHECK_MSG(l && hio_field_ll(l, "us") == planned_us, "%s: %s", deg, l ? l : "");
    CHECK(pf_host_position_usteps() - start == expect_steps);
    size_t n = pf_host_step_log(t, d, 8192);
    CHECK(n == (size_t)abs(expect_steps));
    if (n > 0) {
        /* the last pulse lands at the planned time after the command's main-loop pass */
        CHECK_MSG(t[n - 1] - t_cmd == (uint64_t)planned_us, "last step at %llu, planned %lld",
                  (unsigned long long)(t[n - 1] - t_cmd), planned_us);
    }
}

static void test_moves_to_the_four_angles(void)
{
    fresh();
    home();
    move_and_check("45", 1600);
    move_and_check("90.000", 1600);
    move_and_check("135", 1600);
    move_and_check("0", -4800);
    move_and_check("270", -3200); /* the shorter way */
    move_and_check("90", 6400);   /* a tie goes + */
    move_and_check("10", -2844);  /* 10° -> round(355.56) = 356 µsteps */
    const char *l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "deg"), "10.013") == 0); /* 356 × 0.028125° */
}

static void test_retried_move_runs_once(void)
{
    fresh();
    home();
    int32_t start = pf_host_position_usteps();
    hio_flush();
    hio_send("@5 MOVE 45\n");
    hio_run_us(100000);
    hio_send("@5 MOVE 45\n"); /* a retry after a lost reply */
    hio_send("@6 MOVE 45\n");
    int dones = 0, dups = 0;
    const char *l;
    hio_run_us(2 * S);
    while ((l = hio_line()) != NULL) {
        dones += strncmp(l, "[EV:DONE", 8) == 0;
        dups += strstr(l, "dup=1") != NULL;
    }
    CHECK(dones == 1 && dups == 2);
    CHECK(pf_host_position_usteps() - start == 1600);
    /* and idle at the target: a MOVE there moves nothing but still reports DONE */
    hio_flush();
    hio_send("@7 MOVE 45\n");
    l = hio_line();
    CHECK(l && strcmp(l, "ok@7 tgt=45.000 steps=0 us=0") == 0);
    l = hio_line();
    CHECK(l && strncmp(l, "[EV:DONE deg=45.000", 19) == 0);
    CHECK(pf_host_position_usteps() - start == 1600);
}

static void test_other_target_while_moving_is_busy(void)
{
    fresh();
    home();
    hio_send("MOVE 90\n");
    const char *l = ask("@8 MOVE 45\n", "err@8");
    CHECK(l && strncmp(l, "err@8:10 ", 9) == 0);
    l = ask("@9 SET vmax 100\n", "err@9");
    CHECK(l && strncmp(l, "err@9:10 ", 9) == 0);
}

static void test_reset_mid_move_forgets_position(void)
{
    fresh();
    home();
    hio_send("MOVE 90\n");
    hio_run_us(200000);
    int32_t shaft = pf_host_position_usteps();
    CHECK(shaft > HOME_AT && shaft < HOME_AT + 3200);
    hio_boot(42, 2);
    hio_run_us(S);
    CHECK(pf_host_position_usteps() == shaft); /* the MCU stopped stepping */
    const char *l = ask("@1 HELLO\n", "POLCTL");
    CHECK(l && strcmp(hio_field(l, "boot"), "2") == 0);
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "homed"), "0") == 0 && strcmp(hio_field(l, "deg"), "?") == 0);
    home();
    /* the search went on round to the flag: the same place, one turn further */
    CHECK((pf_host_position_usteps() - HOME_AT) % 12800 == 0);
}

static void test_stop_ramps_down(void)
{
    fresh();
    home();
    hio_send("MOVE 180\n");
    hio_run_us(500000);
    int32_t at_stop = pf_host_position_usteps();
    hio_flush();
    hio_send("@4 STOP\n");
    const char *l = hio_wait("[EV:STOPPED", S);
    CHECK(l != NULL);
    int32_t ramp = pf_host_position_usteps() - at_stop;
    /* from 3200 µsteps/s at 160000 µsteps/s²: v²/2A = 32 steps, +1 for the step in flight */
    CHECK_MSG(ramp >= 31 && ramp <= 34, "ramp of %d steps", ramp);
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "flags"), "0x09") == 0 && strcmp(hio_field(l, "moving"), "0") == 0);
    l = ask("@5 STOP\n", "ok@5"); /* idle: still ok */
    CHECK(l != NULL);
}

static void test_realtime_bytes(void)
{
    fresh();
    home();
    hio_flush();
    hio_send("MOVE 1?80\n"); /* '?' is taken out of the line: MOVE 180, plus one frame */
    const char *l = hio_wait("<", 0);
    CHECK(l != NULL);
    l = hio_wait("ok", 0);
    CHECK(l && strcmp(hio_field(l, "tgt"), "180.000") == 0);
    hio_run_us(300000);
    int32_t before = pf_host_position_usteps();
    hio_send("\x18");
    l = hio_wait("[EV:FAULT", 0);
    CHECK(l && strcmp(hio_field(l, "code"), "17") == 0);
    hio_run_us(S);
    CHECK(pf_host_position_usteps() == before); /* stopped at once */
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "err"), "17") == 0);
    ask("CLEAR ERR\n", "ok");
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "err"), "0") == 0);
    hio_send("HOM\x18");
    l = ask("@3 STATUS\n", "ok@3"); /* the partial line was dropped */
    CHECK(l != NULL);
}

static void test_tags_and_checksums(void)
{
    fresh();
    char line[64];
    const char *body = "@77 STATUS";
    unsigned x = 0;
    for (const char *p = body; *p; p++) {
        x ^= (unsigned char)*p;
    }
    snprintf(line, sizeof(line), "%s*%02X\n", body, x);
    const char *l = ask(line, "ok@77 <");
    CHECK(l != NULL);
    snprintf(line, sizeof(line), "%s*%02X\n", body, x ^ 1u);
    l = ask(line, "err");
    CHECK(l && strncmp(l, "err@77:7 ", 9) == 0);
    l = ask("@12a STATUS\n", "err");
    CHECK(l && strncmp(l, "err:8 ", 6) == 0);
    l = ask("@1234567890 STATUS\n", "err");
    CHECK(l && strncmp(l, "err:8 ", 6) == 0);
    l = ask("@999999999 status\n", "ok@999999999");
    CHECK(l != NULL);
}

static void test_bad_lines_get_one_error_each(void)
{
    fresh();
    char longline[300];
    memset(longline, 'A', 200);
    strcpy(longline + 200, "\n");
    struct {
        const char *line;
        const char *reply;
    } cases[] = {
        {"@1 FROB\n", "err@1:1 unknown command"},
        {"@2 MOVE\n", "err@2:2 bad syntax"},
        {"@3 MOVE 1.2345\n", "err@3:3 bad number"},
        {"@4 MOVE 360\n", "err@4:4 out of range"},
        {"@5 STATUS\x01\n", "err@5:6 bad char"},
        {"@6 GET speed\n", "err@6:11 unknown key"},
        {"@7 STREAM 51\n", "err@7:4 out of range"},
        {"@8 SET vmax 99\n", "err@8:4 out of range"},
        {"@9 SET zero 1.5.\n", "err@9:3 bad number"},
        {"@10 get vmax extra words\n", "err@10:2 bad syntax"},
        {longline, "err:5 line too long"},
        {"@11\n", "err@11:2 bad syntax"},
    };
    for (unsigned i = 0; i < sizeof(cases) / sizeof(cases[0]); i++) {
        hio_flush();
        hio_send(cases[i].line);
        const char *l = hio_line();
        CHECK_MSG(l && strcmp(l, cases[i].reply) == 0, "%u: got '%s'", i, l ? l : "(none)");
        CHECK(hio_line() == NULL);
    }
    hio_flush();
    hio_send("\n\r\n   \t \n");
    CHECK(hio_line() == NULL); /* blank lines: no reply */
}

static void test_settings_persist_across_reset(void)
{
    fresh();
    const char *l = ask("SET vmax 6400\n", "ok");
    CHECK(l && strcmp(l, "ok vmax=6400") == 0);
    ask("SET zero -1.500\n", "ok");
    ask("SET CAL 45 0.021\n", "ok");
    ask("SAVE\n", "ok");
    ask("SET vmax 100\n", "ok"); /* not saved: gone after the reset */
    hio_boot(42, 2);
    l = ask("GET\n", "ok");
    CHECK(l && strcmp(l, "ok vmax=6400 amax=160000 vhome=1600 zero=-1.500 ncal=1") == 0);
    l = ask("GET CAL\n", "ok");
    CHECK(l && strcmp(l, "ok cal=1 45.000:0.021") == 0);
    l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "flags"), "0x00") == 0);
    pf_host_flash_wipe();
    hio_boot(42, 3);
    l = ask("GET vmax\n", "ok");
    CHECK(l && strcmp(l, "ok vmax=3200") == 0);
}

static void test_zero_and_correction_move_the_shaft(void)
{
    fresh();
    ask("SET zero 1.000\n", "ok");
    home();
    /* 1.000° -> round(35.56) = 36 µsteps past the index */
    CHECK(pf_host_position_usteps() == HOME_AT + 36);
    ask("SET CAL 45 0.021\n", "ok");
    ask("MOVE 45\n", "ok");
    CHECK(hio_wait("[EV:DONE", 2 * S) != NULL);
    /* 45 + 1 + 0.021 = 46.021° -> round(1636.3) = 1636 */
    CHECK(pf_host_position_usteps() == HOME_AT + 1636);
    const char *l = ask("STATUS\n", "ok");
    /* 1636 µsteps = 46.0125°, minus zero and correction: 44.9915 -> reported within 0.0141° */
    int32_t mdeg = 0;
    CHECK(l && pf_parse_mdeg(hio_field(l, "deg"), &mdeg) == 0);
    CHECK_MSG(abs(mdeg - 45000) <= 14, "reported %d mdeg", mdeg);
}

static void test_lost_steps_are_caught(void)
{
    fresh();
    home();
    ask("MOVE 180\n", "ok");
    CHECK(hio_wait("[EV:DONE", 3 * S) != NULL);
    /* the shaft slips 20 µsteps behind the MCU's back */
    pf_host_set_position_usteps(pf_host_position_usteps() + 20);
    ask("MOVE 0\n", "ok"); /* 180 -> 0 goes +, over the flag */
    const char *l = hio_wait("[EV:FAULT", 3 * S);
    CHECK(l && strcmp(hio_field(l, "code"), "15") == 0);
}

static void test_stream_rate(void)
{
    fresh();
    ask("STREAM 10\n", "ok");
    hio_flush();
    hio_run_us(2 * S);
    int frames = 0;
    const char *l;
    while ((l = hio_line()) != NULL) {
        frames += l[0] == '<';
    }
    CHECK_MSG(frames >= 20 && frames <= 21, "%d frames in 2 s at 10 Hz", frames);
    ask("HELLO\n", "ok"); /* a new session starts quiet */
    hio_flush();
    hio_run_us(S);
    CHECK(hio_line() == NULL);
}

static void test_device_time_is_the_callers(void)
{
    fresh();
    hio_run_us(1234000);
    const char *l = ask("STATUS\n", "ok");
    CHECK(l && strcmp(hio_field(l, "t"), "1234") == 0);
    CHECK(pf_host_time_us() == 1234000);
}

static void test_line_length_limit_is_64(void)
{
    fresh();
    char line[80];
    /* "@1 GET vmax" padded with blanks to exactly 64 bytes: accepted */
    snprintf(line, sizeof(line), "%-64s\n", "@1 GET vmax");
    const char *l = ask(line, "");
    CHECK(l && strcmp(l, "ok@1 vmax=3200") == 0);
    snprintf(line, sizeof(line), "%-65s\n", "@2 GET vmax");
    l = ask(line, "");
    CHECK(l && strcmp(l, "err@2:5 line too long") == 0);
    l = ask("@3 GET vmax\n", ""); /* resynchronised at the line end */
    CHECK(l && strcmp(l, "ok@3 vmax=3200") == 0);
}

static void test_full_tx_drops_frames_not_replies(void)
{
    fresh();
    hio_send("STREAM 50\n");
    /* nobody reads for 10 s: 500 frames would be 45 kB, the ring holds 1 kB */
    for (int i = 0; i < 10000; i++) {
        hio_now_us += 1000u;
        pf_host_step(hio_now_us);
    }
    hio_send("@4 STATUS\n");
    const char *l = hio_wait("ok@4", 0);
    CHECK(l != NULL);
    CHECK(l && (strtol(hio_field(l, "flags"), NULL, 16) & 0x02) != 0);
    hio_send("STREAM 0\n");
}

static void test_crlf_and_case(void)
{
    fresh();
    hio_flush();
    hio_send("@1 get VMAX\r\n@2 Get Vhome\r@3 status\n");
    const char *l = hio_line();
    CHECK(l && strcmp(l, "ok@1 vmax=3200") == 0);
    l = hio_line();
    CHECK(l && strcmp(l, "ok@2 vhome=1600") == 0);
    l = hio_line();
    CHECK(l && strncmp(l, "ok@3 <IDLE|", 11) == 0);
    CHECK(hio_line() == NULL); /* CR LF is one line end: no reply for an empty line */
}

static void test_lost_bytes_spoil_their_line(void)
{
    /* what a USB driver without flow control would do: bytes past a full ring are lost */
    fresh();
    for (int i = 0; i < 300; i++) {
        pf_core_rx_byte('A');
    }
    hio_flush();
    pf_host_step(hio_now_us); /* the main loop empties the ring */
    pf_core_rx_byte('\n');
    hio_send("@1 STATUS\n");
    const char *l = hio_line();
    CHECK_MSG(l && strcmp(l, "err:16 rx overflow") == 0, "got '%s'", l ? l : "(none)");
    l = hio_line();
    CHECK(l && strncmp(l, "ok@1 <", 6) == 0 && strcmp(hio_field(l, "flags"), "0x05") == 0);
    l = ask("@2 STATUS\n", "ok@2"); /* reported once */
    CHECK(l && strcmp(hio_field(l, "flags"), "0x01") == 0);
}

static void test_dtr_edges(void)
{
    /* the chip HAL reports DTR through pf_core_host_open; its logic is the core's */
    fresh();
    ask("STREAM 20\n", "ok");
    hio_flush();
    pf_core_host_open(1);
    hio_run_us(1000);
    CHECK(hio_wait("POLCTL ", 0) != NULL); /* the port was opened: banner */
    pf_core_host_open(1);
    hio_flush();
    hio_run_us(1000);
    const char *l;
    while ((l = hio_line()) != NULL) {
        CHECK(strncmp(l, "POLCTL", 6) != 0); /* no edge, no banner */
    }
    pf_core_host_open(0);
    hio_run_us(1000);
    hio_flush();
    hio_run_us(500000);
    CHECK(hio_line() == NULL); /* closed: streaming stopped */
}

const ptest_case tests_core[] = {
    {"dtr_edges", test_dtr_edges},
    {"lost_bytes_spoil_their_line", test_lost_bytes_spoil_their_line},
    {"line_length_limit_is_64", test_line_length_limit_is_64},
    {"full_tx_drops_frames_not_replies", test_full_tx_drops_frames_not_replies},
    {"crlf_and_case", test_crlf_and_case},
    {"banner_on_reset", test_banner_on_reset},
    {"hello_banner_then_ok", test_hello_banner_then_ok},
    {"unhomed_claims_no_position", test_unhomed_claims_no_position},
    {"home_finds_the_flag", test_home_finds_the_flag},
    {"home_starting_on_the_flag", test_home_starting_on_the_flag},
    {"home_without_sensor_fails", test_home_without_sensor_fails},
    {"moves_to_the_four_angles", test_moves_to_the_four_angles},
    {"retried_move_runs_once", test_retried_move_runs_once},
    {"other_target_while_moving_is_busy", test_other_target_while_moving_is_busy},
    {"reset_mid_move_forgets_position", test_reset_mid_move_forgets_position},
    {"stop_ramps_down", test_stop_ramps_down},
    {"realtime_bytes", test_realtime_bytes},
    {"tags_and_checksums", test_tags_and_checksums},
    {"bad_lines_get_one_error_each", test_bad_lines_get_one_error_each},
    {"settings_persist_across_reset", test_settings_persist_across_reset},
    {"zero_and_correction_move_the_shaft", test_zero_and_correction_move_the_shaft},
    {"lost_steps_are_caught", test_lost_steps_are_caught},
    {"stream_rate", test_stream_rate},
    {"device_time_is_the_callers", test_device_time_is_the_callers},
    {NULL, NULL},
};
