/* The firmware's breaker rule (src/breaker.h) on the host: reads 12-bit readings, one per line
 * on stdin, and prints the debounced state after each (0 or 1), one per line. Used by
 * tests/firmware/test_breaker_rule.py to check the host's BreakerState against the firmware's
 * own code. */
#include <stdio.h>
#include <stdlib.h>

#include "breaker.h"

int main(void) {
    breaker_t b = {0, 0, 0};
    char line[64];
    while (fgets(line, sizeof line, stdin)) {
        long raw = strtol(line, NULL, 10);
        if (raw < 0 || raw > 0xFFFF) {
            fprintf(stderr, "reading out of range: %ld\n", raw);
            return 2;
        }
        printf("%u\n", (unsigned)breaker_update(&b, (uint16_t)raw));
    }
    return 0;
}
