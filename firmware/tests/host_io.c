#include "host_io.h"

#include <stdlib.h>
#include <string.h>

#include "pf_host.h"

uint64_t hio_now_us;
static char pending[1 << 16];
static size_t pending_len;
static char current[HIO_LINE_MAX];

static void drain(void)
{
    uint8_t buf[512];
    size_t n;
    while ((n = pf_host_tx(buf, sizeof(buf))) > 0) {
        if (pending_len + n > sizeof(pending)) {
            pending_len = 0; /* a test that never reads; keep the newest */
        }
        memcpy(pending + pending_len, buf, n);
        pending_len += n;
    }
}

void hio_boot(uint32_t uid_seed, uint32_t boot_count)
{
    pf_host_init(uid_seed, boot_count);
    pf_host_step(hio_now_us);
    uint64_t t[256];
    int8_t d[256];
    while (pf_host_step_log(t, d, 256) > 0) {
    }
    pending_len = 0;
    drain();
}

void hio_send(const char *text)
{
    pf_host_rx((const uint8_t *)text, strlen(text));
    pf_host_step(hio_now_us);
    drain();
}

void hio_run_us(uint64_t us)
{
    uint64_t end = hio_now_us + us;
    while (hio_now_us < end) {
        hio_now_us += 1000u;
        pf_host_step(hio_now_us);
        drain();
    }
}

const char *hio_line(void)
{
    drain();
    char *nl = memchr(pending, '\n', pending_len);
    if (!nl) {
        return NULL;
    }
    size_t n = (size_t)(nl - pending) + 1u;
    size_t keep = n - 2u < HIO_LINE_MAX - 1u ? n - 2u : HIO_LINE_MAX - 1u;
    memcpy(current, pending, keep);
    current[keep] = '\0';
    memmove(pending, pending + n, pending_len - n);
    pending_len -= n;
    return current;
}

const char *hio_wait(const char *prefix, uint64_t timeout_us)
{
    uint64_t end = hio_now_us + timeout_us;
    for (;;) {
        const char *l;
        while ((l = hio_line()) != NULL) {
            if (strncmp(l, prefix, strlen(prefix)) == 0) {
                return l;
            }
        }
        if (hio_now_us >= end) {
            return NULL;
        }
        hio_run_us(1000u);
    }
}

void hio_flush(void)
{
    drain();
    pending_len = 0;
}

const char *hio_field(const char *line, const char *key)
{
    static char value[64];
    size_t k = strlen(key);
    for (const char *p = line; *p; p++) {
        if ((*p == ' ' || *p == '|') && strncmp(p + 1, key, k) == 0 && p[k + 1] == '=') {
            const char *v = p + k + 2;
            size_t n = strcspn(v, " |>]");
            n = n < sizeof(value) - 1u ? n : sizeof(value) - 1u;
            memcpy(value, v, n);
            value[n] = '\0';
            return value;
        }
    }
    return "";
}

long long hio_field_ll(const char *line, const char *key)
{
    return strtoll(hio_field(line, key), NULL, 10);
}
