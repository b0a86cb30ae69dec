/* Sensor-board firmware configuration (ATmega328P @ 16 MHz, Arduino Uno/Nano pinout). */
#ifndef CONFIG_H
#define CONFIG_H

#define FW_MAJOR 1
#define FW_MINOR 0
#define FW_PATCH 0
#define BOARD_ID "PBSB0001"

/* 250000 baud is exact at 16 MHz with U2X (UBRR = 7); 115200 is 117,647 baud there (+2.1 %),
 * which is most of an 8N1 receiver's margin. main.c refuses to build a rate more than 0.5 % off. */
#define UART_BAUD 250000UL

/* ADC channels: A0 flex, A1 potentiometer, A2 breaker voltage. */
#define ADC_CH_FLEX 0
#define ADC_CH_POT 1
#define ADC_CH_BREAKER 2
#define ADC_OVERSAMPLE 16 /* 16 x 10 bit -> 12 bit */

/* ADC clock. One sample is 3 channels x (1 discarded + 16) conversions of 13 ADC clocks, each
 * started from the ADC interrupt (about 13.5 clocks apart). At 125 kHz (prescaler 128, inside
 * the datasheet's 50-200 kHz for full 10-bit resolution) that is about 108 us per conversion,
 * 5.5 ms per sample: longer than a 200 Hz period. Above ADC_SLOW_MAX_RATE_HZ the firmware runs
 * the ADC at 250 kHz (prescaler 64, about 54 us per conversion, 2.8 ms per sample) so that every
 * instant up to MAX_RATE_HZ is converted; at and below it the in-spec 125 kHz clock. */
#define ADC_SLOW_MAX_RATE_HZ 150
#define ADC_PRESCALER_BITS_SLOW ((1 << ADPS2) | (1 << ADPS1) | (1 << ADPS0)) /* /128: 125 kHz */
#define ADC_PRESCALER_BITS_FAST ((1 << ADPS2) | (1 << ADPS1))                /* /64: 250 kHz */

/* ADC scale. The datasheet's transfer is ADC = Vin * 1024 / Vref (an ideal code k is centred on
 * k * Vref / 1024, the top code 1023 covers the last 1.5 LSB); 16 codes summed and shifted right
 * by 2 give ADC_COUNTS_PER_VREF counts per Vref, so Vin = counts * ADC_VREF_MV / 4096 and the
 * largest reading is (16 * 1023 + 2) >> 2 = 4092 (4.995 V). The host's RewardCalibration
 * (drivers/board_calibration.py) converts counts to volts with the same two numbers. */
#define ADC_VREF_MV 5000UL
#define ADC_COUNTS_PER_VREF 4096UL

/* Breaker: Schmitt-trigger thresholds [mV] and debounce in samples. The firmware compares
 * counts * ADC_VREF_MV with threshold * ADC_COUNTS_PER_VREF in integers, so a reading is
 * beyond a threshold exactly when the host's counts * vref / full scale [V] is: the host's
 * BreakerState and this firmware's flag follow the same rule on the same counts
 * (tests/firmware/test_breaker_rule.py checks every count). */
#define BREAKER_ON_MV 3000UL
#define BREAKER_OFF_MV 2000UL
#define BREAKER_DEBOUNCE 3

#define DEFAULT_RATE_HZ 100
#define MAX_RATE_HZ 200
#define LED_MIN_US 1000UL
#define LED_MAX_US 10000000UL
#define START_DELAY_US 2000UL
#define STATUS_PERIOD_US 1000000UL

/* LED on PB1 = Arduino D9 (timed by Timer1 compare A). */
#define LED_DDR DDRB
#define LED_PORT PORTB
#define LED_BIT PB1
#define LED_PIN_REG PINB

#endif
