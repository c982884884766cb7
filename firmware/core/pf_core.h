/* The controller core: protocol, motion, homing, calibration. A HAL calls these five entry
 * points; nothing in the core blocks or waits for the host. */
#ifndef PF_CORE_H
#define PF_CORE_H

#include <stddef.h>
#include <stdint.h>

#define PF_FW_VERSION "0.1.0"
#define PF_PROTO_VERSION 1

/* Power-on state: settings from flash, homed=0, banner queued. */
void pf_core_init(void);
/* One received byte (USB OUT, may run in the USB interrupt). Real-time bytes act here. */
void pf_core_rx_byte(uint8_t c);
/* Free room in the receive ring; the USB driver NAKs OUT packets that would not fit. */
size_t pf_core_rx_free(void);
/* One pass of the main loop: finish motion phases, run received lines, stream. */
void pf_core_poll(void);
/* Bytes for the host (USB IN); returns how many were copied. */
size_t pf_core_tx_read(uint8_t *buf, size_t cap);
size_t pf_core_tx_pending(void);
/* DTR changed (USB only): 1 = a host opened the port. */
void pf_core_host_open(int open);

#endif
