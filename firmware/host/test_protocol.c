/* Host unit test of the shared protocol code: CRC check value, COBS edge cases, frame
 * round trips of every length, the receiver's resync and rejection. Exit status 0 = pass. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pbproto.h"

static int failures;
#define CHECK(cond)                                                                   \
    do {                                                                              \
        if (!(cond)) {                                                                \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond);  \
            failures++;                                                               \
        }                                                                             \
    } while (0)

static uint32_t rng = 12345u;
static uint8_t rnd(void) {
    rng = rng * 1103515245u + 12345u;
    return (uint8_t)(rng >> 16);
}

static void test_crc(void) {
    CHECK(pb_crc16((const uint8_t *)"123456789", 9) == 0x29B1);
    CHECK(pb_crc16(NULL, 0) == 0xFFFF);
}

static void test_cobs(void) {
    static const struct { uint8_t in[8]; size_t n; uint8_t out[10]; size_t m; } v[] = {
        {{0x00}, 1, {0x01, 0x01}, 2},
        {{0x00, 0x00}, 2, {0x01, 0x01, 0x01}, 3},
        {{0x11, 0x22, 0x00, 0x33}, 4, {0x03, 0x11, 0x22, 0x02, 0x33}, 5},
        {{0x11, 0x22, 0x33, 0x44}, 4, {0x05, 0x11, 0x22, 0x33, 0x44}, 5},
        {{0x11, 0x00, 0x00, 0x00}, 4, {0x02, 0x11, 0x01, 0x01, 0x01}, 5},
    };
    for (size_t i = 0; i < sizeof v / sizeof v[0]; i++) {
        uint8_t enc[16], dec[16];
        size_t m = pb_cobs_encode(v[i].in, v[i].n, enc);
        CHECK(m == v[i].m && memcmp(enc, v[i].out, m) == 0);
        CHECK(pb_cobs_decode(enc, m, dec, sizeof dec) == (int)v[i].n && memcmp(dec, v[i].in, v[i].n) == 0);
    }
    /* long runs around the 254-byte group boundary */
    for (size_t n = 250; n < 520; n++) {
        uint8_t src[520], enc[PB_COBS_MAX(520)], dec[520];
        for (size_t k = 0; k < n; k++) src[k] = (uint8_t)(k % 7 == 6 && n % 2 ? 0 : 1 + rnd() % 255);
        size_t m = pb_cobs_encode(src, n, enc);
        CHECK(m <= PB_COBS_MAX(n));
        CHECK(memchr(enc, 0, m) == NULL);
        CHECK(pb_cobs_decode(enc, m, dec, sizeof dec) == (int)n && memcmp(dec, src, n) == 0);
    }
    uint8_t bad[] = {0x05, 0x11, 0x22}, dec[8];
    CHECK(pb_cobs_decode(bad, sizeof bad, dec, sizeof dec) == -1);
    uint8_t zero[] = {0x02, 0x00};
    CHECK(pb_cobs_decode(zero, sizeof zero, dec, sizeof dec) == -1);
}

static void test_frames(void) {
    uint8_t wire[PB_MAX_WIRE], payload[PB_MAX_PAYLOAD];
    pb_frame_t f;
    for (int len = 0; len <= (int)PB_MAX_PAYLOAD; len++) {
        for (int rep = 0; rep < 50; rep++) {
            for (int k = 0; k < len; k++) payload[k] = rep % 3 == 0 ? 0 : rnd();
            uint16_t seq = (uint16_t)(rnd() | (rnd() << 8));
            size_t n = pb_build(PB_LOG, seq, payload, (uint8_t)len, wire);
            CHECK(n >= 8 && n <= PB_MAX_WIRE && wire[0] == 0 && wire[n - 1] == 0);
            CHECK(memchr(wire + 1, 0, n - 2) == NULL);
            enum pb_parse r = pb_parse(wire + 1, n - 2, &f);
            CHECK(len == 0 ? r == PB_PARSE_LENGTH : r == PB_PARSE_OK);
            CHECK(f.type == PB_LOG && f.seq == seq && f.len == len && memcmp(f.payload, payload, len) == 0);
            /* a single-bit flip of a data byte (not a COBS code byte) is a 1-bit error of the
             * decoded frame, which the CRC always detects; a flipped code byte moves the frame's
             * zeros, an error the CRC misses with probability about 2^-16 (not checked here) */
            size_t next_code = 1;
            for (size_t byte = 1; byte < n - 1; byte++) {
                if (byte == next_code) {
                    next_code += wire[byte];
                    continue;
                }
                uint8_t save = wire[byte];
                wire[byte] ^= (uint8_t)(1u << (rnd() % 8));
                if (wire[byte] != 0) CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_CRC);
                wire[byte] = save;
            }
        }
    }
    CHECK(pb_build(PB_LOG, 0, payload, 65, wire) == 0);
    /* wrong length for a fixed-length type, wrong version */
    size_t n = pb_build(PB_SAMPLE, 1, payload, 14, wire);
    CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_LENGTH);
    n = pb_build_version(2, PB_INFO, 1, payload, 20, wire);
    CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_VERSION && f.version == 2);
    /* impossible values with a good CRC: counts above 4092, unknown flags, LED state 2 */
    memset(payload, 0, 15);
    n = pb_build(PB_SAMPLE, 1, payload, 15, wire);
    CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_OK);
    for (int field = 8; field < 14; field += 2) {
        memset(payload, 0, 15);
        pb_put_u16(payload + field, PB_ADC_COUNTS_MAX);
        n = pb_build(PB_SAMPLE, 1, payload, 15, wire);
        CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_OK);
        pb_put_u16(payload + field, PB_ADC_COUNTS_MAX + 1u);
        n = pb_build(PB_SAMPLE, 1, payload, 15, wire);
        CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_VALUE);
    }
    memset(payload, 0, 15);
    payload[14] = 2;
    n = pb_build(PB_SAMPLE, 1, payload, 15, wire);
    CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_VALUE);
    memset(payload, 0, 9);
    payload[8] = 2;
    n = pb_build(PB_LED_EDGE, 1, payload, 9, wire);
    CHECK(pb_parse(wire + 1, n - 2, &f) == PB_PARSE_VALUE);
}

static void test_receiver(void) {
    uint8_t stream[4096], payload[PB_MAX_PAYLOAD];
    size_t n = 0;
    int sent = 0;
    pb_rx_t rx;
    pb_frame_t f;
    pb_rx_init(&rx);
    /* garbage, then frames, a corrupted one, an over-long chunk, more frames */
    for (int i = 0; i < 100; i++) stream[n++] = (uint8_t)(1 + rnd() % 255);
    for (int i = 0; i < 20; i++) {
        for (int k = 0; k < 15; k++) payload[k] = rnd();
        for (int k = 9; k < 14; k += 2) payload[k] &= 0x0F; /* counts 0..4095: keep them <= 4092 */
        for (int k = 8; k < 14; k += 2) if (pb_get_u16(payload + k) > PB_ADC_COUNTS_MAX) payload[k] = 0;
        payload[14] &= 1u;
        size_t m = pb_build(PB_SAMPLE, (uint16_t)i, payload, 15, stream + n);
        if (i == 7) stream[n + 5] ^= 0x40;
        if (i != 7) sent++;
        n += m;
        if (i == 12) {
            for (int k = 0; k < 200; k++) stream[n++] = 0x55;
            stream[n++] = 0;
        }
    }
    int got = 0;
    uint16_t last = 0xFFFF;
    for (size_t i = 0; i < n; i++) {
        if (pb_rx_feed(&rx, stream[i], &f)) {
            got++;
            CHECK(f.type == PB_SAMPLE && f.seq != 7 && (last == 0xFFFF || f.seq > last));
            last = f.seq;
        }
    }
    CHECK(got == sent);
    CHECK(rx.ok == sent);
    CHECK(rx.crc_errors + rx.framing_errors == 3); /* leading garbage, corrupted, over-long */
}

int main(void) {
    test_crc();
    test_cobs();
    test_frames();
    test_receiver();
    if (failures) {
        fprintf(stderr, "test_protocol: %d failure(s)\n", failures);
        return 1;
    }
    printf("test_protocol: all checks passed\n");
    return 0;
}
