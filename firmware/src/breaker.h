/* The breaker flag: a Schmitt trigger on the 12-bit breaker reading, then a debounce.
 *
 * A reading beyond a threshold (on above BREAKER_ON_MV, off below BREAKER_OFF_MV) that differs
 * from the state must be seen on BREAKER_DEBOUNCE consecutive samples before the state follows.
 * Counts are compared with the thresholds in integers, counts * ADC_VREF_MV against
 * threshold * ADC_COUNTS_PER_VREF, which is the host's rule on volts = counts * vref / 4096
 * (drivers/board_calibration.py, BreakerState) without rounding. Header-only so the host
 * test (tests/firmware/test_breaker_rule.py) compiles this same code with gcc and feeds it and
 * the host's BreakerState the same readings. */
#ifndef BREAKER_H
#define BREAKER_H

#include <stdint.h>

#include "config.h"

typedef struct {
    uint8_t on;        /* the debounced state, 0 after reset */
    uint8_t candidate; /* the level being debounced */
    uint8_t count;     /* consecutive samples at that level */
} breaker_t;

/* Restart the debounce (the state is kept). */
static inline void breaker_restart(breaker_t *b) { b->count = 0; }

/* Feed one 12-bit reading; returns the debounced state. */
static inline uint8_t breaker_update(breaker_t *b, uint16_t raw) {
    uint32_t mv_x = (uint32_t)raw * ADC_VREF_MV; /* [mV] x ADC_COUNTS_PER_VREF */
    uint8_t level = b->on;
    if (mv_x > BREAKER_ON_MV * ADC_COUNTS_PER_VREF) level = 1;
    else if (mv_x < BREAKER_OFF_MV * ADC_COUNTS_PER_VREF) level = 0;
    if (level != b->on) {
        if (level != b->candidate) {
            b->candidate = level;
            b->count = 0;
        }
        if (++b->count >= BREAKER_DEBOUNCE) {
            b->on = level;
            b->count = 0;
        }
    } else {
        b->count = 0;
        b->candidate = b->on;
    }
    return b->on;
}

#endif
