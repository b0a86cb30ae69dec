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

/* ADC scale: 16 x 10 bit summed and shifted right by 2, so ADC_COUNTS_FULL_SCALE counts at
 * ADC_VREF_MV. The host's RewardCalibration (drivers/board_calibration.py) converts counts to
 * volts with the same two numbers. */
#define ADC_VREF_MV 5000UL
#define ADC_COUNTS_FULL_SCALE 4092UL

/* Breaker: Schmitt-trigger thresholds [mV] and debounce in samples. The firmware compares
 * counts * ADC_VREF_MV with threshold * ADC_COUNTS_FULL_SCALE in integers, so a reading is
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
