/* USB-CDC (ACM) device on the USBD peripheral (PA11/PA12, the port the ROM bootloader also uses).
 * Register model and bring-up: ../shared/specs/ch32v203.md §5.2 (STM32F1-compatible USB);
 * descriptors and class requests: §5.4. Written for this board from those facts.
 *
 * Endpoints: EP0 control; EP1 IN interrupt (notifications, never sent); EP2 bulk OUT 0x02 and
 * bulk IN 0x82, 64 bytes. OUT packets are NAKed while the core's receive ring has no room for a
 * whole one, so no received byte is ever lost. */
#include "board.h"
#include "ch32_regs.h"
#include "hal.h"
#include "pf_core.h"

#define VID 0x1209u /* PROTOCOL.md §6 */
#define PID 0x0001u
#define EP0_SIZE 64u
#define BULK_SIZE 64u

/* PMA layout (byte offsets): BTABLE 0..63, then the buffers */
#define PMA_EP0_TX 0x40u
#define PMA_EP0_RX 0x80u
#define PMA_EP1_TX 0xC0u
#define PMA_EP2_RX 0x100u
#define PMA_EP2_TX 0x140u
#define COUNT_RX_64 0x8400u /* BL_SIZE=1, NUM_BLOCK=1: 64 bytes */

static const uint8_t dev_desc[18] = {
    18, 1, 0x00, 0x02, 0xEF, 0x02, 0x01, EP0_SIZE, VID & 0xFF, VID >> 8, PID & 0xFF, PID >> 8,
    0x00, 0x01, 1, 2, 3, 1,
};

static const uint8_t cfg_desc[75] = {
    9, 2, 75, 0, 2, 1, 0, 0x80, 50,            /* configuration: 2 interfaces, 100 mA */
    8, 11, 0, 2, 0x02, 0x02, 0x00, 0,          /* IAD: CDC ACM, protocol 0 */
    9, 4, 0, 0, 1, 0x02, 0x02, 0x00, 0,        /* interface 0: CDC ACM, no AT commands */
    5, 0x24, 0x00, 0x10, 0x01,                 /* header, CDC 1.10 */
    5, 0x24, 0x01, 0x00, 1,                    /* call management: data on interface 1 */
    4, 0x24, 0x02, 0x02,                       /* ACM: line coding + line state */
    5, 0x24, 0x06, 0, 1,                       /* union: 0 controls 1 */
    7, 5, 0x81, 0x03, 8, 0, 16,                /* EP1 IN interrupt, 8 B, 16 ms */
    9, 4, 1, 0, 2, 0x0A, 0x00, 0x00, 0,        /* interface 1: CDC data */
    7, 5, 0x02, 0x02, BULK_SIZE, 0, 0,         /* EP2 OUT bulk */
    7, 5, 0x82, 0x02, BULK_SIZE, 0, 0,         /* EP2 IN bulk */
};

static const uint8_t str_lang[4] = {4, 3, 0x09, 0x04};
static const char str_maker[] = "polarfuse";
static const char str_product[] = "polarfuse polarizer controller";

static struct {
    const uint8_t *tx_data; /* EP0 IN data stage still to send */
    uint16_t tx_left;
    uint8_t tx_zlp;         /* the data stage ends on a full packet shorter than wLength */
    uint8_t pending_addr;
    uint8_t configured;
    uint8_t rx_nak;         /* EP2 OUT held in NAK for lack of room */
    uint8_t tx_busy;        /* an EP2 IN packet is in flight */
    uint8_t tx_open;        /* the last EP2 IN packet was full: the host's transfer is still open */
    uint8_t line_coding_out;
    uint8_t line_coding[7];
    uint8_t dtr;
    uint8_t ep0_buf[64];    /* built descriptors (strings) */
} usb;

/* ---- packet memory ------------------------------------------------------------------------- */

static volatile uint32_t *pma_word(uint32_t offset)
{
    return (volatile uint32_t *)(uintptr_t)(USB_PMA_BASE + 2u * offset);
}

static void pma_write(uint32_t offset, const uint8_t *src, uint32_t len)
{
    for (uint32_t i = 0; i < len; i += 2u) {
        uint32_t half = src[i] | (i + 1u < len ? (uint32_t)src[i + 1u] << 8 : 0u);
        *pma_word(offset + i) = half;
    }
}

static void pma_read(uint32_t offset, uint8_t *dst, uint32_t len)
{
    for (uint32_t i = 0; i < len; i += 2u) {
        uint32_t half = *pma_word(offset + i);
        dst[i] = (uint8_t)half;
        if (i + 1u < len) {
            dst[i + 1u] = (uint8_t)(half >> 8);
        }
    }
}

/* BTABLE entry fields of endpoint n */
#define BT_ADDR_TX(n) (*pma_word(8u * (n) + 0u))
#define BT_COUNT_TX(n) (*pma_word(8u * (n) + 2u))
#define BT_ADDR_RX(n) (*pma_word(8u * (n) + 4u))
#define BT_COUNT_RX(n) (*pma_word(8u * (n) + 6u))

/* ---- EPnR: CTR bits clear on 0, STAT/DTOG toggle on 1 ------------------------------------- */

static void ep_set_stat_tx(uint32_t ep, uint32_t stat)
{
    uint32_t r = USB_EPR(ep);
    uint32_t toggle = (r & EP_STAT_TX) ^ (stat << 4);
    USB_EPR(ep) = (r & EP_RW_MASK) | EP_CTR_RX | EP_CTR_TX | toggle;
}

static void ep_set_stat_rx(uint32_t ep, uint32_t stat)
{
    uint32_t r = USB_EPR(ep);
    uint32_t toggle = (r & EP_STAT_RX) ^ (stat << 12);
    USB_EPR(ep) = (r & EP_RW_MASK) | EP_CTR_RX | EP_CTR_TX | toggle;
}

static void ep_clear_ctr_rx(uint32_t ep)
{
    USB_EPR(ep) = (USB_EPR(ep) & EP_RW_MASK) | EP_CTR_TX;
}

static void ep_clear_ctr_tx(uint32_t ep)
{
    USB_EPR(ep) = (USB_EPR(ep) & EP_RW_MASK) | EP_CTR_RX;
}

/* Set up an endpoint from its reset state: type, address, DATA0, the given states. */
static void ep_open(uint32_t ep, uint32_t type, uint32_t stat_rx, uint32_t stat_tx)
{
    uint32_t r = USB_EPR(ep);
    uint32_t toggles = (r & (EP_DTOG_RX | EP_DTOG_TX)) /* writing 1 clears a set DTOG */
                       | ((r & EP_STAT_RX) ^ (stat_rx << 12)) | ((r & EP_STAT_TX) ^ (stat_tx << 4));
    USB_EPR(ep) = type | ep | EP_CTR_RX | EP_CTR_TX | toggles;
}

/* ---- EP0 ----------------------------------------------------------------------------------- */

static void ep0_send_chunk(void)
{
    uint32_t n = usb.tx_left < EP0_SIZE ? usb.tx_left : EP0_SIZE;
    pma_write(PMA_EP0_TX, usb.tx_data, n);
    BT_COUNT_TX(0) = n;
    usb.tx_data += n;
    usb.tx_left = (uint16_t)(usb.tx_left - n);
    ep_set_stat_tx(0, EP_STAT_VALID);
}

static void ep0_send(const uint8_t *data, uint32_t len, uint32_t w_length)
{
    if (len > w_length) {
        len = w_length;
    }
    usb.tx_data = data;
    usb.tx_left = (uint16_t)len;
    usb.tx_zlp = len < w_length && len % EP0_SIZE == 0u && len > 0u;
    ep0_send_chunk();
    ep_set_stat_rx(0, EP_STAT_VALID); /* the status OUT, or an early abort by the host */
}

static void ep0_ack(void)
{
    usb.tx_left = 0;
    usb.tx_zlp = 0;
    BT_COUNT_TX(0) = 0;
    ep_set_stat_tx(0, EP_STAT_VALID);
}

static void ep0_stall(void)
{
    ep_set_stat_tx(0, EP_STAT_STALL);
    ep_set_stat_rx(0, EP_STAT_STALL);
}

static uint32_t string_desc(uint32_t index)
{
    static const char hex[] = "0123456789ABCDEF";
    uint8_t *b = usb.ep0_buf;
    uint32_t n = 2;
    if (index == 3u) {
        uint32_t uid[3];
        hal_uid(uid);
        for (uint32_t w = 0; w < 3u; w++) {
            for (int shift = 28; shift >= 0; shift -= 4) {
                b[n++] = (uint8_t)hex[(uid[w] >> shift) & 0xFu];
                b[n++] = 0;
            }
        }
    } else {
        const char *s = index == 1u ? str_maker : str_product;
        while (*s && n + 2u <= sizeof(usb.ep0_buf)) {
            b[n++] = (uint8_t)*s++;
            b[n++] = 0;
        }
    }
    b[0] = (uint8_t)n;
    b[1] = 3;
    return n;
}

/* SET_CONFIGURATION: 1 opens the data endpoints (DATA0, OUT ready, IN waiting for data), 0 goes
 * back to the address state, where they answer nothing. */
static void set_data_endpoints(int open)
{
    BT_ADDR_TX(1) = PMA_EP1_TX;
    BT_COUNT_TX(1) = 0;
    BT_ADDR_TX(2) = PMA_EP2_TX;
    BT_COUNT_TX(2) = 0;
    BT_ADDR_RX(2) = PMA_EP2_RX;
    BT_COUNT_RX(2) = COUNT_RX_64;
    uint32_t in = open ? EP_STAT_NAK : EP_STAT_DISABLED;
    ep_open(1, EP_TYPE_INTERRUPT, EP_STAT_DISABLED, in);
    ep_open(2, EP_TYPE_BULK, open ? EP_STAT_VALID : EP_STAT_DISABLED, in);
    usb.rx_nak = 0;
    usb.tx_busy = 0;
    usb.tx_open = 0;
    usb.configured = (uint8_t)(open != 0);
}

/* ENDPOINT_HALT of a data endpoint (wIndex: number | 0x80 for IN). SET_FEATURE stalls that
 * direction; CLEAR_FEATURE un-stalls it and puts its data toggle back to DATA0, as the host does
 * with its own (USB 2.0 §9.4.5), or the next packet each way would be taken for a repeat. */
static int data_endpoint(uint32_t index)
{
    return usb.configured && (index == 0x81u || index == 0x02u || index == 0x82u);
}

static int ep_halted(uint32_t index)
{
    uint32_t r = USB_EPR(index & 0x0Fu);
    return (index & 0x80u) ? (r & EP_STAT_TX) == (EP_STAT_STALL << 4)
                           : (r & EP_STAT_RX) == (EP_STAT_STALL << 12);
}

static void ep_set_halt(uint32_t index, int halt)
{
    uint32_t ep = index & 0x0Fu;
    uint32_t r = USB_EPR(ep);
    uint32_t keep = (r & EP_RW_MASK) | EP_CTR_RX | EP_CTR_TX;
    if (index & 0x80u) {
        uint32_t stat = halt ? EP_STAT_STALL : EP_STAT_NAK;
        uint32_t dtog = halt ? 0u : (r & EP_DTOG_TX); /* a written 1 clears a set toggle */
        USB_EPR(ep) = keep | dtog | ((r & EP_STAT_TX) ^ (stat << 4));
        if (ep == 2u) {
            usb.tx_busy = (uint8_t)halt; /* halted, the pump waits; an armed packet is gone */
            usb.tx_open = 0;
        }
        return;
    }
    uint32_t room = pf_core_rx_free() >= BULK_SIZE;
    uint32_t stat = halt ? EP_STAT_STALL : room ? EP_STAT_VALID : EP_STAT_NAK;
    uint32_t dtog = halt ? 0u : (r & EP_DTOG_RX);
    USB_EPR(ep) = keep | dtog | ((r & EP_STAT_RX) ^ (stat << 12));
    usb.rx_nak = !halt && !room;
}

static void set_line_state(uint32_t value)
{
    usb.dtr = (uint8_t)(value & 1u);
    pf_core_host_open(usb.dtr);
}

static void ep0_setup(const uint8_t *s)
{
    uint32_t type = s[0], req = s[1];
    uint32_t value = s[2] | (uint32_t)s[3] << 8;
    uint32_t index = s[4] | (uint32_t)s[5] << 8;
    uint32_t length = s[6] | (uint32_t)s[7] << 8;
    uint32_t to_endpoint = (type & 0x1Fu) == 2u;
    static const uint8_t zero2[2] = {0, 0};
    static uint8_t one, status[2];
    if ((type & 0x60u) == 0x20u) { /* class: CDC */
        switch (req) {
        case 0x20: /* SET_LINE_CODING: 7 bytes follow in the data stage */
            usb.line_coding_out = 1;
            ep_set_stat_rx(0, EP_STAT_VALID);
            return;
        case 0x21:
            ep0_send(usb.line_coding, sizeof(usb.line_coding), length);
            return;
        case 0x22:
            set_line_state(value);
            ep0_ack();
            return;
        case 0x23:
            ep0_ack();
            return;
        default:
            ep0_stall();
            return;
        }
    }
    if ((type & 0x60u) != 0u) {
        ep0_stall(); /* vendor or reserved: none here */
        return;
    }
    switch (req) {
    case 0x00: /* GET_STATUS: bus-powered, no remote wake-up; an endpoint's halt bit */
        status[0] = (uint8_t)(to_endpoint && data_endpoint(index) && ep_halted(index));
        ep0_send(status, 2, length);
        return;
    case 0x01: /* CLEAR_FEATURE */
    case 0x03: /* SET_FEATURE */
        if (to_endpoint && value == 0u && data_endpoint(index)) {
            ep_set_halt(index, req == 0x03);
        } else if (to_endpoint && (index & 0x7Fu) != 0u) {
            ep0_stall(); /* no such endpoint */
            return;
        }
        ep0_ack();
        return;
    case 0x0B: /* SET_INTERFACE (alt 0 only) */
        ep0_ack();
        return;
    case 0x05: /* SET_ADDRESS: applied after the status stage */
        usb.pending_addr = (uint8_t)(value & 0x7Fu);
        ep0_ack();
        return;
    case 0x06: /* GET_DESCRIPTOR */
        switch (value >> 8) {
        case 1:
            ep0_send(dev_desc, sizeof(dev_desc), length);
            return;
        case 2:
            ep0_send(cfg_desc, sizeof(cfg_desc), length);
            return;
        case 3:
            if ((value & 0xFFu) == 0u) {
                ep0_send(str_lang, sizeof(str_lang), length);
            } else if ((value & 0xFFu) <= 3u) {
                uint32_t n = string_desc(value & 0xFFu);
                ep0_send(usb.ep0_buf, n, length);
            } else {
                ep0_stall();
            }
            return;
        default: /* device qualifier and others: full-speed only */
            ep0_stall();
            return;
        }
    case 0x08: /* GET_CONFIGURATION */
        one = usb.configured;
        ep0_send(&one, 1, length);
        return;
    case 0x09: /* SET_CONFIGURATION */
        set_data_endpoints((value & 0xFFu) == 1u);
        ep0_ack();
        return;
    case 0x0A: /* GET_INTERFACE */
        ep0_send(zero2, 1, length);
        return;
    default:
        ep0_stall();
        return;
    }
}

static void ep0_event(uint32_t istr)
{
    uint32_t epr = USB_EPR(0);
    if (!(istr & USB_ISTR_DIR)) { /* IN done */
        ep_clear_ctr_tx(0);
        if (usb.pending_addr) {
            USB_DADDR = USB_DADDR_EF | usb.pending_addr;
            usb.pending_addr = 0;
        }
        if (usb.tx_left > 0u) {
            ep0_send_chunk();
        } else if (usb.tx_zlp) {
            usb.tx_zlp = 0;
            BT_COUNT_TX(0) = 0;
            ep_set_stat_tx(0, EP_STAT_VALID);
        }
        return;
    }
    uint32_t n = BT_COUNT_RX(0) & 0x3FFu;
    if (epr & EP_SETUP) {
        uint8_t setup[8];
        pma_read(PMA_EP0_RX, setup, 8);
        ep_clear_ctr_rx(0);
        BT_COUNT_RX(0) = COUNT_RX_64;
        usb.line_coding_out = 0;
        ep0_setup(setup);
        return;
    }
    ep_clear_ctr_rx(0);
    if (usb.line_coding_out && n >= sizeof(usb.line_coding)) {
        pma_read(PMA_EP0_RX, usb.line_coding, sizeof(usb.line_coding));
        usb.line_coding_out = 0;
        ep0_ack();
    }
    BT_COUNT_RX(0) = COUNT_RX_64;
    ep_set_stat_rx(0, EP_STAT_VALID);
}

/* ---- bulk data ----------------------------------------------------------------------------- */

static void bulk_out(void)
{
    uint8_t buf[BULK_SIZE];
    uint32_t n = BT_COUNT_RX(2) & 0x3FFu;
    if (n > BULK_SIZE) {
        n = BULK_SIZE;
    }
    pma_read(PMA_EP2_RX, buf, n);
    ep_clear_ctr_rx(2);
    BT_COUNT_RX(2) = COUNT_RX_64; /* back to the full size after every packet (spec §5.1) */
    for (uint32_t i = 0; i < n; i++) {
        pf_core_rx_byte(buf[i]);
    }
    if (pf_core_rx_free() >= BULK_SIZE) {
        ep_set_stat_rx(2, EP_STAT_VALID);
    } else {
        usb.rx_nak = 1; /* usb_poll re-arms once the main loop has read the ring */
    }
}

/* Send the next IN packet if none is in flight. While no host has the port open (DTR low),
 * the bytes are dropped, so the device never waits for a reader. A host driver hands bulk data on
 * only when a transfer ends in a short packet (Linux cdc-acm reads 128 bytes at a time), so a
 * burst that ends on a full packet is closed with a zero-length one (spec §5.4). */
static void bulk_in_pump(void)
{
    if (!usb.configured || usb.tx_busy) {
        return;
    }
    uint8_t buf[BULK_SIZE];
    if (!usb.dtr) {
        while (pf_core_tx_read(buf, sizeof(buf)) > 0) {
        }
        usb.tx_open = 0;
        return;
    }
    size_t n = pf_core_tx_read(buf, sizeof(buf));
    if (n == 0 && !usb.tx_open) {
        return;
    }
    pma_write(PMA_EP2_TX, buf, (uint32_t)n);
    BT_COUNT_TX(2) = (uint32_t)n;
    usb.tx_open = n == BULK_SIZE;
    usb.tx_busy = 1;
    ep_set_stat_tx(2, EP_STAT_VALID);
}

static void bus_reset(void)
{
    USB_BTABLE = 0;
    BT_ADDR_TX(0) = PMA_EP0_TX;
    BT_COUNT_TX(0) = 0;
    BT_ADDR_RX(0) = PMA_EP0_RX;
    BT_COUNT_RX(0) = COUNT_RX_64;
    ep_open(0, EP_TYPE_CONTROL, EP_STAT_VALID, EP_STAT_NAK);
    USB_DADDR = USB_DADDR_EF;
    usb.configured = 0;
    usb.pending_addr = 0;
    usb.tx_busy = 0;
    usb.rx_nak = 0; /* the reset cleared EP2R: re-arming it now would make a second EP0 */
    if (usb.dtr) {
        set_line_state(0);
    }
}

void usb_isr(void)
{
    uint32_t istr = USB_ISTR;
    if (istr & USB_ISTR_RESET) {
        USB_ISTR = ~USB_ISTR_RESET & 0xFFFFu;
        bus_reset();
        return;
    }
    if (istr & (USB_ISTR_SUSP | USB_ISTR_WKUP)) {
        USB_ISTR = ~(istr & (USB_ISTR_SUSP | USB_ISTR_WKUP)) & 0xFFFFu;
    }
    while ((istr = USB_ISTR) & USB_ISTR_CTR) {
        uint32_t ep = istr & USB_ISTR_EP_ID;
        if (ep == 0u) {
            ep0_event(istr);
            continue;
        }
        uint32_t epr = USB_EPR(ep);
        if (ep == 2u && (epr & EP_CTR_RX)) {
            bulk_out();
        }
        if (epr & EP_CTR_TX) {
            ep_clear_ctr_tx(ep);
            if (ep == 2u) {
                usb.tx_busy = 0;
                bulk_in_pump();
            }
        }
        if (ep != 2u && (epr & EP_CTR_RX)) {
            ep_clear_ctr_rx(ep);
        }
    }
}

void usb_init(void)
{
    static const uint8_t coding[7] = {0x00, 0xC2, 0x01, 0x00, 0, 0, 8}; /* 115200 8N1 */
    for (uint32_t i = 0; i < sizeof(coding); i++) {
        usb.line_coding[i] = coding[i];
    }
    RCC_APB1PCENR |= RCC_APB1_USBD; /* USBPRE was set with the clocks */
    GPIO_CFGHR(GPIOA_BASE) = (GPIO_CFGHR(GPIOA_BASE) & ~(0xFFu << 12)) |
                             (GPIO_IN_FLOATING << 12) | (GPIO_IN_FLOATING << 16);
    USB_CNTR = USB_CNTR_FRES;
    for (volatile int i = 0; i < 1000; i++) {
    }
    USB_CNTR = 0;
    USB_ISTR = 0;
    USB_BTABLE = 0;
    USB_CNTR = USB_CNTR_CTRM | USB_CNTR_RESETM | USB_CNTR_SUSPM | USB_CNTR_WKUPM;
    PFIC_IENR(IRQ_USB_LP / 32) = 1u << (IRQ_USB_LP % 32);
    EXTEN_CTR |= EXTEN_USBD_PU_EN; /* attach: pull D+ up */
}

void usb_poll(void)
{
    uint32_t irq = hal_irq_save();
    if (usb.configured && usb.rx_nak && pf_core_rx_free() >= BULK_SIZE) {
        usb.rx_nak = 0;
        ep_set_stat_rx(2, EP_STAT_VALID);
    }
    bulk_in_pump();
    hal_irq_restore(irq);
}

void hal_tx_kick(void)
{
    uint32_t irq = hal_irq_save();
    bulk_in_pump();
    hal_irq_restore(irq);
}
