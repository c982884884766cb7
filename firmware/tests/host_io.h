/* Drive the host build as the simulator does: bytes in, time forward, lines out. */
#ifndef HOST_IO_H
#define HOST_IO_H

#include <stddef.h>
#include <stdint.h>

#define HIO_LINE_MAX 256

/* Power-on (pf_host_init) at caller time hio_now_us; the step log is drained and dropped. */
void hio_boot(uint32_t uid_seed, uint32_t boot_count);
extern uint64_t hio_now_us;
/* Send text (no time passes; one main-loop pass runs). */
void hio_send(const char *text);
/* Let time pass in 1 ms ticks. */
void hio_run_us(uint64_t us);
/* Next device line (CR LF removed) or NULL when none is queued. */
const char *hio_line(void);
/* Run up to timeout_us until a line that starts with prefix arrives; NULL on timeout. Lines
 * before it are skipped. */
const char *hio_wait(const char *prefix, uint64_t timeout_us);
/* Forget queued lines. */
void hio_flush(void);
/* Value of " key=" (or "|key=") in line, as text up to the next separator; "" when absent. */
const char *hio_field(const char *line, const char *key);
long long hio_field_ll(const char *line, const char *key);

#endif
