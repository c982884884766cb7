/* Trapezoidal motion in integer microsteps, run one step at a time from the step-timer interrupt.
 * The step times are a closed-form function of the step index (PROTOCOL.md §5), so the host can
 * predict a move to the microsecond and no error accumulates from step to step. */
#ifndef PF_MOTION_H
#define PF_MOTION_H

#include <stdint.h>

#define PF_USTEPS_PER_REV 12800
#define PF_MOTION_MAX_STEPS (1u << 21) /* keeps every 64-bit product in pf_profile_t_us exact */

typedef struct {
    uint32_t steps;     /* D, microsteps, > 0 */
    uint32_t v;         /* cruise speed V, µsteps/s */
    uint32_t a;         /* acceleration A, µsteps/s² */
    uint8_t triangle;   /* 1 when D·A < V²: the cruise speed is never reached */
    uint64_t total_us;  /* T: time of the last step */
} pf_profile;

/* Plan a move of steps microsteps (1..PF_MOTION_MAX_STEPS) from rest to rest. */
void pf_profile_plan(pf_profile *p, uint32_t steps, uint32_t v, uint32_t a);
/* Time of step k (0..steps) after the start, µs, rounded down; t(0) = 0, t(steps) = total_us. */
uint64_t pf_profile_t_us(const pf_profile *p, uint32_t k);
uint64_t pf_isqrt64(uint64_t x);

enum pf_edge_action {
    PF_EDGE_IGNORE = 0, /* a + edge of the home sensor is only checked against the index */
    PF_EDGE_DECEL = 1,  /* latch the edge and ramp down (homing search) */
    PF_EDGE_HALT = 2,   /* latch the edge and stop on that step (slow homing approach) */
};

/* State shared between the main loop and the step interrupt. */
typedef struct {
    volatile int32_t pos;          /* µsteps emitted since reset, signed */
    volatile uint8_t running;
    volatile uint8_t stop_req;     /* main -> ISR: ramp down now */
    volatile uint8_t stopped_early;/* the run ended before its planned last step */
    volatile uint8_t edge_seen;
    volatile int32_t edge_pos;     /* pos right after the step that tripped the sensor */
    volatile uint8_t lost_steps;   /* an index check failed (ISR -> main) */
    uint8_t edge_action;
    uint8_t check_index;           /* homed: check every + edge against origin */
    int32_t origin;                /* pos of the index when homed */
    int8_t dir;
    pf_profile prof;
    uint32_t k;                    /* steps done, in the profile's numbering */
    int64_t t_off_us;              /* profile time + t_off = time since the run started */
    uint64_t t_prev_us;
    uint32_t last_iv_us;
    uint64_t start_us;             /* device time of the start and of the last step */
    uint64_t end_us;
    uint8_t prev_sensor;
} pf_motion;

extern pf_motion pf_mot;

void pf_motion_init(void);
/* Start a run (the motor must be stopped). Returns 0, or -1 for a bad argument. */
int pf_motion_start(int8_t dir, uint32_t steps, uint32_t v, uint32_t a, uint8_t edge_action);
/* Ask for a ramp down at the present acceleration; the ISR plans it at the next step. */
void pf_motion_request_stop(void);
/* Stop the timer now. */
void pf_motion_abort(void);
/* The step-timer interrupt, after each STEP pulse: returns the µs to the next pulse, 0 = stop. */
uint32_t pf_motion_on_step(void);

#endif
