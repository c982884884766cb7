/* Host HAL: the board simulated in memory. Single-threaded; the "interrupts" are the loop in
 * pf_host_step. */
#include "pf_host.h"

#include <string.h>

#include "hal.h"
#include "pf_core.h"
#include "pf_motion.h"

#define STEP_LOG 65536u /* power of two */
#define FLAG_WIDTH_USTEPS 64
#define FLASH_PAGE 256u

/* the MCU: cleared by pf_host_init */
static struct {
    uint64_t now_us;      /* device time */
    uint64_t epoch_us;    /* caller time of device time 0 */
    int epoch_set;
    int timer_on;
    int8_t dir;
    uint64_t next_step_us;
    uint32_t uid[3];
    uint32_t boot;
} mcu;

/* the world around it: survives resets */
static int32_t shaft_usteps;
static int32_t home_usteps;
static int home_present = 1;
static uint8_t flash[FLASH_PAGE];
static int flash_blank = 1;
static uint64_t log_t[STEP_LOG];
static int8_t log_dir[STEP_LOG];
static uint32_t log_head, log_tail;
static uint64_t log_dropped;

static uint32_t splitmix32(uint32_t *state)
{
    uint32_t z = (*state += 0x9E3779B9u);
    z = (z ^ (z >> 16)) * 0x85EBCA6Bu;
    z = (z ^ (z >> 13)) * 0xC2B2AE35u;
    return z ^ (z >> 16);
}

void pf_host_init(uint32_t uid_seed, uint32_t boot_count)
{
    memset(&mcu, 0, sizeof(mcu));
    uint32_t s = uid_seed;
    for (int i = 0; i < 3; i++) {
        mcu.uid[i] = splitmix32(&s);
    }
    mcu.boot = boot_count;
    log_dropped = 0;
    pf_core_init();
}

void pf_host_rx(const uint8_t *data, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        while (pf_core_rx_free() == 0) {
            pf_core_poll();
        }
        pf_core_rx_byte(data[i]);
    }
}

static void log_step(uint64_t t_us, int8_t dir)
{
    if (log_head - log_tail == STEP_LOG) {
        log_tail++;
        log_dropped++;
    }
    log_t[log_head % STEP_LOG] = t_us;
    log_dir[log_head % STEP_LOG] = dir;
    log_head++;
}

void pf_host_step(uint64_t now_us)
{
    if (!mcu.epoch_set) {
        mcu.epoch_set = 1;
        mcu.epoch_us = now_us;
    }
    uint64_t dev_now = now_us > mcu.epoch_us ? now_us - mcu.epoch_us : 0;
    if (dev_now < mcu.now_us) {
        dev_now = mcu.now_us; /* time never runs backwards on the device */
    }
    while (mcu.timer_on && mcu.next_step_us <= dev_now) {
        mcu.now_us = mcu.next_step_us;
        shaft_usteps += mcu.dir;
        log_step(mcu.now_us + mcu.epoch_us, mcu.dir);
        uint32_t iv = pf_motion_on_step();
        if (iv == 0) {
            mcu.timer_on = 0;
        } else {
            mcu.next_step_us += iv;
        }
    }
    mcu.now_us = dev_now;
    pf_core_poll();
}

size_t pf_host_tx(uint8_t *buf, size_t cap)
{
    return pf_core_tx_read(buf, cap);
}

int32_t pf_host_position_usteps(void)
{
    return shaft_usteps;
}

size_t pf_host_step_log(uint64_t *t_us, int8_t *dir, size_t cap)
{
    size_t n = 0;
    while (n < cap && log_tail != log_head) {
        t_us[n] = log_t[log_tail % STEP_LOG];
        dir[n] = log_dir[log_tail % STEP_LOG];
        log_tail++;
        n++;
    }
    return n;
}

void pf_host_set_home_sensor_usteps(int32_t pos)
{
    home_usteps = pos;
}

void pf_host_set_home_sensor_present(int present)
{
    home_present = present != 0;
}

void pf_host_flash_wipe(void)
{
    memset(flash, 0xFF, sizeof(flash));
    flash_blank = 1;
}

void pf_host_set_position_usteps(int32_t pos)
{
    shaft_usteps = pos;
}

uint64_t pf_host_time_us(void)
{
    return mcu.now_us;
}

uint64_t pf_host_step_log_dropped(void)
{
    return log_dropped;
}

int pf_host_moving(void)
{
    return mcu.timer_on;
}

/* ---- hal.h --------------------------------------------------------------------------------- */

uint64_t hal_micros(void)
{
    return mcu.now_us;
}

void hal_motion_start(int8_t dir, uint32_t interval_us)
{
    mcu.dir = dir;
    mcu.timer_on = 1;
    mcu.next_step_us = mcu.now_us + interval_us;
}

void hal_motion_stop(void)
{
    mcu.timer_on = 0;
}

int hal_home_sensor(void)
{
    int32_t d = (shaft_usteps - home_usteps) % PF_USTEPS_PER_REV;
    if (d < 0) {
        d += PF_USTEPS_PER_REV;
    }
    return home_present && d < FLAG_WIDTH_USTEPS;
}

void hal_uid(uint32_t uid[3])
{
    memcpy(uid, mcu.uid, sizeof(mcu.uid));
}

uint32_t hal_boot_count(void)
{
    return mcu.boot;
}

void hal_flash_read(void *dst, size_t len)
{
    if (flash_blank) {
        memset(dst, 0xFF, len);
        return;
    }
    memcpy(dst, flash, len < FLASH_PAGE ? len : FLASH_PAGE);
}

int hal_flash_write(const void *src, size_t len)
{
    if (len > FLASH_PAGE) {
        return -1;
    }
    memset(flash, 0xFF, sizeof(flash));
    memcpy(flash, src, len);
    flash_blank = 0;
    return 0;
}

uint32_t hal_irq_save(void)
{
    return 0;
}

void hal_irq_restore(uint32_t state)
{
    (void)state;
}

void hal_tx_kick(void)
{
}
