/* Main-loop half of the core: motion phases (moves, homing), status frames, events, the
 * banner and the transmit ring. */
#include "pf_core.h"

#include "hal.h"
#include "pf_errors.h"
#include "pf_motion.h"
#include "pf_state.h"

pf_state pf_st;

#define TX_RESERVE 256u          /* room kept for replies and events when frames are queued */
#define HOME_SEARCH_USTEPS (2u * PF_USTEPS_PER_REV)
#define HOME_BACKOFF_USTEPS 320u /* 9°: clear of the flag before the slow approach */
#define HOME_APPROACH_USTEPS (2u * HOME_BACKOFF_USTEPS)

enum home_phase { HP_CLEAR = 0, HP_SEARCH, HP_BACKOFF, HP_APPROACH, HP_GOTO_ZERO };

const char *pf_err_text(int code)
{
    switch (code) {
#define PF_ERR_CASE(c, name, text) \
    case c:                        \
        return text;
        PF_ERROR_LIST(PF_ERR_CASE)
#undef PF_ERR_CASE
    default:
        return "";
    }
}

static uint64_t now_ms(void)
{
    return hal_micros() / 1000u;
}

void pf_tx_line(pf_line *l, uint8_t prio)
{
    /* ln_char keeps two bytes free, so the terminator always fits */
    l->buf[l->len++] = '\r';
    l->buf[l->len++] = '\n';
    size_t need = l->len + (prio == PF_PRIO_LOW ? TX_RESERVE : 0u);
    if (pf_ring_free(&pf_st.tx) < need || !pf_ring_put(&pf_st.tx, l->buf, l->len)) {
        pf_st.flags |= PF_FLAG_TX_DROP;
        return;
    }
    hal_tx_kick();
}

void pf_send_banner(void)
{
    pf_line l;
    ln_reset(&l);
    ln_str(&l, "POLCTL fw=" PF_FW_VERSION " proto=");
    ln_u64(&l, PF_PROTO_VERSION);
    ln_key(&l, "serial");
    for (int i = 0; i < 3; i++) {
        ln_hex32(&l, pf_st.uid[i]);
    }
    ln_key(&l, "boot");
    ln_u64(&l, pf_st.boot);
    ln_key(&l, "up");
    ln_u64(&l, now_ms());
    pf_tx_line(&l, PF_PRIO_HIGH);
}

int32_t pf_pos_display(void)
{
    return pf_st.homed ? pf_mot.pos - pf_mot.origin : pf_mot.pos;
}

/* sep key= then the angle, or "?" while the position is unknown */
static void ln_angle(pf_line *l, char sep, const char *key, int32_t mdeg)
{
    ln_char(l, sep);
    ln_str(l, key);
    ln_char(l, '=');
    if (pf_st.homed) {
        ln_mdeg(l, mdeg);
    } else {
        ln_char(l, '?');
    }
}

static int32_t reported_mdeg(void)
{
    return pf_reported_mdeg(&pf_st.set, pf_mot.pos - pf_mot.origin);
}

void pf_format_frame(pf_line *l)
{
    static const char *const names[] = {"IDLE", "MOVING", "HOMING"};
    ln_char(l, '<');
    ln_str(l, names[pf_st.mode]);
    ln_angle(l, '|', "deg", reported_mdeg());
    ln_angle(l, '|', "tgt", pf_st.tgt_mdeg);
    ln_str(l, "|pos=");
    ln_i32(l, pf_pos_display());
    ln_str(l, "|moving=");
    ln_char(l, pf_mot.running ? '1' : '0');
    ln_str(l, "|homed=");
    ln_char(l, pf_st.homed ? '1' : '0');
    ln_str(l, "|err=");
    ln_u64(l, pf_st.err);
    ln_str(l, "|flags=0x");
    ln_hex8(l, (uint8_t)(pf_st.flags | (pf_st.rx_lost ? PF_FLAG_RX_LOST : 0u)));
    ln_str(l, "|t=");
    ln_u64(l, now_ms() & 0xFFFFFFFFu);
    ln_char(l, '>');
    /* a frame reports drops once */
    pf_st.flags &= (uint8_t)~(PF_FLAG_TX_DROP | PF_FLAG_RX_LOST);
    pf_st.rx_lost = 0;
}

static void event_start(pf_line *l, const char *name)
{
    ln_reset(l);
    ln_str(l, "[EV:");
    ln_str(l, name);
}

static void event_end(pf_line *l)
{
    ln_key(l, "t");
    ln_u64(l, now_ms() & 0xFFFFFFFFu);
    ln_char(l, ']');
    pf_tx_line(l, PF_PRIO_HIGH);
}

static uint64_t run_us(void)
{
    return pf_mot.end_us - pf_mot.start_us;
}

void pf_event_done(void)
{
    pf_line l;
    event_start(&l, "DONE");
    ln_angle(&l, ' ', "deg", reported_mdeg());
    ln_angle(&l, ' ', "tgt", pf_st.tgt_mdeg);
    ln_key(&l, "pos");
    ln_i32(&l, pf_pos_display());
    ln_key(&l, "us");
    ln_u64(&l, run_us());
    event_end(&l);
}

static void event_stopped(void)
{
    pf_line l;
    event_start(&l, "STOPPED");
    ln_angle(&l, ' ', "deg", reported_mdeg());
    ln_key(&l, "pos");
    ln_i32(&l, pf_pos_display());
    event_end(&l);
}

static void fault(uint8_t code)
{
    pf_st.err = code;
    pf_line l;
    event_start(&l, "FAULT");
    ln_key(&l, "code");
    ln_u64(&l, code);
    ln_char(&l, ' ');
    ln_str(&l, pf_err_text(code));
    event_end(&l);
}

int32_t pf_start_move(int32_t target_mdeg, uint64_t *us)
{
    int32_t goal = pf_target_usteps(&pf_st.set, target_mdeg);
    int32_t here = (pf_mot.pos - pf_mot.origin) % PF_USTEPS_PER_REV;
    int32_t delta = goal - (here < 0 ? here + PF_USTEPS_PER_REV : here);
    /* the shorter way round, + on a tie */
    if (delta > PF_USTEPS_PER_REV / 2) {
        delta -= PF_USTEPS_PER_REV;
    } else if (delta <= -PF_USTEPS_PER_REV / 2) {
        delta += PF_USTEPS_PER_REV;
    }
    pf_st.tgt_mdeg = target_mdeg;
    pf_st.stopping = 0;
    pf_st.flags &= (uint8_t)~PF_FLAG_STOPPED;
    *us = 0;
    if (delta == 0) {
        pf_mot.start_us = pf_mot.end_us = hal_micros();
        return 0;
    }
    uint32_t n = (uint32_t)(delta < 0 ? -delta : delta);
    pf_motion_start(delta < 0 ? -1 : 1, n, pf_st.set.vmax, pf_st.set.amax, PF_EDGE_IGNORE);
    *us = pf_mot.prof.total_us;
    pf_st.mode = PF_MOVING;
    return delta;
}

void pf_start_homing(void)
{
    pf_st.homed = 0;
    pf_mot.check_index = 0;
    pf_st.stopping = 0;
    pf_st.mode = PF_HOMING;
    pf_st.home_start_us = hal_micros();
    if (hal_home_sensor()) {
        /* on the flag already: step back off it first, or the search would need a whole turn */
        pf_st.home_phase = HP_CLEAR;
        pf_motion_start(-1, HOME_BACKOFF_USTEPS, pf_st.set.vhome, pf_st.set.amax,
                        PF_EDGE_IGNORE);
        return;
    }
    pf_st.home_phase = HP_SEARCH;
    pf_motion_start(1, HOME_SEARCH_USTEPS, pf_st.set.vhome, pf_st.set.amax, PF_EDGE_DECEL);
}

/* The position is unknown again (homing did not end). */
static void unhome(void)
{
    pf_st.homed = 0;
    pf_mot.check_index = 0;
}

static void homing_failed(void)
{
    pf_st.mode = PF_IDLE;
    unhome();
    fault(PF_ERR_HOME_FAILED);
}

/* The run of one homing phase has ended: start the next one. */
static void homing_step(void)
{
    switch (pf_st.home_phase) {
    case HP_CLEAR:
        pf_st.home_phase = HP_SEARCH;
        pf_motion_start(1, HOME_SEARCH_USTEPS, pf_st.set.vhome, pf_st.set.amax, PF_EDGE_DECEL);
        return;
    case HP_SEARCH: {
        if (!pf_mot.edge_seen) {
            homing_failed();
            return;
        }
        uint32_t past = (uint32_t)(pf_mot.pos - pf_mot.edge_pos);
        pf_st.home_phase = HP_BACKOFF;
        pf_motion_start(-1, past + HOME_BACKOFF_USTEPS, pf_st.set.vhome, pf_st.set.amax,
                        PF_EDGE_IGNORE);
        return;
    }
    case HP_BACKOFF: {
        uint32_t slow = pf_st.set.vhome / 4u;
        pf_st.home_phase = HP_APPROACH;
        pf_motion_start(1, HOME_APPROACH_USTEPS, slow, pf_st.set.amax, PF_EDGE_HALT);
        return;
    }
    case HP_APPROACH: {
        if (!pf_mot.edge_seen) {
            homing_failed();
            return;
        }
        pf_mot.origin = pf_mot.edge_pos;
        pf_mot.check_index = 1;
        pf_st.homed = 1;
        pf_st.err = 0;
        pf_st.flags &= (uint8_t)~PF_FLAG_LOST_STEPS;
        pf_st.home_phase = HP_GOTO_ZERO;
        uint64_t us;
        if (pf_start_move(0, &us) != 0) {
            pf_st.mode = PF_HOMING;
            return;
        }
    }
        /* already at 0°: done */
        /* fall through */
    case HP_GOTO_ZERO:
    default: {
        pf_st.mode = PF_IDLE;
        pf_line l;
        event_start(&l, "HOMED");
        ln_angle(&l, ' ', "deg", reported_mdeg());
        ln_key(&l, "pos");
        ln_i32(&l, pf_pos_display());
        ln_key(&l, "idx");
        ln_i32(&l, pf_mot.origin);
        ln_key(&l, "us");
        ln_u64(&l, hal_micros() - pf_st.home_start_us);
        event_end(&l);
        return;
    }
    }
}

/* A run ended (the ISR stopped the timer): report it or go on homing. */
static void run_finished(void)
{
    if (pf_st.stopping) {
        if (pf_st.mode == PF_HOMING) {
            unhome();
        }
        pf_st.stopping = 0;
        pf_st.mode = PF_IDLE;
        pf_st.flags |= PF_FLAG_STOPPED;
        event_stopped();
        return;
    }
    if (pf_st.mode == PF_HOMING) {
        homing_step();
        return;
    }
    pf_st.mode = PF_IDLE;
    pf_event_done();
}

static void realtime(void)
{
    if (pf_st.rt_abort) {
        pf_st.rt_abort = 0;
        if (pf_st.mode != PF_IDLE) {
            pf_motion_abort();
            if (pf_st.mode == PF_HOMING) {
                unhome();
            }
            pf_st.mode = PF_IDLE;
            pf_st.stopping = 0;
            pf_st.flags |= PF_FLAG_STOPPED;
            fault(PF_ERR_ABORTED);
        }
    }
    if (pf_st.rt_stop) {
        pf_st.rt_stop = 0;
        if (pf_st.mode != PF_IDLE) {
            pf_st.stopping = 1;
            pf_motion_request_stop();
        }
    }
    if (pf_st.rt_status) {
        pf_st.rt_status = 0;
        pf_line l;
        ln_reset(&l);
        pf_format_frame(&l);
        pf_tx_line(&l, PF_PRIO_LOW);
    }
}

void pf_core_init(void)
{
    pf_state zero = {0};
    pf_st = zero;
    pf_ring_init(&pf_st.rx, pf_st.rx_store, PF_RX_RING);
    pf_ring_init(&pf_st.tx, pf_st.tx_store, PF_TX_RING);
    pf_motion_init();
    if (pf_settings_load(&pf_st.set) != 0) {
        pf_st.flags |= PF_FLAG_DEFAULTS;
    }
    hal_uid(pf_st.uid);
    pf_st.boot = hal_boot_count();
    pf_send_banner();
}

void pf_core_rx_byte(uint8_t c)
{
    switch (c) {
    case '?':
        pf_st.rt_status = 1;
        return;
    case '!':
        pf_st.rt_stop = 1;
        return;
    case 0x18:
        pf_st.rt_abort = 1;
        break; /* also goes in-band: the line reader drops the partial line there */
    case 0x00:
        c = 0x7F; /* 0x00 marks lost bytes in the ring; a NUL from the host is a bad char */
        break;
    default:
        break;
    }
    if (pf_st.rx_marker_due) {
        if (!pf_ring_put_byte(&pf_st.rx, 0x00)) {
            return;
        }
        pf_st.rx_marker_due = 0;
    }
    if (!pf_ring_put_byte(&pf_st.rx, c)) {
        pf_st.rx_marker_due = 1;
        pf_st.rx_lost = 1;
    }
}

size_t pf_core_rx_free(void)
{
    return pf_ring_free(&pf_st.rx);
}

size_t pf_core_tx_read(uint8_t *buf, size_t cap)
{
    return pf_ring_get(&pf_st.tx, buf, cap);
}

size_t pf_core_tx_pending(void)
{
    return pf_ring_used(&pf_st.tx);
}

void pf_core_host_open(int open)
{
    if (open && !pf_st.host_open) {
        pf_st.host_open_edge = 1;
    } else if (!open && pf_st.host_open) {
        pf_st.host_close_edge = 1;
    }
    pf_st.host_open = (uint8_t)(open != 0);
}

void pf_core_poll(void)
{
    realtime();
    if (pf_st.host_open_edge) {
        pf_st.host_open_edge = 0;
        pf_send_banner();
    }
    if (pf_st.host_close_edge) {
        /* nobody reads: stop streaming (the HAL discards TX while DTR is low) */
        pf_st.host_close_edge = 0;
        pf_st.stream_hz = 0;
    }
    if (pf_st.mode != PF_IDLE && !pf_mot.running) {
        run_finished();
    }
    if (pf_mot.lost_steps) {
        pf_mot.lost_steps = 0;
        pf_st.flags |= PF_FLAG_LOST_STEPS;
        fault(PF_ERR_LOST_STEPS);
    }
    uint8_t c;
    /* bounded: at most one ring's worth per pass, so the main loop never stalls on input */
    for (int n = 0; n < PF_RX_RING && pf_ring_get(&pf_st.rx, &c, 1) == 1; n++) {
        pf_cmds_byte(c);
        realtime();
    }
    if (pf_st.stream_hz) {
        uint64_t t = now_ms();
        if (t >= pf_st.next_frame_ms) {
            uint64_t period = 1000u / pf_st.stream_hz;
            pf_st.next_frame_ms = (t - pf_st.next_frame_ms > period) ? t + period
                                                                     : pf_st.next_frame_ms + period;
            pf_line l;
            ln_reset(&l);
            pf_format_frame(&l);
            pf_tx_line(&l, PF_PRIO_LOW);
        }
    }
}
