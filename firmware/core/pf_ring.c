#include "pf_ring.h"

void pf_ring_init(pf_ring *r, uint8_t *storage, uint16_t size_pow2)
{
    r->buf = storage;
    r->mask = (uint16_t)(size_pow2 - 1u);
    r->head = 0;
    r->tail = 0;
}

size_t pf_ring_used(const pf_ring *r)
{
    return (uint16_t)(r->head - r->tail) & r->mask;
}

size_t pf_ring_free(const pf_ring *r)
{
    /* One slot stays empty so that head == tail always means "empty". */
    return r->mask - pf_ring_used(r);
}

int pf_ring_put(pf_ring *r, const void *data, size_t len)
{
    if (len > pf_ring_free(r)) {
        return 0;
    }
    const uint8_t *p = data;
    uint16_t h = r->head;
    for (size_t i = 0; i < len; i++) {
        r->buf[h] = p[i];
        h = (uint16_t)((h + 1u) & r->mask);
    }
    r->head = h;
    return 1;
}

int pf_ring_put_byte(pf_ring *r, uint8_t c)
{
    return pf_ring_put(r, &c, 1);
}

size_t pf_ring_get(pf_ring *r, uint8_t *out, size_t cap)
{
    size_t n = 0;
    uint16_t t = r->tail;
    while (n < cap && t != r->head) {
        out[n++] = r->buf[t];
        t = (uint16_t)((t + 1u) & r->mask);
    }
    r->tail = t;
    return n;
}

void pf_ring_discard(pf_ring *r)
{
    r->tail = r->head;
}
