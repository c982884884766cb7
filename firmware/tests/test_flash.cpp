/* The chip's flash code (ch32/flash.c: boot tally and settings page) on the PC, against a model
 * of the FLASH controller and of the two data sectors, mapped at their own addresses
 * (0x0800_E000 and 0x0800_F000) so that flash.c runs unchanged.
 *
 * The model follows ../shared/specs/ch32v203.md §8 (unlock with KEY1 then KEY2, 4 KB sector erase
 * with PER + ADDR + STRT, half-word programming with PG, LOCK) and one fact the spec lacks: an
 * erased CH32V203 sector reads 0xE339 in every half-word, not 0xFFFF (armink/EasyFlash issue
 * #178, which quotes the reference manual; azhel12/Zhele PR #45; cnlohr/ch32fun PR #932). The
 * tests run with both erased values. Compiled as C++ only so that register writes can be
 * intercepted. */
#include <sys/mman.h>

#include <cstdint>
#include <cstdio>
#include <cstring>
#include <vector>

#include "ch32_regs.h" /* the code's bit names; the register accessors are replaced below */

namespace fl {

constexpr uintptr_t DATA_BASE = 0x0800E000u; /* boot tally sector, then the settings sector */
constexpr uint32_t SECTOR = 4096u;
constexpr uint32_t KEY1 = 0x45670123u, KEY2 = 0xCDEF89ABu;
constexpr uint32_t PG = 1u << 0, PER = 1u << 1, STRT = 1u << 6, LOCK = 1u << 7;

uint16_t erased_value = 0xE339u;
uint16_t *mem; /* 2 sectors of half-words at DATA_BASE */
uint32_t ctlr = LOCK, statr, addr;
int key_step, erases, bad_ops;

void erase_sector(uint32_t a)
{
    uintptr_t off = (uintptr_t)a - DATA_BASE;
    if (off >= 2u * SECTOR || off % SECTOR != 0u) {
        bad_ops++; /* not one of the data sectors: code would be erased */
        return;
    }
    for (uint32_t i = 0; i < SECTOR / 2u; i++) {
        mem[(off + 2u * i) / 2u] = erased_value;
    }
    erases++;
}

struct KeyReg {
    KeyReg &operator=(uint32_t w)
    {
        if (key_step == 0 && w == KEY1) {
            key_step = 1;
        } else if (key_step == 1 && w == KEY2) {
            key_step = 0;
            ctlr &= ~LOCK;
        } else {
            key_step = 0;
            bad_ops++;
        }
        return *this;
    }
};

struct CtlrReg {
    operator uint32_t() const { return ctlr; }
    CtlrReg &operator=(uint32_t w)
    {
        if (ctlr & LOCK) {
            if (w != ctlr) {
                bad_ops++; /* a locked controller takes no command */
            }
            return *this;
        }
        ctlr = w;
        if ((w & (PER | STRT)) == (PER | STRT)) {
            erase_sector(addr);
            ctlr &= ~STRT;
        }
        return *this;
    }
    CtlrReg &operator|=(uint32_t w) { return *this = ctlr | w; }
    CtlrReg &operator&=(uint32_t w) { return *this = ctlr & w; }
};

struct StatReg {
    operator uint32_t() const { return statr; }
    StatReg &operator=(uint32_t w)
    {
        statr &= ~w; /* flags clear on a written 1; BSY never shows: operations are instant */
        return *this;
    }
};

} // namespace fl

#undef FLASH_KEYR
#undef FLASH_STATR
#undef FLASH_CTLR
#undef FLASH_ADDR
#define FLASH_KEYR (fl::KeyReg{})
#define FLASH_STATR (fl::StatReg{})
#define FLASH_CTLR (fl::CtlrReg{})
#define FLASH_ADDR fl::addr

extern "C" {
#include "board.h"
#include "hal.h"
}

#include "../ch32/flash.c"

#include "ptest.h"

int ptest_failures;

extern "C" {
uint32_t hal_irq_save(void) { return 0; }
void hal_irq_restore(uint32_t) {}
}

static bool map_sectors()
{
    if (fl::mem) {
        return true;
    }
    void *p = mmap((void *)fl::DATA_BASE, 2u * fl::SECTOR, PROT_READ | PROT_WRITE,
                   MAP_PRIVATE | MAP_ANONYMOUS | MAP_FIXED_NOREPLACE, -1, 0);
    if (p != (void *)fl::DATA_BASE) {
        std::fprintf(stderr, "cannot map the flash sectors at 0x%08lx\n",
                     (unsigned long)fl::DATA_BASE);
        return false;
    }
    fl::mem = (uint16_t *)p;
    return true;
}

/* A chip whose data sectors are erased (as after a full-chip erase): what a new board has. */
static bool blank_chip(uint16_t erased)
{
    if (!map_sectors()) {
        return false;
    }
    fl::erased_value = erased;
    for (uint32_t i = 0; i < fl::SECTOR; i++) {
        fl::mem[i] = erased;
    }
    fl::ctlr = fl::LOCK;
    fl::statr = 0;
    fl::key_step = fl::erases = fl::bad_ops = 0;
    return true;
}

/* Regression: the tally took 0xFFFF for an unused half-word, but an erased CH32V203 sector reads
 * 0xE339: a new board started counting at 0xE339E339 + 2047 and erased the sector on every boot
 * (the tally was always "full"), wearing it out and defeating "a boot erases nothing". */
static void test_boot_tally_counts_from_one_on_either_erased_value()
{
    for (uint16_t erased : {(uint16_t)0xE339u, (uint16_t)0xFFFFu}) {
        CHECK(blank_chip(erased));
        const int boots = 5000;
        int wrong = 0;
        std::vector<uint16_t> before(fl::mem, fl::mem + fl::SECTOR);
        for (int k = 1; k <= boots; k++) {
            int erases_before = fl::erases;
            std::memcpy(before.data(), fl::mem, 2u * fl::SECTOR);
            flash_count_boot();
            wrong += hal_boot_count() != (uint32_t)k;
            /* a boot programs one more tally half-word, or (when the tally is full) erases the
             * tally sector once and writes the count into its first two half-words */
            int changed = 0;
            for (uint32_t i = 0; i < fl::SECTOR; i++) {
                changed += fl::mem[i] != before[i];
            }
            if (fl::erases == erases_before) {
                CHECK_MSG(changed == 1, "boot %d changed %d half-words", k, changed);
            } else {
                CHECK(fl::erases == erases_before + 1);
            }
            CHECK(fl::ctlr & fl::LOCK); /* locked again after each write */
        }
        CHECK_MSG(wrong == 0, "%d of %d boots counted wrong (erased = 0x%04X)", wrong, boots,
                  erased);
        /* the tally holds 2046 boots: erased at boots 2047 and 4093 only */
        CHECK_MSG(fl::erases == 2, "%d erases in %d boots", fl::erases, boots);
        CHECK(fl::bad_ops == 0);
        for (uint32_t i = fl::SECTOR / 2u; i < fl::SECTOR; i++) {
            CHECK(fl::mem[i] == erased); /* the settings sector is never touched by a boot */
        }
    }
}

static void test_settings_page_written_and_read_back()
{
    for (uint16_t erased : {(uint16_t)0xE339u, (uint16_t)0xFFFFu}) {
        CHECK(blank_chip(erased));
        uint8_t page[100];
        for (unsigned i = 0; i < sizeof(page); i++) {
            page[i] = (uint8_t)(i * 37u + 11u);
        }
        CHECK(hal_flash_write(page, sizeof(page)) == 0);
        uint8_t back[100] = {0};
        hal_flash_read(back, sizeof(back));
        CHECK(std::memcmp(back, page, sizeof(page)) == 0);
        CHECK(fl::erases == 1 && fl::bad_ops == 0 && (fl::ctlr & fl::LOCK));
        for (uint32_t i = 0; i < fl::SECTOR / 2u; i++) {
            CHECK(fl::mem[i] == erased); /* the tally sector is never touched by a save */
        }
        CHECK(hal_flash_write(page, 257) == -1); /* more than the page: refused, nothing erased */
        CHECK(fl::erases == 1);
    }
}

static const ptest_case tests_flash[] = {
    {"boot_tally_counts_from_one_on_either_erased_value",
     test_boot_tally_counts_from_one_on_either_erased_value},
    {"settings_page_written_and_read_back", test_settings_page_written_and_read_back},
    {nullptr, nullptr},
};

int main(int argc, char **argv)
{
    const ptest_case *tables[] = {tests_flash};
    return ptest_main(tables, 1, argc, argv);
}
