/* What the portable core needs from a board. The chip HAL (ch32/) and the host HAL (host/)
 * implement it; the core includes nothing else that is board specific. */
#ifndef PF_HAL_H
#define PF_HAL_H

#include <stddef.h>
#include <stdint.h>

/* Device time since reset, microseconds. In the step callback it is the time of that step. */
uint64_t hal_micros(void);

/* Set DIR (+1 or -1), then start the step timer: the first pulse comes interval_us from now and
 * every later one when pf_motion_on_step() says. Called only while the timer is stopped. */
void hal_motion_start(int8_t dir, uint32_t interval_us);

/* Stop the step timer at once (abort). No pulse is emitted after it returns. */
void hal_motion_stop(void);

/* Level of the home sensor: 1 while the flag is in the sensor. */
int hal_home_sensor(void);

/* The 96-bit chip UID, three words in address order. */
void hal_uid(uint32_t uid[3]);

/* Resets counted since the flash was first written; incremented by the HAL at boot. */
uint32_t hal_boot_count(void);

/* The settings page: len <= 256 bytes, read and (erase + program) written whole.
 * hal_flash_write returns 0 on success. Only called while the motor is stopped. */
void hal_flash_read(void *dst, size_t len);
int hal_flash_write(const void *src, size_t len);

/* Interrupt mask for the short sections that touch state shared with the step callback. */
uint32_t hal_irq_save(void);
void hal_irq_restore(uint32_t state);

/* New bytes are waiting in the TX ring (pf_core_tx_read); the HAL may start a USB IN transfer. */
void hal_tx_kick(void);

#endif
