/* The vector table (absolute handler addresses, mtvec mode 3, spec §2.2) and the interrupt
 * handlers. INTSYSCR = 0 (no hardware prologue, no nesting), so every handler is a plain
 * __attribute__((interrupt)) function that saves what it uses and returns with mret; the build's
 * -Werror=attributes rejects the WCH-only "WCH-Interrupt-fast" form, which upstream GCC turns
 * into a function ending in ret (spec §1.2). */
#include <stdint.h>

#include "board.h"
#include "ch32_regs.h"

#define IRQ __attribute__((interrupt))

void _start(void);

/* An unexpected trap or interrupt: reset the chip. The host sees a banner with a new boot count
 * and homed=0, which is the truth after such an event. */
IRQ void default_handler(void)
{
    PFIC_CFGR = PFIC_KEY3 | PFIC_SYSRESET;
}

IRQ void tim3_handler(void)
{
    step_timer_isr();
}

IRQ void usb_lp_handler(void)
{
    usb_isr();
}

IRQ void usb_hp_handler(void)
{
    usb_isr();
}

#define N_VECTORS 63
#define D default_handler

__attribute__((section(".vector"), used)) void (*const vector_table[N_VECTORS])(void) = {
    [0] = _start,
    [2] = D,  /* NMI */
    [3] = D,  /* HardFault: every synchronous exception */
    [5] = D,  /* ecall from M */
    [8] = D,  /* ecall from U */
    [9] = D,  /* breakpoint */
    [12] = D, /* SysTick (runs free, no interrupt) */
    [14] = D, /* software */
    [16] = D, [17] = D, [18] = D, [19] = D, [20] = D, [21] = D, [22] = D, [23] = D, [24] = D,
    [25] = D, [26] = D, [27] = D, [28] = D, [29] = D, [30] = D, [31] = D, [32] = D, [33] = D,
    [34] = D,
    [IRQ_USB_HP] = usb_hp_handler,
    [IRQ_USB_LP] = usb_lp_handler,
    [37] = D, [38] = D, [39] = D, [40] = D, [41] = D, [42] = D, [43] = D, [44] = D,
    [IRQ_TIM3] = tim3_handler,
    [46] = D, [47] = D, [48] = D, [49] = D, [50] = D, [51] = D, [52] = D, [53] = D, [54] = D,
    [55] = D, [56] = D, [57] = D, [58] = D, [59] = D, [60] = D, [61] = D, [62] = D,
};
