/* Sensor-board firmware configuration (ATmega328P @ 16 MHz, Arduino Uno/Nano pinout). */
#ifndef CONFIG_H
#define CONFIG_H

#define FW_MAJOR 1
#define FW_MINOR 0
#define FW_PATCH 0
#define BOARD_ID "PBSB0001"

#define UART_BAUD 115200UL

/* ADC channels: A0 flex, A1 potentiometer, A2 breaker voltage. */
#define ADC_CH_FLEX 0
#define ADC_CH_POT 1
#define ADC_CH_BREAKER 2
#define ADC_OVERSAMPLE 16 /* 16 x 10 bit -> 12 bit */

/* Breaker: raw 12-bit thresholds (Vref 5 V) and debounce in samples. */
#define BREAKER_ON_RAW 2458  /* 3.0 V */
#define BREAKER_OFF_RAW 1638 /* 2.0 V */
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
