/* The chip's USB-CDC driver (ch32/usb_cdc.c) on the PC, against a register-level model of the
 * USBD peripheral and a host that enumerates it, opens the port and talks the protocol.
 *
 * The model is written from ../shared/specs/ch32v203.md §5.2 (STM32F1-compatible USB), not from
 * the driver: EPnR with CTR bits that clear on a written 0 and STAT/DTOG bits that toggle on a
 * written 1, an ISTR whose CTR/DIR/EP_ID reflect the endpoint registers, the packet memory at a
 * 32-bit stride described by the BTABLE, a device address that gates every transaction, and
 * STAT_RX/STAT_TX set to NAK by the hardware after each transaction. The driver is compiled as
 * C++ only so that register writes can be intercepted; it is the chip build's source file.
 *
 * The real core runs behind it (its replies are what the host reads); the few board functions
 * the core needs besides USB are simple fakes at the bottom. */
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "ch32_regs.h" /* the driver's bit names; the register accessors are replaced below */

/* ---- the peripheral ------------------------------------------------------------------------ */

namespace usbd {

/* bit positions from the spec, independent of ch32_regs.h */
constexpr uint32_t CTR_RX = 1u << 15, DTOG_RX = 1u << 14, STAT_RX = 3u << 12, SETUP = 1u << 11;
constexpr uint32_t TYPE = 3u << 9, KIND = 1u << 8, CTR_TX = 1u << 7, DTOG_TX = 1u << 6;
constexpr uint32_t STAT_TX = 3u << 4, EA = 0xFu;
constexpr uint32_t ST_DISABLED = 0, ST_STALL = 1, ST_NAK = 2, ST_VALID = 3;
constexpr uint32_t ISTR_CTR = 1u << 15, ISTR_RESET = 1u << 10, ISTR_DIR = 1u << 4;
constexpr uint32_t DADDR_EF = 1u << 7;

uint32_t epr[8];
uint32_t istr_flags; /* the write-0-to-clear flags (RESET, SUSP, WKUP, ...) */
uint32_t cntr, daddr, btable;
uint32_t pma[256]; /* 512 bytes of packet memory, one 16-bit half-word per 32-bit word */
uint32_t apb1, cfghr, exten, ienr[8];

struct EprRef {
    unsigned n;
    operator uint32_t() const { return epr[n]; }
    EprRef &operator=(uint32_t w)
    {
        uint32_t r = epr[n];
        uint32_t ctr = r & w & (CTR_RX | CTR_TX);             /* 0 clears, 1 keeps */
        uint32_t tog = (r ^ w) & (DTOG_RX | STAT_RX | DTOG_TX | STAT_TX); /* 1 toggles */
        uint32_t rw = w & (TYPE | KIND | EA);
        epr[n] = ctr | tog | rw | (r & SETUP); /* SETUP is read-only */
        return *this;
    }
};

/* The endpoint register an interrupt would report first: CTR set, lowest number. */
int ctr_ep()
{
    for (int i = 0; i < 8; i++) {
        if (epr[i] & (CTR_RX | CTR_TX)) {
            return i;
        }
    }
    return -1;
}

struct IstrRef {
    operator uint32_t() const
    {
        int ep = ctr_ep();
        uint32_t v = istr_flags;
        if (ep >= 0) {
            v |= ISTR_CTR | (uint32_t)ep | ((epr[ep] & CTR_RX) ? ISTR_DIR : 0u);
        }
        return v;
    }
    IstrRef &operator=(uint32_t w)
    {
        istr_flags &= w;
        return *this;
    }
};

uint32_t pma_half(uint32_t offset) { return pma[offset / 2u] & 0xFFFFu; }
void pma_set_half(uint32_t offset, uint32_t v) { pma[offset / 2u] = v & 0xFFFFu; }
uint32_t bt(unsigned ep, unsigned field) { return pma_half(btable + 8u * ep + 2u * field); }

uint32_t stat_tx(int i) { return (epr[i] & STAT_TX) >> 4; }
uint32_t stat_rx(int i) { return (epr[i] & STAT_RX) >> 12; }
void set_stat_tx(int i, uint32_t s) { epr[i] = (epr[i] & ~STAT_TX) | (s << 4); }
void set_stat_rx(int i, uint32_t s) { epr[i] = (epr[i] & ~STAT_RX) | (s << 12); }

uint32_t rx_capacity(uint32_t count_rx)
{
    uint32_t blocks = (count_rx >> 10) & 0x1Fu;
    return (count_rx & 0x8000u) ? (blocks + 1u) * 32u : blocks * 2u;
}

} // namespace usbd

#undef USB_EPR
#undef USB_CNTR
#undef USB_ISTR
#undef USB_DADDR
#undef USB_BTABLE
#undef USB_PMA_BASE
#undef RCC_APB1PCENR
#undef GPIO_CFGHR
#undef EXTEN_CTR
#undef PFIC_IENR
#define USB_EPR(n) (usbd::EprRef{(unsigned)(n)})
#define USB_CNTR usbd::cntr
#define USB_ISTR (usbd::IstrRef{})
#define USB_DADDR usbd::daddr
#define USB_BTABLE usbd::btable
#define USB_PMA_BASE ((uintptr_t)usbd::pma)
#define RCC_APB1PCENR usbd::apb1
#define GPIO_CFGHR(b) usbd::cfghr
#define EXTEN_CTR usbd::exten
#define PFIC_IENR(n) usbd::ienr[n]

extern "C" {
#include "board.h"
#include "hal.h"
#include "pf_core.h"
}

#include "../ch32/usb_cdc.c"

#include "ptest.h"

int ptest_failures;

/* ---- the host side: transactions as the SIE carries them out ------------------------------- */

namespace host {

enum Result { ACK, NAK, STALL, NO_ANSWER, DROPPED /* acknowledged, taken for a repeat */ };

uint8_t addr; /* the address the host sends to */
/* The host's data toggles of the data endpoints (DATA0 = 0), [number][0 = OUT, 1 = IN]: reset by
 * SET_CONFIGURATION and by CLEAR_FEATURE(ENDPOINT_HALT), flipped by every acknowledged packet. */
uint8_t toggle[8][2];

/* The endpoint register that answers endpoint number ep at the host's address. */
int find_ep(unsigned ep)
{
    if (!(usbd::daddr & usbd::DADDR_EF) || (usbd::daddr & 0x7Fu) != addr) {
        return -1;
    }
    for (int i = 0; i < 8; i++) {
        if ((usbd::epr[i] & usbd::EA) == ep && (usbd::stat_rx(i) || usbd::stat_tx(i))) {
            return i;
        }
    }
    return -1;
}

void interrupt()
{
    /* the driver's handler runs while a CTR or an enabled flag is pending */
    if (usbd::ctr_ep() >= 0 || (usbd::istr_flags & usbd::cntr)) {
        usb_isr();
    }
}

Result setup(const uint8_t s[8])
{
    int i = find_ep(0);
    if (i < 0 || ((usbd::epr[i] & usbd::TYPE) >> 9) != 1u) {
        return NO_ANSWER;
    }
    /* a control endpoint takes every SETUP, whatever STAT_RX says (spec §5.2, STM32F1) */
    uint32_t rx = usbd::bt((unsigned)i, 2), count = usbd::bt((unsigned)i, 3);
    CHECK(usbd::rx_capacity(count) >= 8u);
    for (uint32_t k = 0; k < 8; k += 2) {
        usbd::pma_set_half(rx + k, s[k] | (uint32_t)s[k + 1] << 8);
    }
    usbd::pma_set_half(usbd::btable + 8u * (unsigned)i + 6u, (count & 0xFC00u) | 8u);
    usbd::epr[i] |= usbd::CTR_RX | usbd::SETUP;
    usbd::set_stat_rx(i, usbd::ST_NAK);
    usbd::set_stat_tx(i, usbd::ST_NAK);
    interrupt();
    return ACK;
}

Result in(unsigned ep, std::vector<uint8_t> &data)
{
    data.clear();
    int i = find_ep(ep);
    if (i < 0) {
        return NO_ANSWER;
    }
    uint32_t st = usbd::stat_tx(i);
    if (st != usbd::ST_VALID) {
        return st == usbd::ST_STALL ? STALL : NAK;
    }
    uint32_t tx = usbd::bt((unsigned)i, 0), n = usbd::bt((unsigned)i, 1) & 0x3FFu;
    for (uint32_t k = 0; k < n; k++) {
        data.push_back((uint8_t)(usbd::pma_half(tx + (k & ~1u)) >> (8u * (k & 1u))));
    }
    uint8_t pid = (usbd::epr[i] & usbd::DTOG_TX) ? 1 : 0;
    usbd::epr[i] = (usbd::epr[i] ^ usbd::DTOG_TX) | usbd::CTR_TX;
    usbd::set_stat_tx(i, usbd::ST_NAK);
    interrupt();
    if (ep != 0 && pid != toggle[ep][1]) {
        data.clear(); /* the host takes a packet of the wrong toggle for a repeat and drops it */
        return DROPPED;
    }
    toggle[ep][1] ^= 1;
    return ACK;
}

Result out(unsigned ep, const uint8_t *data, uint32_t n)
{
    int i = find_ep(ep);
    if (i < 0) {
        return NO_ANSWER;
    }
    uint32_t st = usbd::stat_rx(i);
    if (st != usbd::ST_VALID) {
        return st == usbd::ST_STALL ? STALL : NAK;
    }
    uint32_t rx = usbd::bt((unsigned)i, 2), count = usbd::bt((unsigned)i, 3);
    CHECK_MSG(n <= usbd::rx_capacity(count), "OUT of %u bytes into %u", n,
              usbd::rx_capacity(count));
    if (ep != 0) {
        uint8_t expected = (usbd::epr[i] & usbd::DTOG_RX) ? 1 : 0;
        uint8_t pid = toggle[ep][0];
        toggle[ep][0] ^= 1; /* the device acknowledges either way */
        if (pid != expected) {
            return ACK; /* a repeat to the device: acknowledged and dropped, no CTR_RX */
        }
    }
    for (uint32_t k = 0; k < n; k += 2) {
        usbd::pma_set_half(rx + k, data[k] | (k + 1 < n ? (uint32_t)data[k + 1] << 8 : 0u));
    }
    usbd::pma_set_half(usbd::btable + 8u * (unsigned)i + 6u, (count & 0xFC00u) | n);
    usbd::epr[i] = ((usbd::epr[i] ^ usbd::DTOG_RX) | usbd::CTR_RX) & ~usbd::SETUP;
    usbd::set_stat_rx(i, usbd::ST_NAK);
    interrupt();
    return ACK;
}

void bus_reset()
{
    /* a USB reset leaves every endpoint register cleared and the address at 0, disabled */
    std::memset(usbd::epr, 0, sizeof(usbd::epr));
    usbd::daddr = 0;
    addr = 0;
    std::memset(toggle, 0, sizeof(toggle));
    usbd::istr_flags |= usbd::ISTR_RESET;
    interrupt();
}

std::vector<uint8_t> setup_packet(uint8_t type, uint8_t req, uint16_t value, uint16_t index,
                                  uint16_t length)
{
    return {type, req, (uint8_t)value, (uint8_t)(value >> 8), (uint8_t)index,
            (uint8_t)(index >> 8), (uint8_t)length, (uint8_t)(length >> 8)};
}

/* A control read: SETUP, IN data packets until a short one (or wLength), status OUT (ZLP). */
bool control_in(uint8_t type, uint8_t req, uint16_t value, uint16_t index, uint16_t length,
                std::vector<uint8_t> &got)
{
    got.clear();
    if (setup(setup_packet(type, req, value, index, length).data()) != ACK) {
        return false;
    }
    std::vector<uint8_t> pkt;
    for (int guard = 0; guard < 64; guard++) {
        if (in(0, pkt) != ACK) {
            return false;
        }
        got.insert(got.end(), pkt.begin(), pkt.end());
        if (pkt.size() < 64 || got.size() >= length) {
            return out(0, nullptr, 0) == ACK;
        }
    }
    return false;
}

/* A control write: SETUP, optional OUT data, status IN (ZLP). */
bool control_out(uint8_t type, uint8_t req, uint16_t value, uint16_t index,
                 const std::vector<uint8_t> &data = {})
{
    if (setup(setup_packet(type, req, value, index, (uint16_t)data.size()).data()) != ACK) {
        return false;
    }
    if (!data.empty() && out(0, data.data(), (uint32_t)data.size()) != ACK) {
        return false;
    }
    std::vector<uint8_t> pkt;
    return in(0, pkt) == ACK && pkt.empty();
}

/* Bulk IN as a host driver reads it: a transfer ends with a short packet; bytes of a transfer
 * still open (it ended on a full packet, more may follow) are not delivered yet. */
std::string delivered, open_transfer;

void poll_bulk_in()
{
    std::vector<uint8_t> pkt;
    for (int guard = 0; guard < 4096; guard++) {
        Result r = in(2, pkt);
        if (r == DROPPED) {
            continue;
        }
        if (r != ACK) {
            break;
        }
        open_transfer.append(pkt.begin(), pkt.end());
        if (pkt.size() < 64) {
            delivered += open_transfer;
            open_transfer.clear();
        }
    }
}

/* Let the firmware's main loop run (core and USB polling) and the host read what came. */
void run(int passes = 4)
{
    for (int k = 0; k < passes; k++) {
        pf_core_poll();
        usb_poll();
        poll_bulk_in();
    }
}

bool send_line(const std::string &text)
{
    for (size_t k = 0; k < text.size(); k += 64) {
        size_t n = text.size() - k < 64 ? text.size() - k : 64;
        Result r = NAK;
        for (int tries = 0; tries < 100 && r == NAK; tries++) {
            r = out(2, (const uint8_t *)text.data() + k, (uint32_t)n);
            if (r == NAK) {
                run(1); /* the ring is full: let the main loop read it */
            }
        }
        if (r != ACK) {
            return false;
        }
    }
    return true;
}

} // namespace host

/* ---- the rest of the board, for the core --------------------------------------------------- */

static uint64_t fake_us;
static const uint32_t fake_uid[3] = {0x3F2A09C1u, 0xD4E57B86u, 0x00A1C2D3u};

extern "C" {
uint64_t hal_micros(void) { return fake_us; }
void hal_motion_start(int8_t, uint32_t) {}
void hal_motion_stop(void) {}
int hal_home_sensor(void) { return 0; }
void hal_uid(uint32_t uid[3]) { std::memcpy(uid, fake_uid, sizeof(fake_uid)); }
uint32_t hal_boot_count(void) { return 7; }
void hal_flash_read(void *dst, size_t len) { std::memset(dst, 0xFF, len); }
int hal_flash_write(const void *, size_t) { return -1; }
uint32_t hal_irq_save(void) { return 0; }
void hal_irq_restore(uint32_t) {}
}

/* ---- tests --------------------------------------------------------------------------------- */

static void power_on()
{
    std::memset(usbd::epr, 0, sizeof(usbd::epr));
    std::memset(usbd::pma, 0, sizeof(usbd::pma));
    usbd::istr_flags = usbd::cntr = usbd::daddr = usbd::btable = 0;
    std::memset(&usb, 0, sizeof(usb));
    host::delivered.clear();
    host::open_transfer.clear();
    pf_core_init();
    usb_init();
    host::bus_reset();
}

/* Enumerate and configure as Linux does, then open the port (DTR up). */
static bool enumerate_and_open()
{
    std::vector<uint8_t> d;
    bool ok = host::control_in(0x80, 6, 0x0100, 0, 64, d) && d.size() == 18;
    ok = ok && host::control_out(0x00, 5, 9, 0);
    host::addr = 9;
    ok = ok && host::control_in(0x80, 6, 0x0200, 0, 255, d) && d.size() == 75;
    ok = ok && host::control_out(0x00, 9, 1, 0);
    std::memset(host::toggle, 0, sizeof(host::toggle));
    ok = ok && host::control_out(0x21, 0x22, 0x0003, 0); /* DTR and RTS */
    host::run();
    return ok;
}

static void test_usb_enumerates_and_sends_the_banner_on_dtr()
{
    power_on();
    CHECK(usbd::exten & EXTEN_USBD_PU_EN); /* attached */
    std::vector<uint8_t> d;
    CHECK(host::control_in(0x80, 6, 0x0100, 0, 64, d));
    CHECK(d.size() == 18 && d[0] == 18 && d[1] == 1 && d[7] == 64);
    CHECK(host::control_out(0x00, 5, 9, 0)); /* the status stage still at address 0 */
    CHECK(usbd::daddr == (usbd::DADDR_EF | 9u));
    host::addr = 9;
    /* the configuration: first its header, then all 75 bytes (64 + 11) */
    CHECK(host::control_in(0x80, 6, 0x0200, 0, 9, d) && d.size() == 9 && d[2] == 75);
    CHECK(host::control_in(0x80, 6, 0x0200, 0, 255, d) && d.size() == 75);
    /* the serial number string is the banner's serial= */
    CHECK(host::control_in(0x80, 6, 0x0303, 0x0409, 255, d) && d.size() == 2 + 2 * 24);
    std::string serial;
    for (size_t k = 2; k + 1 < d.size(); k += 2) {
        serial += (char)d[k];
    }
    CHECK(serial == "3F2A09C1D4E57B8600A1C2D3");
    CHECK(host::control_out(0x00, 9, 1, 0));
    host::run();
    CHECK(host::delivered.empty()); /* the power-on banner went nowhere: no host had the port */
    CHECK(host::control_out(0x21, 0x22, 0x0003, 0));
    host::run();
    CHECK_MSG(host::delivered.rfind("POLCTL fw=", 0) == 0, "got '%s'", host::delivered.c_str());
    CHECK(host::delivered.find("serial=" + serial + " boot=7") != std::string::npos);
}

static void test_usb_line_coding_round_trip()
{
    power_on();
    CHECK(enumerate_and_open());
    const std::vector<uint8_t> coding = {0x80, 0x25, 0x00, 0x00, 0, 0, 8}; /* 9600 8N1 */
    CHECK(host::control_out(0x21, 0x20, 0, 0, coding));
    std::vector<uint8_t> d;
    CHECK(host::control_in(0xA1, 0x21, 0, 0, 7, d));
    CHECK(d == coding);
}

static void test_usb_command_and_reply()
{
    power_on();
    CHECK(enumerate_and_open());
    host::delivered.clear();
    CHECK(host::send_line("@5 HELLO\n"));
    host::run();
    CHECK_MSG(host::delivered.find("ok@5 proto=1\r\n") != std::string::npos, "got '%s'",
              host::delivered.c_str());
}

/* PROTOCOL.md §6: with DTR low the device discards what it would send (it never waits for a
 * reader) and stops streaming; the next DTR rising edge starts with a fresh banner. */
static void test_usb_dtr_low_discards_and_rising_edge_sends_a_banner()
{
    power_on();
    CHECK(enumerate_and_open());
    CHECK(host::send_line("@1 STREAM 50\n"));
    host::run();
    CHECK(host::control_out(0x21, 0x22, 0x0000, 0)); /* the port closed: DTR low */
    host::delivered.clear();
    for (int i = 0; i < 200; i++) { /* 200 commands, 4 s of frames: far more than the TX ring */
        CHECK(host::send_line("@" + std::to_string(i) + " GET\n"));
        fake_us += 20000;
        host::run(1);
    }
    CHECK(host::delivered.empty());
    CHECK(pf_core_tx_pending() == 0);
    CHECK(host::control_out(0x21, 0x22, 0x0001, 0)); /* opened again */
    host::run();
    CHECK_MSG(host::delivered.rfind("POLCTL fw=", 0) == 0, "got '%s'", host::delivered.c_str());
    fake_us += 1000000;
    host::run();
    CHECK(host::delivered.find('<') == std::string::npos); /* the stream stopped with DTR */
}

/* 2 KB of commands in 64-byte packets, eight times what the receive ring holds: the driver NAKs
 * what would not fit and takes it again once the main loop has read the ring, so every line
 * arrives and is answered, in order. */
static void test_usb_no_received_byte_is_lost()
{
    power_on();
    CHECK(enumerate_and_open());
    host::delivered.clear();
    std::string lines, want;
    for (int i = 100; lines.size() < 2048; i++) {
        lines += "@" + std::to_string(i) + " GET vmax\n";
        want += "ok@" + std::to_string(i) + " vmax=3200\r\n";
    }
    CHECK(host::send_line(lines));
    host::run(64);
    CHECK_MSG(host::delivered == want, "%zu of %zu reply bytes", host::delivered.size(),
              want.size());
}

/* Regression: a reply whose length is a multiple of 64 went out as full packets only, so a host
 * driver (Linux cdc-acm reads 128-byte transfers) kept it until the next reply. "@12345678 GET"
 * is answered by exactly 64 bytes. */
static void test_usb_reply_of_full_packets_is_delivered()
{
    power_on();
    CHECK(enumerate_and_open());
    host::delivered.clear();
    CHECK(host::send_line("@12345678 GET\n"));
    host::run();
    const std::string want = "ok@12345678 vmax=3200 amax=160000 vhome=1600 zero=0.000 ncal=0\r\n";
    CHECK(want.size() == 64);
    CHECK_MSG(host::delivered == want, "delivered '%s', still open '%s'",
              host::delivered.c_str(), host::open_transfer.c_str());
    CHECK(host::open_transfer.empty());
    /* and two of them back to back: 128 bytes, still ended by a short packet */
    host::delivered.clear();
    CHECK(host::send_line("@12345678 GET\n@12345678 GET\n"));
    host::run();
    CHECK(host::delivered == want + want && host::open_transfer.empty());
}

/* Regression: an OUT endpoint held in NAK (receive ring full) across a bus reset was re-armed by
 * the main loop on the cleared register, i.e. as a second endpoint answering address 0. */
static void test_usb_rx_nak_does_not_survive_a_bus_reset()
{
    power_on();
    CHECK(enumerate_and_open());
    std::string junk(64, 'x');
    int sent = 0;
    while (host::out(2, (const uint8_t *)junk.data(), 64) == host::ACK && sent < 100) {
        sent++; /* no main-loop pass: the ring fills until the driver NAKs */
    }
    CHECK(sent >= 1 && sent < 100);
    host::bus_reset();
    host::run(); /* the main loop drains the ring */
    CHECK_MSG(usbd::epr[2] == 0, "EP2R = 0x%04x after the reset", usbd::epr[2]);
    std::vector<uint8_t> d;
    CHECK(host::control_in(0x80, 6, 0x0100, 0, 64, d) && d.size() == 18);
}

/* Regression: CLEAR_FEATURE(ENDPOINT_HALT) was acknowledged but left the endpoint's data toggle
 * where it was, while the host resets its own to DATA0 (USB 2.0 §9.4.5): after an odd number of
 * packets, the next one in each direction was taken for a repeat and dropped. */
static void test_usb_clear_halt_resets_the_data_toggle()
{
    power_on();
    CHECK(enumerate_and_open()); /* the banner went IN: one packet, the toggle is at DATA1 */
    CHECK(host::send_line("@1 HELLO\n")); /* one packet OUT: DATA1 there too */
    host::run();
    CHECK(host::delivered.find("ok@1 proto=1\r\n") != std::string::npos);
    /* halt both directions, as a host driver recovering a pipe does, then clear them */
    for (uint16_t ep : {0x82, 0x02}) {
        CHECK(host::control_out(0x02, 0x03, 0, ep)); /* SET_FEATURE */
        std::vector<uint8_t> st;
        CHECK(host::control_in(0x82, 0x00, 0, ep, 2, st) && st.size() == 2 && st[0] == 1);
    }
    CHECK(host::send_line("@9 STATUS\n") == false); /* the OUT endpoint stalls */
    host::run(); /* the main loop must not re-arm a halted endpoint */
    std::vector<uint8_t> pkt;
    CHECK(host::in(2, pkt) == host::STALL);
    CHECK(host::out(2, (const uint8_t *)"x", 1) == host::STALL);
    for (uint16_t ep : {0x82, 0x02}) {
        CHECK(host::control_out(0x02, 0x01, 0, ep)); /* CLEAR_FEATURE */
        host::toggle[ep & 0xF][ep >> 7] = 0;
        std::vector<uint8_t> st;
        CHECK(host::control_in(0x82, 0x00, 0, ep, 2, st) && st.size() == 2 && st[0] == 0);
    }
    host::delivered.clear();
    CHECK(host::send_line("@2 STATUS\n"));
    host::run();
    CHECK_MSG(host::delivered.rfind("ok@2 <IDLE|", 0) == 0, "delivered '%s'",
              host::delivered.c_str());
}

/* Regression: a vendor request was served as the standard request of the same number (0x06
 * answered with the device descriptor); only standard and class requests are known here. */
static void test_usb_vendor_requests_stall()
{
    power_on();
    CHECK(enumerate_and_open());
    CHECK(host::setup(host::setup_packet(0xC0, 0x06, 0x0100, 0, 64).data()) == host::ACK);
    std::vector<uint8_t> pkt;
    CHECK(host::in(0, pkt) == host::STALL);
    CHECK(!host::control_out(0x40, 0x09, 1, 0));
    std::vector<uint8_t> d;
    CHECK(host::control_in(0x80, 6, 0x0100, 0, 64, d) && d.size() == 18); /* EP0 still works */
}

/* Regression: SET_CONFIGURATION(0) (the host unbinding the device) said "not configured" but left
 * the data endpoints taking OUT packets and feeding the core. */
static void test_usb_configuration_zero_closes_the_data_endpoints()
{
    power_on();
    CHECK(enumerate_and_open());
    CHECK(host::control_out(0x00, 9, 0, 0));
    std::vector<uint8_t> d;
    CHECK(host::control_in(0x80, 8, 0, 0, 1, d) && d.size() == 1 && d[0] == 0);
    CHECK(host::out(2, (const uint8_t *)"@1 HELLO\n", 9) == host::NO_ANSWER);
    std::vector<uint8_t> pkt;
    CHECK(host::in(2, pkt) == host::NO_ANSWER);
    /* configured again: the port works as before */
    CHECK(host::control_out(0x00, 9, 1, 0));
    std::memset(host::toggle, 0, sizeof(host::toggle));
    host::delivered.clear();
    CHECK(host::send_line("@2 HELLO\n"));
    host::run();
    CHECK_MSG(host::delivered.find("ok@2 proto=1\r\n") != std::string::npos, "got '%s'",
              host::delivered.c_str());
    CHECK(host::delivered.find("ok@1") == std::string::npos);
}

static const ptest_case tests_usb[] = {
    {"usb_enumerates_and_sends_the_banner_on_dtr", test_usb_enumerates_and_sends_the_banner_on_dtr},
    {"usb_line_coding_round_trip", test_usb_line_coding_round_trip},
    {"usb_command_and_reply", test_usb_command_and_reply},
    {"usb_dtr_low_discards_and_rising_edge_sends_a_banner",
     test_usb_dtr_low_discards_and_rising_edge_sends_a_banner},
    {"usb_no_received_byte_is_lost", test_usb_no_received_byte_is_lost},
    {"usb_reply_of_full_packets_is_delivered", test_usb_reply_of_full_packets_is_delivered},
    {"usb_rx_nak_does_not_survive_a_bus_reset", test_usb_rx_nak_does_not_survive_a_bus_reset},
    {"usb_clear_halt_resets_the_data_toggle", test_usb_clear_halt_resets_the_data_toggle},
    {"usb_vendor_requests_stall", test_usb_vendor_requests_stall},
    {"usb_configuration_zero_closes_the_data_endpoints",
     test_usb_configuration_zero_closes_the_data_endpoints},
    {nullptr, nullptr},
};

int main(int argc, char **argv)
{
    const ptest_case *tables[] = {tests_usb};
    return ptest_main(tables, 1, argc, argv);
}
