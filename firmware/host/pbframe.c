/* Host tool built from the shared protocol code, for cross-checks with other implementations.
 *   pbframe encode   stdin: lines "version type seq hexpayload" -> stdout: wire bytes
 *   pbframe decode   stdin: wire bytes -> stdout: lines "version type seq hexpayload" per
 *                    valid frame, then "counters ok crc framing version". */
#include <stdio.h>
#include <string.h>

#include "pbproto.h"

static int hexval(int c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static int encode(void) {
    char line[512];
    while (fgets(line, sizeof line, stdin)) {
        unsigned version, type, seq;
        char hex[300] = "";
        int k = sscanf(line, "%u %u %u %299s", &version, &type, &seq, hex);
        if (k < 3) continue;
        if (k == 3 || strcmp(hex, "-") == 0) hex[0] = 0;
        uint8_t payload[PB_MAX_PAYLOAD], wire[PB_MAX_WIRE];
        size_t hl = strlen(hex);
        if (hl % 2 || hl / 2 > PB_MAX_PAYLOAD) {
            fprintf(stderr, "pbframe: bad payload '%s'\n", hex);
            return 2;
        }
        for (size_t i = 0; i < hl / 2; i++) {
            int hi = hexval(hex[2 * i]), lo = hexval(hex[2 * i + 1]);
            if (hi < 0 || lo < 0) {
                fprintf(stderr, "pbframe: bad hex '%s'\n", hex);
                return 2;
            }
            payload[i] = (uint8_t)(hi << 4 | lo);
        }
        size_t n = pb_build_version((uint8_t)version, (uint8_t)type, (uint16_t)seq, payload,
                                    (uint8_t)(hl / 2), wire);
        fwrite(wire, 1, n, stdout);
    }
    return 0;
}

static int decode(void) {
    pb_rx_t rx;
    pb_frame_t f;
    int c;
    pb_rx_init(&rx);
    while ((c = getchar()) != EOF) {
        if (pb_rx_feed(&rx, (uint8_t)c, &f)) {
            printf("%u %u %u ", f.version, f.type, f.seq);
            if (!f.len) printf("-");
            for (int i = 0; i < f.len; i++) printf("%02x", f.payload[i]);
            printf("\n");
        }
    }
    pb_rx_feed(&rx, 0, &f);
    printf("counters %u %u %u %u\n", rx.ok, rx.crc_errors, rx.framing_errors, rx.version_errors);
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "encode") == 0) return encode();
    if (argc == 2 && strcmp(argv[1], "decode") == 0) return decode();
    fprintf(stderr, "usage: pbframe encode|decode\n");
    return 2;
}
