/* Pins and clocks of the controller board, and what the chip HAL files share. */
#ifndef BOARD_H
#define BOARD_H

#include <stdint.h>

#define HCLK_HZ 96000000u    /* HSE 8 MHz × 12: USB needs 48, 96 or 144 MHz (spec §3) */
#define TIM3_CLK_HZ 96000000u /* APB1 = HCLK/2, timers run at 2×PCLK1 (spec §3, inferred) */
#define STEP_PULSE_US 5u     /* STEP high time until the YKA2204MA datasheet says otherwise */

/* GPIOA pins */
#define PIN_HOME 0u  /* home sensor, active low, internal pull-up */
#define PIN_EN 4u    /* driver enable, active low */
#define PIN_DIR 5u
#define PIN_STEP 6u  /* TIM3_CH1 */

/* flash.c: count this boot in flash (before anything else writes flash) */
void flash_count_boot(void);

/* usb_cdc.c */
void usb_init(void);
void usb_poll(void);

/* step_timer.c */
void step_timer_init(void);

/* vectors.c handlers call these */
void step_timer_isr(void);
void usb_isr(void);

#endif
