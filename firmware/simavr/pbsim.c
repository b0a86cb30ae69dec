/* simavr harness for the sensor-board firmware.
 *
 *   pbsim [-d duration_s] [-s script] [-l ledlog] [-c corrupt_ppm] [-r] [-L link] [-P pull_ms] firmware.elf
 *
 * Runs the ELF on an ATmega328P at 16 MHz, bridges UART0 to a pty (prints "PTY <path>" on
 * stdout once ready), feeds scripted ADC millivolts and logs every edge of the LED pin (PB1)
 * as "LED <sim_ns> <0|1>" to ledlog. Script lines: "<t_ms> <channel> <millivolts>": from
 * simulated time t_ms on, channel reads that voltage. The ADC follows the datasheet's transfer,
 * code = Vin * 1024 / Vref rounded (code k centred on k * Vref / 1024), clipped to 1023; simavr's
 * own is floor(mV * 1023 / Vref), so the harness hands simavr the millivolts that give that code.
 * Each conversion adds a cyclic dither spread evenly over one 10-bit LSB around 0 (16 steps; any
 * 16 consecutive conversions sum the whole cycle, so their codes sum to round(16 Vin 1024 / Vref)),
 * the input noise that makes 16x oversampling yield 12 bits. -c corrupts that many bytes per
 * million of the board's output (fault injection); -r paces simulated time to wall time.
 * -L keeps a symlink at that path pointing to the current pty (a stable port name, like a udev
 * rule). SIGUSR1 pulls the cable: the pty is closed (the host's reads fail), the board's output
 * is lost for pull_ms of wall time (-P, default 500), then a new pty is opened, the link is
 * updated and "PTY <path>" is printed again. The board keeps running throughout.
 * Ends after the duration, on SIGTERM/SIGINT, or when the firmware sleeps with interrupts off. */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "config.h" /* UART_BAUD, ADC_VREF_MV: the firmware's */

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_time.h"

#define MAX_STEPS 1024
typedef struct { uint64_t t_ns; int ch; uint32_t mv; } step_t;
static step_t steps[MAX_STEPS];
static int n_steps;
static avr_t *avr;
static int master = -1;
static FILE *ledlog;
static uint32_t corrupt_ppm;
static uint32_t rng_state = 0x12345678u;
static volatile sig_atomic_t stop, pull_req;
static const char *link_path;
static int xon = 1;
static uint64_t last_feed_ns;
static unsigned dither_k[8];
static const uint8_t dither_step[16] = {0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15}; /* each once */
static unsigned long tx_bytes, tx_lost, rx_bytes, led_edges, corrupted;

static uint64_t sim_ns(void) { return avr_cycles_to_nsec(avr, avr->cycle); }

static uint32_t rnd(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

static uint32_t voltage(int ch, uint64_t t) {
    uint32_t mv = 0;
    for (int i = 0; i < n_steps; i++)
        if (steps[i].ch == ch && steps[i].t_ns <= t) mv = steps[i].mv;
    return mv;
}

static void adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    union { avr_adc_mux_t mux; uint32_t v; } m = {.v = value};
    if (m.mux.kind != ADC_MUX_SINGLE || m.mux.src > 7) return;
    int ch = m.mux.src;
    /* dither (i + 0.5) / 16 - 0.5 LSB, then the datasheet's rounding quantizer */
    double lsb = (double)dither_step[dither_k[ch]++ % 16];
    double x = voltage(ch, sim_ns()) * 1024.0 / ADC_VREF_MV + (lsb + 0.5) / 16.0 - 0.5;
    long code = (long)floor(x + 0.5);
    if (code < 0) code = 0;
    if (code > 1023) code = 1023;
    /* simavr reads floor(mv * 1023 / vref): the least mv with that floor equal to code */
    uint32_t mv = (uint32_t)((code * ADC_VREF_MV + 1022) / 1023);
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + ch), mv);
}

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    tx_bytes++;
    if (corrupt_ppm && rnd() % 1000000u < corrupt_ppm) {
        b ^= (uint8_t)(1u << (rnd() % 8));
        corrupted++;
    }
    if (master < 0 || write(master, &b, 1) != 1) tx_lost++; /* cable out, no reader, or buffer full */
}

static void uart_xon(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 1; }
static void uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 0; }

static void led_pin(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    static int last = -1;
    int v = value ? 1 : 0;
    if (v == last) return;
    last = v;
    led_edges++;
    if (ledlog) fprintf(ledlog, "LED %llu %d\n", (unsigned long long)sim_ns(), v);
}

static void on_signal(int sig) { (void)sig; stop = 1; }
static void on_pull(int sig) { (void)sig; pull_req = 1; }

static uint64_t wall_ns(void) {
    struct timespec w;
    clock_gettime(CLOCK_MONOTONIC, &w);
    return (uint64_t)w.tv_sec * 1000000000ull + (uint64_t)w.tv_nsec;
}

/* A new raw, non-blocking pty master; the link (if any) is switched atomically to its slave. */
static int open_pty(void) {
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) || unlockpt(m)) {
        perror("pty");
        exit(2);
    }
    struct termios tio;
    tcgetattr(m, &tio);
    cfmakeraw(&tio);
    tcsetattr(m, TCSANOW, &tio);
    fcntl(m, F_SETFL, O_NONBLOCK);
    if (link_path) {
        char tmp[4096];
        snprintf(tmp, sizeof tmp, "%s.tmp%d", link_path, (int)getpid());
        unlink(tmp);
        if (symlink(ptsname(m), tmp) || rename(tmp, link_path)) {
            perror(link_path);
            exit(2);
        }
    }
    printf("PTY %s\n", ptsname(m));
    fflush(stdout);
    return m;
}

static void load_script(const char *path) {
    FILE *f = fopen(path, "r");
    if (!f) {
        perror(path);
        exit(2);
    }
    double t_ms;
    int ch;
    unsigned mv;
    char line[256];
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#') continue;
        if (sscanf(line, "%lf %d %u", &t_ms, &ch, &mv) != 3) continue;
        if (n_steps == MAX_STEPS || ch < 0 || ch > 7 || mv > 5000) {
            fprintf(stderr, "pbsim: bad script line: %s", line);
            exit(2);
        }
        steps[n_steps++] = (step_t){(uint64_t)(t_ms * 1e6), ch, mv};
    }
    fclose(f);
}

int main(int argc, char **argv) {
    double duration_s = 0;
    int realtime = 0, opt;
    double pull_ms = 500;
    const char *script = NULL, *ledpath = NULL;
    while ((opt = getopt(argc, argv, "d:s:l:c:rL:P:")) != -1) {
        switch (opt) {
        case 'd': duration_s = atof(optarg); break;
        case 's': script = optarg; break;
        case 'l': ledpath = optarg; break;
        case 'c': corrupt_ppm = (uint32_t)strtoul(optarg, NULL, 10); break;
        case 'r': realtime = 1; break;
        case 'L': link_path = optarg; break;
        case 'P': pull_ms = atof(optarg); break;
        default: fprintf(stderr, "usage: pbsim [-d s] [-s script] [-l ledlog] [-c ppm] [-r] fw.elf\n"); return 2;
        }
    }
    if (optind >= argc) {
        fprintf(stderr, "pbsim: missing firmware ELF\n");
        return 2;
    }
    prctl(PR_SET_PDEATHSIG, SIGTERM); /* never outlive the test that started us */
    if (script) load_script(script);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[optind], &fw)) {
        fprintf(stderr, "pbsim: cannot read %s\n", argv[optind]);
        return 2;
    }
    if (!fw.frequency) fw.frequency = 16000000;
    avr = avr_make_mcu_by_name(fw.mmcu[0] ? fw.mmcu : "atmega328p");
    if (!avr) {
        fprintf(stderr, "pbsim: unknown MCU %s\n", fw.mmcu);
        return 2;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    if (!fw.avcc) {
        fprintf(stderr, "pbsim: the ELF lacks AVR_MCU_VOLTAGES; ADC would read 0\n");
        return 2;
    }

    if (ledpath) {
        ledlog = fopen(ledpath, "w");
        if (!ledlog) {
            perror(ledpath);
            return 2;
        }
        setvbuf(ledlog, NULL, _IOLBF, 0);
    }

    uint32_t f = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
    f &= ~AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER), adc_trigger, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1), led_pin, NULL);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);
    signal(SIGUSR1, on_pull);

    const uint64_t byte_ns = 10ull * 1000000000ull / UART_BAUD; /* host -> board at the firmware's line rate */
    uint64_t end_ns = duration_s > 0 ? (uint64_t)(duration_s * 1e9) : UINT64_MAX;
    struct timespec t0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    uint64_t max_lag_ns = 0;
    /* simulated time 0 in CLOCK_MONOTONIC (with -r, simulated time follows it; the host's
     * time.monotonic() is the same clock) */
    printf("CLOCK %lld.%09ld\n", (long long)t0.tv_sec, t0.tv_nsec);
    master = open_pty();
    uint64_t reconnect_wall_ns = 0;
    int state = cpu_Running;
    unsigned long iter = 0;
    while (!stop && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(avr);
        if ((++iter & 255) != 0) continue;
        uint64_t now = sim_ns();
        if (now >= end_ns) break;
        if (pull_req) { /* cable pulled: the host sees its port fail */
            pull_req = 0;
            if (master >= 0) close(master);
            master = -1;
            reconnect_wall_ns = wall_ns() + (uint64_t)(pull_ms * 1e6);
        }
        if (master < 0 && wall_ns() >= reconnect_wall_ns) master = open_pty();
        if (master >= 0 && xon && now - last_feed_ns >= byte_ns) { /* host -> board at the line rate */
            uint8_t b;
            if (read(master, &b, 1) == 1) {
                avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), b);
                rx_bytes++;
                last_feed_ns = now;
            }
        }
        if (realtime) { /* every 256 instructions (~20 µs simulated): keep within ~0.1 ms of wall time */
            struct timespec w;
            clock_gettime(CLOCK_MONOTONIC, &w);
            uint64_t wall = (uint64_t)(w.tv_sec - t0.tv_sec) * 1000000000ull + (uint64_t)(w.tv_nsec - t0.tv_nsec);
            if (wall > now + max_lag_ns) max_lag_ns = wall - now;
            if (now > wall + 100000ull) {
                struct timespec d = {0, (long)(now - wall)};
                if (d.tv_nsec > 50000000L) d.tv_nsec = 50000000L;
                nanosleep(&d, NULL);
            }
        }
    }
    if (realtime) fprintf(stderr, "pbsim: max lag of simulated behind wall time %.3f ms\n", max_lag_ns / 1e6);
    fprintf(stderr, "pbsim: done at %.6f s simulated, state %d, tx %lu (lost %lu, corrupted %lu), rx %lu, led edges %lu\n",
            sim_ns() / 1e9, state, tx_bytes, tx_lost, corrupted, rx_bytes, led_edges);
    if (ledlog) fclose(ledlog);
    if (link_path) unlink(link_path);
    return state == cpu_Crashed ? 1 : 0;
}
