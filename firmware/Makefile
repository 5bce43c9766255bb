# Relief LED controller: firmware image, simavr harness, host unit tests.
#   make            build everything and run the host tests
#   make firmware   build/led_controller.elf + .hex (avr-gcc)
#   make sim        build/relief-ledsim (libsimavr harness)
#   make check      build and run the host unit tests of the protocol parser
# Needs Debian packages: gcc-avr avr-libc (firmware), simavr libsimavr-dev
# libsimavrparts1 libelf-dev (sim), g++ (tests); `make deps` installs them.

BUILD   := build
MCU     ?= atmega328p
F_CPU   ?= 16000000UL
SERIAL  ?= RLC-0001
AVRCC   ?= avr-gcc
OBJCOPY ?= avr-objcopy
CC      ?= gcc
CXX     ?= g++
SIMAVR_INC ?= /usr/include/simavr

FW_SRC  := led_controller/main.c led_controller/protocol.c
FW_HDR  := led_controller/protocol.h
AVRFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DRELIEF_SERIAL='"$(SERIAL)"' -Os -std=gnu99 \
            -Wall -Wextra -Werror -ffunction-sections -fdata-sections -Wl,--gc-sections

.PHONY: all firmware sim check deps clean
all: firmware sim check

firmware: $(BUILD)/led_controller.hex
sim: $(BUILD)/relief-ledsim

$(BUILD):
	mkdir -p $@

$(BUILD)/led_controller.elf: $(FW_SRC) $(FW_HDR) Makefile | $(BUILD)
	$(AVRCC) $(AVRFLAGS) -o $@ $(FW_SRC)

$(BUILD)/led_controller.hex: $(BUILD)/led_controller.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

$(BUILD)/relief-ledsim: sim/relief_sim.c Makefile | $(BUILD)
	$(CC) -O2 -Wall -Wextra -Werror -I$(SIMAVR_INC) -I$(SIMAVR_INC)/parts -o $@ $< \
	    -lsimavr -lsimavrparts -lelf -lpthread -lutil

$(BUILD)/protocol_host.o: led_controller/protocol.c $(FW_HDR) | $(BUILD)
	$(CC) -std=c99 -O1 -g -Wall -Wextra -Werror -c -o $@ $<

$(BUILD)/test_protocol: tests/test_protocol.cpp $(BUILD)/protocol_host.o $(FW_HDR) | $(BUILD)
	$(CXX) -std=c++17 -O1 -g -Wall -Wextra -Werror -Iled_controller -o $@ $< $(BUILD)/protocol_host.o

check: $(BUILD)/test_protocol
	./$(BUILD)/test_protocol

deps:
	apt-get install -y --no-install-recommends gcc-avr avr-libc simavr libsimavr-dev libsimavrparts1 libelf-dev g++ make

clean:
	rm -rf $(BUILD)
