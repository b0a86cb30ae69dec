/* Sensor-board firmware for the ATmega328P: reward-sensor ADC sampling, finger-LED pattern
 * with hardware-timed edges, µs clock, time sync, heartbeat. Protocol: ../PROTOCOL.md.
 *
 * Timer1 runs free at 2 MHz (0.5 µs ticks) and is the board clock, started by the first code
 * after the reset vector (clock_start, in .init3). Compare A times the LED edges (the ISR
 * toggles the pin first thing), compare B schedules sample instants. Both schedule in µs with
 * 32-bit wrap-around arithmetic; waits longer than one timer period (32.768 ms) are split into
 * 16.384 ms hops. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <string.h>

#include "avr_mcu_section.h"
#include "breaker.h"
#include "config.h"
#include "pbproto.h"

AVR_MCU(F_CPU, "atmega328p");
AVR_MCU_VOLTAGES(5000, 5000, 5000);

/* ------------------------------------------------------------------ clock */
static volatile uint32_t t1_overflows;

/* Start the board clock before the C runtime's start-up (.init4 clears .bss and copies .data,
 * about 290 us on this firmware, which main() used to wait for): board time 0 is then 14
 * cycles (under 1 us) after reset: the reset jump, .init2's stack set-up and these two stores.
 * A bootloader's time before the application is not counted. t1_overflows is cleared with .bss
 * meanwhile, well before the first overflow (32.768 ms). Naked, in .init3: no prologue, no
 * return, falls through to .init4. */
void clock_start(void) __attribute__((naked, used, section(".init3")));
void clock_start(void) {
    TCCR1A = 0;
    TCCR1B = (1 << CS11); /* normal mode, clk/8 = 2 MHz */
}

ISR(TIMER1_OVF_vect) { t1_overflows++; }

/* Board time in µs; call with interrupts enabled or disabled. */
static uint32_t now_us(void) {
    uint8_t sreg = SREG;
    cli();
    uint16_t t = TCNT1;
    uint32_t o = t1_overflows;
    if ((TIFR1 & (1 << TOV1)) && t < 0x8000u) o++; /* overflow pending, not yet counted */
    SREG = sreg;
    return (o << 15) | (t >> 1);
}

static uint8_t sat_inc(volatile uint16_t *c) {
    if (*c != 0xFFFFu) (*c)++;
    return 0;
}

/* ------------------------------------------------------------------ UART */
#define TX_SIZE 256
#define RX_SIZE 128
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail; /* uint8_t indices wrap at 256 = TX_SIZE */
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint32_t rx_delim_us[4];
static volatile uint8_t rx_delim_head, rx_delim_tail;
static volatile uint16_t uart_errors, tx_dropped;
static uint16_t tx_seq;

ISR(USART_RX_vect) {
    uint8_t status = UCSR0A;
    uint8_t b = UDR0;
    if (status & ((1 << FE0) | (1 << DOR0))) sat_inc(&uart_errors);
    uint8_t next = (uint8_t)((rx_head + 1) % RX_SIZE);
    if (next == rx_tail) {
        sat_inc(&uart_errors);
        return;
    }
    rx_buf[rx_head] = b;
    rx_head = next;
    if (b == 0) {
        rx_delim_us[rx_delim_head & 3] = now_us();
        rx_delim_head++;
    }
}

ISR(USART_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail++;
}

#define UART_UBRR ((F_CPU + 4UL * UART_BAUD) / (8UL * UART_BAUD) - 1UL) /* U2X: baud = F_CPU / (8 (UBRR + 1)) */
#define UART_BAUD_REAL (F_CPU / (8UL * (UART_UBRR + 1UL)))
#if (UART_BAUD_REAL > UART_BAUD ? UART_BAUD_REAL - UART_BAUD : UART_BAUD - UART_BAUD_REAL) * 200UL > UART_BAUD
#error "UART_BAUD is more than 0.5 % off at this F_CPU: choose a rate that F_CPU / 8 divides (nearly)"
#endif

static void uart_init(void) {
    UCSR0A = (1 << U2X0);
    uint16_t ubrr = (uint16_t)UART_UBRR;
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);
}

/* Queue one frame; a frame that does not fit is dropped whole (its seq is still used, so the
 * host sees the gap). Safe to call from the main loop only. */
static void send(uint8_t type, const uint8_t *payload, uint8_t len) {
    uint8_t wire[PB_MAX_WIRE];
    size_t n = pb_build(type, tx_seq++, payload, len, wire);
    uint8_t free_bytes = (uint8_t)(tx_tail - tx_head - 1); /* 255 max */
    if (n > free_bytes) {
        sat_inc(&tx_dropped);
        return;
    }
    for (size_t i = 0; i < n; i++) {
        tx_buf[tx_head] = wire[i];
        tx_head++;
    }
    UCSR0B |= (1 << UDRIE0);
}

static void send_log(uint8_t level, const char *text) {
    uint8_t p[PB_MAX_PAYLOAD];
    uint8_t n = 0;
    p[n++] = level;
    while (*text && n < PB_MAX_PAYLOAD) p[n++] = (uint8_t)*text++;
    send(PB_LOG, p, n);
}

/* ------------------------------------------------------------------ scheduling on Timer1 compare */
typedef struct {
    uint32_t target_us; /* the event */
    uint32_t match_us;  /* the next compare match (target or an intermediate hop) */
    uint8_t active;
} sched_t;

/* Program the next match from reference time from_us (a past match, or now). Returns 1 if the
 * next match is the target. */
static uint8_t sched_next(sched_t *s, uint32_t from_us, volatile uint16_t *ocr) {
    uint32_t remaining = s->target_us - from_us;
    uint8_t final = remaining <= 32767UL;
    s->match_us = final ? s->target_us : from_us + 16384UL;
    *ocr = (uint16_t)(s->match_us << 1);
    return final;
}

/* ------------------------------------------------------------------ LED */
static sched_t led;
static volatile uint8_t led_mode, led_state;
static volatile uint32_t led_on_us, led_off_us, led_ext_us;
static volatile uint16_t led_lfsr;
typedef struct {
    uint32_t us;
    uint8_t on;
} edge_t;
static volatile edge_t edge_q[8];
static volatile uint8_t edge_head, edge_tail;
static uint32_t edge_counter;
static volatile uint16_t edge_overflows;

static uint32_t led_half(uint8_t next_on) {
    uint32_t d = next_on ? led_on_us : led_off_us;
    if (led_mode == 2) {
        uint16_t l = led_lfsr;
        uint8_t bit = (uint8_t)(l & 1u);
        l >>= 1;
        if (bit) l ^= 0xB400u;
        led_lfsr = l;
        if (bit) d += led_ext_us;
    }
    return d;
}

/* The pin is switched by the compare ISR as its first action (a fixed latency of about
 * 3 µs at 16 MHz); the reported time is the exact compare time. simavr 1.6 does not model
 * the OC1A set/clear output modes on the pin faithfully, so the pin stays a port pin. */
static void led_arm(uint8_t final) { (void)final; }

ISR(TIMER1_COMPA_vect) {
    if (!led.active) return;
    if (led.match_us != led.target_us) { /* intermediate hop */
        led_arm(sched_next(&led, led.match_us, &OCR1A));
        return;
    }
    LED_PIN_REG = (1 << LED_BIT); /* toggle the pin first: writing 1 to PINx toggles PORTx */
    uint32_t t = led.target_us;
    led_state = !led_state;
    uint8_t next = (uint8_t)((edge_head + 1) & 7);
    if (next != edge_tail) {
        edge_q[edge_head].us = t;
        edge_q[edge_head].on = led_state;
        edge_head = next;
    } else {
        sat_inc(&edge_overflows);
    }
    /* led_state is the current level: the half now starting has that level */
    led.target_us = t + led_half(led_state);
    led_arm(sched_next(&led, t, &OCR1A));
}

/* Apply a LED configuration (main loop). */
static void led_configure(uint8_t mode, uint32_t on_us, uint32_t off_us, uint32_t ext_us, uint16_t seed) {
    cli();
    led.active = 0;
    TIMSK1 &= (uint8_t)~(1 << OCIE1A);
    TCCR1A &= (uint8_t)~((1 << COM1A1) | (1 << COM1A0));
    uint32_t now = now_us();
    if (led_state) { /* switch off now, reported as an edge */
        led_state = 0;
        LED_PORT &= (uint8_t)~(1 << LED_BIT);
        uint8_t next = (uint8_t)((edge_head + 1) & 7);
        if (next != edge_tail) {
            edge_q[edge_head].us = now;
            edge_q[edge_head].on = 0;
            edge_head = next;
        }
    }
    led_mode = mode;
    if (mode) {
        led_on_us = on_us;
        led_off_us = off_us;
        led_ext_us = ext_us;
        led_lfsr = seed;
        led.target_us = now + START_DELAY_US;
        led.active = 1;
        led_arm(sched_next(&led, now, &OCR1A));
        TIFR1 = (1 << OCF1A);
        TIMSK1 |= (1 << OCIE1A);
    }
    sei();
}

/* ------------------------------------------------------------------ ADC sampling */
static sched_t smp;
static volatile uint32_t smp_period_us;
static volatile uint8_t streaming;
static volatile uint8_t adc_busy, adc_ch, adc_count;
static volatile uint16_t adc_acc;
static volatile uint16_t adc_result[3];
static volatile uint32_t adc_stamp, ready_stamp;
static volatile uint16_t ready_result[3];
static volatile uint8_t ready;
static volatile uint16_t adc_overruns;
static volatile uint8_t adc_discard; /* the conversion in flight belongs to an aborted run */
static const uint8_t adc_channels[3] = {ADC_CH_FLEX, ADC_CH_POT, ADC_CH_BREAKER};

static void adc_select(uint8_t i) {
    ADMUX = (1 << REFS0) | adc_channels[i]; /* AVcc reference */
    adc_count = 0;
    adc_acc = 0;
    ADCSRA |= (1 << ADSC);
}

ISR(TIMER1_COMPB_vect) {
    if (!smp.active) return;
    if (smp.match_us != smp.target_us) {
        sched_next(&smp, smp.match_us, &OCR1B);
        return;
    }
    uint32_t t = smp.target_us;
    if (adc_busy) sat_inc(&adc_overruns);
    else {
        adc_busy = 1;
        adc_stamp = t;
        adc_ch = 0;
        adc_select(0);
    }
    smp.target_us = t + smp_period_us;
    sched_next(&smp, t, &OCR1B);
}

ISR(ADC_vect) {
    uint16_t v = ADC;
    if (adc_discard) { /* sampling was stopped or restarted while this conversion ran */
        adc_discard = 0;
        return;
    }
    if (adc_count++ == 0) { /* first conversion after the mux switch: discard */
        ADCSRA |= (1 << ADSC);
        return;
    }
    adc_acc += v;
    if (adc_count < ADC_OVERSAMPLE + 1) {
        ADCSRA |= (1 << ADSC);
        return;
    }
    adc_result[adc_ch] = (uint16_t)((adc_acc + 2u) >> 2);
    if (++adc_ch < 3) {
        adc_select(adc_ch);
        return;
    }
    if (ready) sat_inc(&adc_overruns); /* main loop did not pick up the previous sample */
    for (uint8_t i = 0; i < 3; i++) ready_result[i] = adc_result[i];
    ready_stamp = adc_stamp;
    ready = 1;
    adc_busy = 0;
}

/* End the running sampling (main loop): no further instants, and a sample whose conversion is
 * under way is abandoned: the conversion in flight (ADSC set, or done with ADIF pending) is
 * discarded by the ADC ISR and nothing more is started. A sample already converted (ready)
 * stays, for the caller to send with its run's counter. */
static void sampling_abort(void) {
    cli();
    smp.active = 0;
    streaming = 0;
    TIMSK1 &= (uint8_t)~(1 << OCIE1B);
    if (adc_busy && (ADCSRA & ((1 << ADSC) | (1 << ADIF)))) adc_discard = 1;
    adc_busy = 0;
    sei();
}

static void sampling_start(uint16_t rate_hz) {
    cli();
    smp.active = 0;
    uint8_t adcsra = (uint8_t)(ADCSRA & ~((1 << ADPS2) | (1 << ADPS1) | (1 << ADPS0) | (1 << ADSC) | (1 << ADIF)));
    ADCSRA = adcsra | (rate_hz > ADC_SLOW_MAX_RATE_HZ ? ADC_PRESCALER_BITS_FAST : ADC_PRESCALER_BITS_SLOW);
    smp_period_us = (1000000UL + rate_hz / 2) / rate_hz;
    uint32_t now = now_us();
    smp.target_us = now + START_DELAY_US;
    sched_next(&smp, now, &OCR1B);
    smp.active = 1;
    streaming = 1;
    TIFR1 = (1 << OCF1B);
    TIMSK1 |= (1 << OCIE1B);
    sei();
}

/* ------------------------------------------------------------------ main loop */
static uint8_t reset_cause;
static uint16_t rate_hz;
static uint32_t sample_counter;
static breaker_t breaker;
static pb_rx_t rx;

static uint8_t flags(void) { return (uint8_t)((streaming ? 1 : 0) | (led_mode ? 2 : 0)); }

static void send_info(void) {
    uint8_t p[20];
    p[0] = PB_PROTOCOL_VERSION;
    p[1] = FW_MAJOR;
    p[2] = FW_MINOR;
    p[3] = FW_PATCH;
    memset(p + 4, 0, 8);
    memcpy(p + 4, BOARD_ID, strlen(BOARD_ID) < 8 ? strlen(BOARD_ID) : 8);
    p[12] = reset_cause;
    pb_put_u32(p + 13, now_us());
    pb_put_u16(p + 17, streaming ? rate_hz : 0);
    p[19] = flags();
    send(PB_INFO, p, sizeof p);
}

static void send_ack(const pb_frame_t *f, uint8_t result) {
    uint8_t p[4];
    p[0] = f->type;
    pb_put_u16(p + 1, f->seq);
    p[3] = result;
    send(PB_ACK, p, sizeof p);
}

static void send_status(uint32_t t) {
    uint8_t p[17];
    pb_put_u32(p, t);
    pb_put_u16(p + 4, rx.ok);
    pb_put_u16(p + 6, rx.crc_errors);
    pb_put_u16(p + 8, rx.framing_errors);
    cli();
    pb_put_u16(p + 10, tx_dropped);
    pb_put_u16(p + 12, adc_overruns);
    pb_put_u16(p + 14, uart_errors);
    sei();
    p[16] = flags();
    send(PB_STATUS, p, sizeof p);
}

static void publish_sample(void);

/* START and STOP end the running sampling first; a sample it had finished converting is sent
 * (with that run's counter) before the ACK, one under way is abandoned. */
static void end_run(void) {
    sampling_abort();
    if (ready) publish_sample();
}

static void handle(const pb_frame_t *f, uint32_t rx_us) {
    const uint8_t *p = f->payload;
    switch (f->type) {
    case PB_HELLO:
        send_info();
        break;
    case PB_START: {
        uint16_t r = pb_get_u16(p);
        if (r < 1 || r > MAX_RATE_HZ) {
            send_ack(f, PB_BAD_VALUE);
            break;
        }
        end_run();
        rate_hz = r;
        sample_counter = 0;
        breaker_restart(&breaker);
        sampling_start(r);
        send_ack(f, PB_OK);
        break;
    }
    case PB_STOP:
        end_run();
        send_ack(f, PB_OK);
        break;
    case PB_LED_CONFIG: {
        uint8_t mode = p[0];
        uint32_t on = pb_get_u32(p + 1), off = pb_get_u32(p + 5), ext = pb_get_u32(p + 9);
        uint16_t seed = pb_get_u16(p + 13);
        if (mode > 2 || (mode && (on < LED_MIN_US || on > LED_MAX_US || off < LED_MIN_US ||
                                  off > LED_MAX_US || ext > LED_MAX_US || (mode == 2 && seed == 0)))) {
            send_ack(f, PB_BAD_VALUE);
            break;
        }
        led_configure(mode, on, off, ext, seed);
        send_ack(f, PB_OK);
        break;
    }
    case PB_TIME_REQ: {
        uint8_t r[12];
        memcpy(r, p, 4);
        pb_put_u32(r + 4, rx_us);
        pb_put_u32(r + 8, now_us());
        send(PB_TIME_RESP, r, sizeof r);
        break;
    }
    default:
        send_ack(f, pb_payload_len(f->type) == -2 ? PB_UNKNOWN_TYPE : PB_BAD_VALUE);
        break;
    }
}

static void publish_sample(void) {
    uint16_t v[3];
    uint32_t t;
    cli();
    for (uint8_t i = 0; i < 3; i++) v[i] = ready_result[i];
    t = ready_stamp;
    ready = 0;
    sei();
    uint8_t breaker_on = breaker_update(&breaker, v[2]);
    uint8_t p[15];
    pb_put_u32(p, sample_counter++);
    pb_put_u32(p + 4, t);
    pb_put_u16(p + 8, v[0]);
    pb_put_u16(p + 10, v[1]);
    pb_put_u16(p + 12, v[2]);
    p[14] = breaker_on;
    send(PB_SAMPLE, p, sizeof p);
}

int main(void) {
    reset_cause = MCUSR;
    MCUSR = 0;
    LED_DDR |= (1 << LED_BIT);
    LED_PORT &= (uint8_t)~(1 << LED_BIT);
    TIMSK1 = (1 << TOIE1); /* Timer1 runs since clock_start */
    DIDR0 = 0x07;
    ADCSRA = (1 << ADEN) | (1 << ADIE) | ADC_PRESCALER_BITS_SLOW;
    uart_init();
    pb_rx_init(&rx);
    sei();
    send_log(1, "boot");

    uint32_t next_status = now_us() + STATUS_PERIOD_US;
    pb_frame_t f;
    for (;;) {
        while (rx_tail != rx_head) {
            uint8_t b = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1) % RX_SIZE);
            uint32_t rx_us = 0;
            if (b == 0) {
                cli();
                rx_us = rx_delim_us[rx_delim_tail & 3];
                rx_delim_tail++;
                sei();
            }
            uint16_t version_errors = rx.version_errors;
            if (pb_rx_feed(&rx, b, &f)) handle(&f, rx_us);
            else if (rx.version_errors != version_errors && f.type == PB_HELLO)
                send_info(); /* a HELLO in another version: answer in ours, so the host can tell */
        }
        if (ready) publish_sample();
        while (edge_tail != edge_head) {
            uint8_t p[9];
            cli();
            uint32_t t = edge_q[edge_tail].us;
            uint8_t on = edge_q[edge_tail].on;
            edge_tail = (uint8_t)((edge_tail + 1) & 7);
            sei();
            pb_put_u32(p, edge_counter++);
            pb_put_u32(p + 4, t);
            p[8] = on;
            send(PB_LED_EDGE, p, sizeof p);
        }
        uint32_t t = now_us();
        if ((int32_t)(t - next_status) >= 0) {
            send_status(next_status);
            next_status += STATUS_PERIOD_US;
        }
    }
}
