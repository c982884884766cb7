/* Single-producer single-consumer byte ring: one side may be an interrupt, no lock is needed
 * because each index is written by one side only. */
#ifndef PF_RING_H
#define PF_RING_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
    uint8_t *buf;
    uint16_t mask; /* size - 1; size is a power of two */
    volatile uint16_t head; /* written by the producer */
    volatile uint16_t tail; /* written by the consumer */
} pf_ring;

void pf_ring_init(pf_ring *r, uint8_t *storage, uint16_t size_pow2);
size_t pf_ring_used(const pf_ring *r);
size_t pf_ring_free(const pf_ring *r);
/* All of data or nothing: returns 1 when written, 0 when it did not fit. */
int pf_ring_put(pf_ring *r, const void *data, size_t len);
int pf_ring_put_byte(pf_ring *r, uint8_t c);
/* Up to cap bytes; returns how many. */
size_t pf_ring_get(pf_ring *r, uint8_t *out, size_t cap);
/* Consumer side: drop everything queued. */
void pf_ring_discard(pf_ring *r);

#endif
