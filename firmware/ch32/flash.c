/* Data in flash: the settings page and the boot counter, in two 4 KB sectors of their own at the
 * top of the 64 KB (the linker script keeps code below 56 KB). Standard programming, STM32F1
 * style: unlock with two keys, 4 KB sector erase, half-word program (ch32v203.md §8 keys).
 *
 * The boot counter is a tally so that a boot erases nothing: each boot clears one more half-word
 * of its sector, and only every 2046th boot erases it (keeping the count in its first two
 * half-words). A power cut during a boot can therefore never wipe the settings. */
#include "board.h"
#include "ch32_regs.h"
#include "hal.h"

/* Through the flash's own addresses, not the boot alias at 0. */
#define BOOT_SECTOR 0x0800E000u
#define SETTINGS_SECTOR 0x0800F000u
#define SECTOR_BYTES 4096u
#define SETTINGS_BYTES 256u
#define TALLY_FIRST 2u /* half-words 0 and 1 hold the count carried over from the last erase */
#define TALLY_END (SECTOR_BYTES / 2u)
#define MARK 0x0000u

/* An erased CH32V203 sector reads 0xE339 in every half-word, not 0xFFFF (armink/EasyFlash issue
 * #178, quoting the reference manual; azhel12/Zhele PR #45; cnlohr/ch32fun PR #932). Both count
 * as blank, so the tally works whichever a part shows. */
static int blank(uint16_t v)
{
    return v == 0xE339u || v == 0xFFFFu;
}

static uint32_t boot_count;

static volatile uint16_t *half(uint32_t sector, uint32_t i)
{
    return (volatile uint16_t *)(uintptr_t)(sector + 2u * i);
}

static void wait_idle(void)
{
    while (FLASH_STATR & FLASH_BSY) {
    }
}

/* Erase sector (when erase) and program n half-words of data from half-word first. Interrupts are
 * off throughout: the CPU stalls on flash while it is busy. Returns 0 when all read back. */
static int flash_write(uint32_t sector, int erase, uint32_t first, const uint16_t *data, uint32_t n)
{
    uint32_t irq = hal_irq_save();
    FLASH_KEYR = FLASH_KEY1;
    FLASH_KEYR = FLASH_KEY2;
    FLASH_STATR = FLASH_EOP | FLASH_PGERR | FLASH_WRPRTERR;
    if (erase) {
        FLASH_CTLR |= FLASH_PER;
        FLASH_ADDR = sector;
        FLASH_CTLR |= FLASH_STRT;
        wait_idle();
        FLASH_CTLR &= ~FLASH_PER;
    }
    FLASH_CTLR |= FLASH_PG;
    for (uint32_t i = 0; i < n; i++) {
        *half(sector, first + i) = data[i];
        wait_idle();
    }
    FLASH_CTLR &= ~FLASH_PG;
    uint32_t err = FLASH_STATR & (FLASH_PGERR | FLASH_WRPRTERR);
    FLASH_CTLR |= FLASH_LOCK;
    hal_irq_restore(irq);
    for (uint32_t i = 0; err == 0 && i < n; i++) {
        err = *half(sector, first + i) != data[i];
    }
    return err == 0 ? 0 : -1;
}

void flash_count_boot(void)
{
    uint16_t lo = *half(BOOT_SECTOR, 0), hi = *half(BOOT_SECTOR, 1);
    uint32_t carried = blank(lo) && blank(hi) ? 0u : lo | (uint32_t)hi << 16; /* 0: never written */
    uint32_t marks = 0;
    while (TALLY_FIRST + marks < TALLY_END && !blank(*half(BOOT_SECTOR, TALLY_FIRST + marks))) {
        marks++;
    }
    boot_count = carried + marks + 1u;
    if (TALLY_FIRST + marks < TALLY_END) {
        static const uint16_t mark = MARK;
        (void)flash_write(BOOT_SECTOR, 0, TALLY_FIRST + marks, &mark, 1);
    } else {
        uint16_t base[2] = {(uint16_t)boot_count, (uint16_t)(boot_count >> 16)};
        (void)flash_write(BOOT_SECTOR, 1, 0, base, 2);
    }
}

uint32_t hal_boot_count(void)
{
    return boot_count;
}

void hal_flash_read(void *dst, size_t len)
{
    uint8_t *d = (uint8_t *)dst;
    for (size_t i = 0; i < len && i < SETTINGS_BYTES; i++) {
        d[i] = *(volatile const uint8_t *)(uintptr_t)(SETTINGS_SECTOR + i);
    }
}

int hal_flash_write(const void *src, size_t len)
{
    uint16_t image[SETTINGS_BYTES / 2u];
    const uint8_t *s = (const uint8_t *)src;
    if (len > SETTINGS_BYTES) {
        return -1;
    }
    for (uint32_t i = 0; i < SETTINGS_BYTES / 2u; i++) {
        uint32_t lo = 2u * i < len ? s[2u * i] : 0xFFu;
        uint32_t hi = 2u * i + 1u < len ? s[2u * i + 1u] : 0xFFu;
        image[i] = (uint16_t)(lo | hi << 8);
    }
    return flash_write(SETTINGS_SECTOR, 1, 0, image, SETTINGS_BYTES / 2u);
}
