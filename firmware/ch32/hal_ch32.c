/* CH32V203 HAL: clocks, GPIO, device time, UID, and main() (the step timer is step_timer.c). */
#include "board.h"
#include "ch32_regs.h"
#include "hal.h"
#include "pf_core.h"

#define HSE_TIMEOUT 0x10000u

static void clocks_96mhz(void)
{
    RCC_CTLR |= RCC_HSION;
    RCC_CTLR |= RCC_HSEON;
    uint32_t n = 0;
    while (!(RCC_CTLR & RCC_HSERDY) && ++n < HSE_TIMEOUT) {
    }
    if (!(RCC_CTLR & RCC_HSERDY)) {
        /* No crystal: stay on HSI 8 MHz. USB then has no clock (it comes from the PLL), so the
         * board cannot be reached, and the step timer and device time, whose dividers assume
         * 96 MHz, would run 12 times slow: a board to repair, not one to use. */
        return;
    }
    /* AHB /1, APB2 /1, APB1 /2; PLL = HSE × 12; USB = PLL / 2 = 48 MHz */
    uint32_t cfg = RCC_CFGR0;
    cfg &= ~(RCC_PLLMUL_MASK | RCC_USBPRE_MASK | (1u << 17) | RCC_PLLSRC_HSE | 0x3FF0u);
    cfg |= RCC_PPRE1_DIV2 | RCC_PLLSRC_HSE | (10u << RCC_PLLMUL_SHIFT) | (1u << RCC_USBPRE_SHIFT);
    RCC_CFGR0 = cfg;
    RCC_CTLR |= RCC_PLLON;
    while (!(RCC_CTLR & RCC_PLLRDY)) {
    }
    RCC_CFGR0 = (RCC_CFGR0 & ~RCC_SW_MASK) | RCC_SW_PLL;
    while ((RCC_CFGR0 & RCC_SWS_MASK) != RCC_SWS_PLL) {
    }
    RCC_INTR = 0x009F0000u; /* clear the ready flags */
}

static void pin_mode(uint32_t pin, uint32_t mode)
{
    volatile uint32_t *reg = pin < 8u ? &GPIO_CFGLR(GPIOA_BASE) : &GPIO_CFGHR(GPIOA_BASE);
    uint32_t shift = (pin & 7u) * 4u;
    *reg = (*reg & ~(0xFu << shift)) | (mode << shift);
}

static void gpio_init(void)
{
    RCC_APB2PCENR |= RCC_APB2_GPIOA | RCC_APB2_AFIO;
    GPIO_BSHR(GPIOA_BASE) = (1u << PIN_HOME) | (1u << PIN_EN); /* pull-up; driver disabled */
    pin_mode(PIN_HOME, GPIO_IN_PULL);
    pin_mode(PIN_EN, GPIO_OUT_PP_50MHZ);
    pin_mode(PIN_DIR, GPIO_OUT_PP_50MHZ);
    pin_mode(PIN_STEP, GPIO_AF_PP_50MHZ);
    GPIO_BCR(GPIOA_BASE) = 1u << PIN_EN; /* enable the driver: it holds the mount */
}

/* SysTick runs free at HCLK/8; device time is read from its 64-bit counter. */
static void systick_init(void)
{
    STK_CTLR = 0;
    STK_CNTL = 0;
    STK_CNTH = 0;
    STK_CTLR = STK_STE;
}

uint64_t hal_micros(void)
{
    uint32_t hi, lo;
    do {
        hi = STK_CNTH;
        lo = STK_CNTL;
    } while (hi != STK_CNTH);
    return (((uint64_t)hi << 32) | lo) / (HCLK_HZ / 8u / 1000000u);
}

int hal_home_sensor(void)
{
    return !(GPIO_INDR(GPIOA_BASE) & (1u << PIN_HOME));
}

void hal_uid(uint32_t uid[3])
{
    uid[0] = ESIG_UID0;
    uid[1] = ESIG_UID1;
    uid[2] = ESIG_UID2;
}

uint32_t hal_irq_save(void)
{
    uint32_t m;
    __asm__ volatile("csrrci %0, mstatus, 8" : "=r"(m));
    return m & 8u;
}

void hal_irq_restore(uint32_t state)
{
    if (state) {
        __asm__ volatile("csrsi mstatus, 8");
    }
}

int main(void)
{
    clocks_96mhz();
    systick_init();
    gpio_init();
    step_timer_init();
    flash_count_boot();
    pf_core_init();
    usb_init();
    for (;;) {
        pf_core_poll();
        usb_poll();
    }
}
