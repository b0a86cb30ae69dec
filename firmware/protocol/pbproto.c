#include "pbproto.h"

uint16_t pb_crc16_update(uint16_t crc, uint8_t byte) {
    crc ^= (uint16_t)byte << 8;
    for (uint8_t i = 0; i < 8; i++)
        crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    return crc;
}

uint16_t pb_crc16(const uint8_t *data, size_t len) {
    uint16_t crc = 0xFFFFu;
    while (len--) crc = pb_crc16_update(crc, *data++);
    return crc;
}

size_t pb_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst) {
    size_t code_at = 0, out = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        if (src[i] == 0) {
            dst[code_at] = code;
            code_at = out++;
            code = 1;
        } else {
            dst[out++] = src[i];
            if (++code == 0xFF) {
                dst[code_at] = code;
                code_at = out++;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    return out;
}

int pb_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap) {
    size_t i = 0, out = 0;
    while (i < len) {
        uint8_t code = src[i++];
        if (code == 0) return -1;
        if (i + code - 1u > len) return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (src[i] == 0 || out >= dst_cap) return -1;
            dst[out++] = src[i++];
        }
        if (code != 0xFF && i < len) {
            if (out >= dst_cap) return -1;
            dst[out++] = 0;
        }
    }
    return (int)out;
}

int pb_payload_len(uint8_t type) {
    switch (type) {
    case PB_HELLO: return 1;
    case PB_INFO: return 20;
    case PB_START: return 2;
    case PB_STOP: return 0;
    case PB_LED_CONFIG: return 15;
    case PB_ACK: return 4;
    case PB_TIME_REQ: return 4;
    case PB_TIME_RESP: return 12;
    case PB_SAMPLE: return 15;
    case PB_LED_EDGE: return 9;
    case PB_STATUS: return 17;
    case PB_LOG: return -1;
    default: return -2;
    }
}

int pb_values_ok(uint8_t type, const uint8_t *payload, uint8_t len) {
    if (type == PB_SAMPLE && len == 15) {
        for (uint8_t i = 8; i < 14; i += 2)
            if (pb_get_u16(payload + i) > PB_ADC_COUNTS_MAX) return 0;
        return payload[14] <= 1u;
    }
    if (type == PB_LED_EDGE && len == 9) return payload[8] <= 1u;
    return 1;
}

size_t pb_build_version(uint8_t version, uint8_t type, uint16_t seq, const uint8_t *payload,
                        uint8_t len, uint8_t *out) {
    uint8_t raw[PB_MAX_RAW];
    if (len > PB_MAX_PAYLOAD) return 0;
    raw[0] = version;
    raw[1] = type;
    pb_put_u16(raw + 2, seq);
    for (uint8_t i = 0; i < len; i++) raw[PB_HEADER_LEN + i] = payload[i];
    size_t n = PB_HEADER_LEN + len;
    pb_put_u16(raw + n, pb_crc16(raw, n));
    n += PB_CRC_LEN;
    out[0] = 0;
    size_t e = pb_cobs_encode(raw, n, out + 1);
    out[1 + e] = 0;
    return e + 2;
}

size_t pb_build(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out) {
    return pb_build_version(PB_PROTOCOL_VERSION, type, seq, payload, len, out);
}

enum pb_parse pb_parse(const uint8_t *enc, size_t len, pb_frame_t *out) {
    uint8_t raw[PB_MAX_RAW + 1];
    if (len == 0) return PB_PARSE_EMPTY;
    if (len > PB_MAX_ENCODED) return PB_PARSE_LONG;
    int n = pb_cobs_decode(enc, len, raw, sizeof raw);
    if (n < 0) return PB_PARSE_COBS;
    if (n < (int)PB_MIN_RAW) return PB_PARSE_SHORT;
    if (n > (int)PB_MAX_RAW) return PB_PARSE_LONG;
    uint8_t plen = (uint8_t)(n - (int)PB_MIN_RAW);
    if (pb_crc16(raw, (size_t)n - PB_CRC_LEN) != pb_get_u16(raw + n - PB_CRC_LEN)) return PB_PARSE_CRC;
    out->version = raw[0];
    out->type = raw[1];
    out->seq = pb_get_u16(raw + 2);
    out->len = plen;
    for (uint8_t i = 0; i < plen; i++) out->payload[i] = raw[PB_HEADER_LEN + i];
    if (raw[0] != PB_PROTOCOL_VERSION) return PB_PARSE_VERSION;
    int want = pb_payload_len(raw[1]);
    if (want == -1 ? (plen < 1) : (want >= 0 && plen != (uint8_t)want)) return PB_PARSE_LENGTH;
    if (!pb_values_ok(raw[1], out->payload, plen)) return PB_PARSE_VALUE;
    return PB_PARSE_OK; /* unknown types pass: the application answers PB_UNKNOWN_TYPE */
}

void pb_rx_init(pb_rx_t *rx) {
    rx->n = 0;
    rx->overflow = 0;
    rx->ok = rx->crc_errors = rx->framing_errors = rx->version_errors = 0;
}

static void sat_inc(uint16_t *c) {
    if (*c != 0xFFFFu) (*c)++;
}

int pb_rx_feed(pb_rx_t *rx, uint8_t byte, pb_frame_t *out) {
    if (byte != 0) {
        if (rx->n < sizeof rx->buf) rx->buf[rx->n++] = byte;
        else rx->overflow = 1;
        return 0;
    }
    enum pb_parse r = rx->overflow ? PB_PARSE_LONG : pb_parse(rx->buf, rx->n, out);
    rx->n = 0;
    rx->overflow = 0;
    switch (r) {
    case PB_PARSE_OK: sat_inc(&rx->ok); return 1;
    case PB_PARSE_EMPTY: return 0;
    case PB_PARSE_CRC: sat_inc(&rx->crc_errors); return 0;
    case PB_PARSE_VERSION: sat_inc(&rx->version_errors); sat_inc(&rx->framing_errors); return 0;
    default: sat_inc(&rx->framing_errors); return 0;
    }
}
