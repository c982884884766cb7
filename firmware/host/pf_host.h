/* The controller core built for the PC (libpolarcore.so): what the simulated controller in sim/
 * drives, through ctypes. Time passes only through pf_host_step; nothing reads the wall clock.
 *
 * What lasts across pf_host_init (a reset of the MCU) and what does not:
 * - the MCU (core state, rings, device clock, homed) restarts from power-on;
 * - the shaft does not move on a reset: pf_host_position_usteps and the home sensor position keep
 *   their values, and the undrained step log is kept;
 * - the flash page (settings and the correction table written by SAVE) persists, as on the chip,
 *   until pf_host_flash_wipe(). */
#ifndef PF_HOST_H
#define PF_HOST_H

#include <stddef.h>
#include <stdint.h>

/* Power-on reset of the MCU. uid_seed makes the 96-bit UID (banner serial=); boot_count is what
 * the banner reports as boot=. */
void pf_host_init(uint32_t uid_seed, uint32_t boot_count);
/* Bytes from the USB host. Never drops: when the receive ring is full the main loop runs
 * (without time passing), as a USB device NAKs until it has room. */
void pf_host_rx(const uint8_t *data, size_t len);
/* Advance the MCU to now_us: run the step-timer ISR for every step due up to now, then the main
 * loop once. now_us is on the caller's clock and must not go backwards; the device clock (t=)
 * starts at 0 on the first call after pf_host_init. Steps keep their exact times however far
 * apart the calls are, but main-loop work (a line received, the next homing phase, a frame) waits
 * for the next call: call at least every millisecond to match the chip's main-loop latency. */
void pf_host_step(uint64_t now_us);
/* Drain bytes the device sent (USB IN); returns how many. */
size_t pf_host_tx(uint8_t *buf, size_t cap);
/* Step pulses actually emitted, signed: the shaft, in µsteps, kept across resets. */
int32_t pf_host_position_usteps(void);
/* Drain step edges: time (caller's clock, µs) and direction (+1/-1) of each pulse, oldest
 * first. The log holds the last 65536 steps; older undrained ones are dropped. */
size_t pf_host_step_log(uint64_t *t_us, int8_t *dir, size_t cap);
/* Where the home flag trips: the sensor reads active for shaft positions in
 * [pos, pos + 64) modulo 12800 µsteps (a 1.8° flag), so a + approach trips at pos. */
void pf_host_set_home_sensor_usteps(int32_t pos);

/* Additions. */
/* Erase the flash page: the next pf_host_init loads the defaults (flags=0x01). */
void pf_host_flash_wipe(void);
/* Place the shaft (before the first move of a simulation; the MCU cannot know it). */
void pf_host_set_position_usteps(int32_t pos);
/* Device time, µs since reset. */
uint64_t pf_host_time_us(void);
/* Steps dropped from the step log since pf_host_init. */
uint64_t pf_host_step_log_dropped(void);
/* Unplug (0) or plug (1) the home sensor; unplugged, it never trips (homing fails). */
void pf_host_set_home_sensor_present(int present);
/* Is the step timer running (a move, stop ramp or homing phase in progress)? */
int pf_host_moving(void);

#endif
