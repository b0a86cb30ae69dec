# Sensor-board firmware (ATmega328P), host build of the protocol code, simavr harness.
#   make            firmware ELF + HEX (avr-gcc), sizes
#   make firmware-v2  the same firmware speaking protocol version 2 (host mismatch test)
#   make host-test  build and run the C protocol unit test (gcc)
#   make host       host tools (build/host/pbframe, build/host/breaker_rule)
#   make host-lib   the protocol code as a shared library (build/host/libpbproto.so, ctypes)
#   make simavr     simavr harness (build/simavr/pbsim; needs libsimavr-dev)
#   make all-host   host + host-test + simavr
#   make clean
MCU ?= atmega328p
F_CPU ?= 16000000UL
BUILD ?= build
AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
CC ?= gcc
HOST_CFLAGS ?= -std=c99 -O2 -g -Wall -Wextra -Werror
AVR_CFLAGS = -std=gnu99 -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -g -Wall -Wextra -Werror \
             -ffunction-sections -fdata-sections -Iprotocol -I/usr/include/simavr/avr
AVR_LDFLAGS = -mmcu=$(MCU) -Wl,--gc-sections -Wl,--undefined=_mmcu  # keep simavr's .mmcu section

FW_SRC = src/main.c protocol/pbproto.c
FW_ELF = $(BUILD)/avr/sensor_board.elf

.PHONY: firmware firmware-v2 host-lib host host-test simavr all-host clean size
firmware: $(FW_ELF) $(BUILD)/avr/sensor_board.hex size

$(FW_ELF): $(FW_SRC) src/config.h src/breaker.h protocol/pbproto.h | $(BUILD)/avr
	$(AVR_CC) $(AVR_CFLAGS) $(FW_SRC) $(AVR_LDFLAGS) -o $@

# The same firmware speaking protocol version 2: only for the host's version-mismatch test.
firmware-v2: $(BUILD)/avr/sensor_board_v2.elf
$(BUILD)/avr/sensor_board_v2.elf: $(FW_SRC) src/config.h src/breaker.h protocol/pbproto.h | $(BUILD)/avr
	$(AVR_CC) $(AVR_CFLAGS) -DPB_PROTOCOL_VERSION=2u $(FW_SRC) $(AVR_LDFLAGS) -o $@

$(BUILD)/avr/sensor_board.hex: $(FW_ELF)
	$(AVR_OBJCOPY) -O ihex -R .eeprom -R .mmcu $< $@

size: $(FW_ELF)
	$(AVR_SIZE) --format=avr --mcu=$(MCU) $< 2>/dev/null || $(AVR_SIZE) $<

host: $(BUILD)/host/pbframe $(BUILD)/host/breaker_rule
# The protocol code as a shared library, for the sim rig's wire-level board mock (ctypes).
host-lib: $(BUILD)/host/libpbproto.so
$(BUILD)/host/libpbproto.so: protocol/pbproto.c protocol/pbproto.h | $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -fPIC -shared -Iprotocol protocol/pbproto.c -o $@
$(BUILD)/host/pbframe: host/pbframe.c protocol/pbproto.c protocol/pbproto.h | $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -Iprotocol host/pbframe.c protocol/pbproto.c -o $@

# The firmware's breaker rule compiled for the host (tests/firmware/test_breaker_rule.py).
$(BUILD)/host/breaker_rule: host/breaker_rule.c src/breaker.h src/config.h | $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -Isrc host/breaker_rule.c -o $@

$(BUILD)/host/test_protocol: host/test_protocol.c protocol/pbproto.c protocol/pbproto.h | $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -fsanitize=address,undefined -Iprotocol host/test_protocol.c protocol/pbproto.c -o $@

host-test: $(BUILD)/host/test_protocol host
	$(BUILD)/host/test_protocol

simavr: $(BUILD)/simavr/pbsim
$(BUILD)/simavr/pbsim: simavr/pbsim.c src/config.h | $(BUILD)/simavr
	$(CC) -std=gnu99 -O2 -g -Wall -Wextra -Isrc -I/usr/include/simavr simavr/pbsim.c -o $@ -lsimavr -lsimavrparts -lutil -lm

all-host: host host-test simavr

$(BUILD)/avr $(BUILD)/host $(BUILD)/simavr:
	mkdir -p $@

clean:
	rm -rf $(BUILD)
