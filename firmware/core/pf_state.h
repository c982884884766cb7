/* State of the core shared by its two halves (pf_core.c: motion phases, frames, events;
 * pf_cmds.c: line reader and command handlers). Not for HALs. */
#ifndef PF_STATE_H
#define PF_STATE_H

#include <stdint.h>

#include "pf_cal.h"
#include "pf_fmt.h"
#include "pf_ring.h"

#define PF_LINE_IN_MAX 64  /* host line length limit, PROTOCOL.md §2 */
#define PF_RX_RING 256
#define PF_TX_RING 1024

/* flags= bits, PROTOCOL.md §3 */
#define PF_FLAG_DEFAULTS 0x01u
#define PF_FLAG_TX_DROP 0x02u
#define PF_FLAG_RX_LOST 0x04u
#define PF_FLAG_STOPPED 0x08u
#define PF_FLAG_LOST_STEPS 0x10u

enum pf_mode { PF_IDLE = 0, PF_MOVING, PF_HOMING };
enum pf_prio { PF_PRIO_LOW = 0, PF_PRIO_HIGH = 1 };

typedef struct {
    pf_settings set;
    uint8_t flags;
    uint8_t mode;
    uint8_t home_phase;
    uint8_t stopping;       /* STOP was asked for the running move or homing */
    uint8_t homed;
    uint8_t err;            /* last fault code, 0 = none */
    int32_t tgt_mdeg;       /* target of the last accepted move */
    uint64_t home_start_us;
    uint32_t stream_hz;
    uint64_t next_frame_ms;
    uint32_t uid[3];
    uint32_t boot;
    /* line reader */
    char line[PF_LINE_IN_MAX + 1];
    uint8_t line_len;
    uint8_t line_flags;
    /* rings and the flags the receive interrupt raises */
    pf_ring rx, tx;
    uint8_t rx_store[PF_RX_RING];
    uint8_t tx_store[PF_TX_RING];
    volatile uint8_t rt_status, rt_stop, rt_abort, rx_lost, rx_marker_due;
    volatile uint8_t host_open, host_open_edge, host_close_edge;
} pf_state;

extern pf_state pf_st;

/* Queue one line (without "\r\n"). Low-priority lines (status frames) keep room for replies. */
void pf_tx_line(pf_line *l, uint8_t prio);
void pf_send_banner(void);
void pf_format_frame(pf_line *l);
/* Start a move of the calibrated target; returns the signed µsteps and sets *us to its time. */
int32_t pf_start_move(int32_t target_mdeg, uint64_t *us);
void pf_start_homing(void);
void pf_event_done(void);
/* Position from the index when homed, since reset when not. */
int32_t pf_pos_display(void);

/* pf_cmds.c: one byte of a host line (real-time bytes already removed). */
void pf_cmds_byte(uint8_t c);

#endif
