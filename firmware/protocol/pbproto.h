/* Sensor-board wire protocol (firmware/PROTOCOL.md), portable C99: no allocation, no I/O.
 * Shared by the ATmega328P firmware and the host build (firmware/host/). */
#ifndef PBPROTO_H
#define PBPROTO_H

#include <stddef.h>
#include <stdint.h>

#ifndef PB_PROTOCOL_VERSION /* overridable only to build a version-mismatch test firmware */
#define PB_PROTOCOL_VERSION 1u
#endif
#define PB_MAX_PAYLOAD 64u
#define PB_HEADER_LEN 4u /* version, type, seq (u16 LE) */
#define PB_CRC_LEN 2u
#define PB_MIN_RAW (PB_HEADER_LEN + PB_CRC_LEN)
#define PB_MAX_RAW (PB_HEADER_LEN + PB_MAX_PAYLOAD + PB_CRC_LEN) /* 70 */
#define PB_COBS_MAX(n) ((n) + ((n) / 254u) + 1u)
#define PB_MAX_ENCODED PB_COBS_MAX(PB_MAX_RAW) /* 71 */
#define PB_MAX_WIRE (PB_MAX_ENCODED + 2u)      /* with both delimiters */
#define PB_ADC_COUNTS_MAX 4092u /* largest SAMPLE reading: (16 x 1023 + 2) >> 2 */

enum pb_type {
    PB_HELLO = 0x01,
    PB_INFO = 0x02,
    PB_START = 0x03,
    PB_STOP = 0x04,
    PB_LED_CONFIG = 0x05,
    PB_ACK = 0x06,
    PB_TIME_REQ = 0x10,
    PB_TIME_RESP = 0x11,
    PB_SAMPLE = 0x20,
    PB_LED_EDGE = 0x21,
    PB_STATUS = 0x30,
    PB_LOG = 0x40,
};

enum pb_result { PB_OK = 0, PB_BAD_LENGTH = 1, PB_BAD_VALUE = 2, PB_UNKNOWN_TYPE = 3 };

/* Parse outcome of one delimited chunk. */
enum pb_parse {
    PB_PARSE_OK = 0,
    PB_PARSE_EMPTY = 1,    /* nothing between delimiters: not an error */
    PB_PARSE_COBS = 2,     /* COBS decoding failed */
    PB_PARSE_SHORT = 3,    /* fewer than 6 decoded bytes */
    PB_PARSE_LONG = 4,     /* more than 70 decoded bytes */
    PB_PARSE_CRC = 5,      /* CRC mismatch */
    PB_PARSE_VERSION = 6,  /* good CRC, other protocol version */
    PB_PARSE_LENGTH = 7,   /* payload length does not match its type */
    PB_PARSE_VALUE = 8,    /* impossible field value (SAMPLE counts > 4092 or flags > 1, LED_EDGE state > 1) */
};

typedef struct {
    uint8_t version;
    uint8_t type;
    uint16_t seq;
    uint8_t len;
    uint8_t payload[PB_MAX_PAYLOAD];
} pb_frame_t;

uint16_t pb_crc16(const uint8_t *data, size_t len);
uint16_t pb_crc16_update(uint16_t crc, uint8_t byte);

/* COBS: returns the encoded length (never writes 0x00). dst must hold PB_COBS_MAX(len). */
size_t pb_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst);
/* Returns decoded length, or -1 on malformed input (a zero byte, or a code past the end). */
int pb_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap);

/* 1 if a board -> host payload of its type's length holds possible values (SAMPLE counts at
 * most PB_ADC_COUNTS_MAX and flags bit 0 only, LED_EDGE state 0 or 1); 1 for other types. */
int pb_values_ok(uint8_t type, const uint8_t *payload, uint8_t len);

/* Expected payload length of a type: >= 0 fixed, -1 variable (LOG: 1..64), -2 unknown type. */
int pb_payload_len(uint8_t type);

/* Build a complete wire frame (0x00, COBS, 0x00) into out (>= PB_MAX_WIRE bytes).
 * Returns the byte count, or 0 if len > PB_MAX_PAYLOAD. */
size_t pb_build(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out);
size_t pb_build_version(uint8_t version, uint8_t type, uint16_t seq, const uint8_t *payload,
                        uint8_t len, uint8_t *out);

/* Parse the bytes between two delimiters (no 0x00 inside). A 16-bit CRC detects every error
 * burst up to 16 bits; other corruptions pass it with probability about 2^-16, so the length
 * per type and the value checks (pb_values_ok) are the last line (PROTOCOL.md, "Error detection"). */
enum pb_parse pb_parse(const uint8_t *enc, size_t len, pb_frame_t *out);

/* Little-endian helpers. */
static inline void pb_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void pb_put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t pb_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static inline uint32_t pb_get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Incremental receiver: feed bytes one at a time; returns 1 when *out holds a valid frame,
 * 0 otherwise (counters updated). Resynchronises on every 0x00. */
typedef struct {
    uint8_t buf[PB_MAX_ENCODED];
    uint8_t n;
    uint8_t overflow;
    uint16_t ok, crc_errors, framing_errors, version_errors;
} pb_rx_t;

void pb_rx_init(pb_rx_t *rx);
int pb_rx_feed(pb_rx_t *rx, uint8_t byte, pb_frame_t *out);

#endif
