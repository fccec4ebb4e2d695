# udssc Zumo 32U4 firmware.
#   make            build/zumo.elf + build/zumo.hex (avr-gcc, -Os -Wall -Wextra -Werror)
#   make size       flash / RAM use, checked against the budgets (8 KiB flash, 1 KiB data+bss)
#   make host       build/host/libzumo_core.so (core for the ctypes emulator, no sanitizers)
#                   + build/host/test_core (C unit tests, -fsanitize=address,undefined)
#   make host-test  run the sanitized C unit tests
#   make flash PORT=/dev/ttyACM0 [BOOT_PORT=...]   1200-baud touch, then avrdude (avr109)
SHELL := /bin/bash
.DEFAULT_GOAL := all

MCU := atmega32u4
F_CPU := 16000000UL
BUILD := build
HOST_BUILD := $(BUILD)/host
TEST_DIR ?= ../tests/firmware/c

# build id = short git hash (stable for a commit; no dates in the image), 0 outside git
BUILD_HASH := $(shell git rev-parse --short=8 HEAD 2>/dev/null)
BUILD_ID := $(if $(BUILD_HASH),0x$(BUILD_HASH),0)

CORE_SRC := $(wildcard core/*.c)
AVR_SRC := $(CORE_SRC) $(wildcard hal/*.c) app/main.c
TEST_SRC := $(wildcard $(TEST_DIR)/*.c)

AVR_CC := avr-gcc
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DUDSSC_BUILD_ID=$(BUILD_ID) -Os -std=gnu11 \
	-Wall -Wextra -Werror -ffunction-sections -fdata-sections -Icore -Ihal -MMD -MP
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

HOST_CC ?= gcc
HOST_CFLAGS := -std=gnu11 -Wall -Wextra -Werror -Icore -g
SAN := -fsanitize=address,undefined -fno-sanitize-recover=all

FLASH_BUDGET := 8192
RAM_BUDGET := 1024

PORT ?= /dev/ttyACM0
BOOT_PORT ?= $(PORT)

AVR_OBJ := $(patsubst %.c,$(BUILD)/avr/%.o,$(AVR_SRC))

.PHONY: all size host host-test flash clean

all: $(BUILD)/zumo.elf $(BUILD)/zumo.hex

$(BUILD)/avr/%.o: %.c
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@

# the build id is baked into main.o: rebuild it when HEAD moves
$(BUILD)/avr/app/main.o: $(BUILD)/build_id
$(BUILD)/build_id: FORCE
	@mkdir -p $(BUILD)
	@echo $(BUILD_ID) | cmp -s - $@ || echo $(BUILD_ID) > $@
FORCE:

$(BUILD)/zumo.elf: $(AVR_OBJ)
	$(AVR_CC) $(AVR_LDFLAGS) $^ -o $@

$(BUILD)/zumo.hex: $(BUILD)/zumo.elf
	avr-objcopy -O ihex -R .eeprom $< $@

size: $(BUILD)/zumo.elf
	@avr-size -A $< | awk -v fb=$(FLASH_BUDGET) -v rb=$(RAM_BUDGET) \
	  '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} \
	   END{printf "flash: %d bytes (.text %d + .data %d) of %d budget\n", t+d, t, d, fb; \
	       printf "RAM:   %d bytes static (.data %d + .bss %d + .noinit %d) of %d budget\n", d+b+n, d, b, n, rb; \
	       if (t+d > fb || d+b+n > rb) {print "OVER BUDGET"; exit 1}}'

host: $(HOST_BUILD)/libzumo_core.so $(HOST_BUILD)/test_core

$(HOST_BUILD)/libzumo_core.so: $(CORE_SRC) $(wildcard core/*.h)
	@mkdir -p $(dir $@)
	$(HOST_CC) $(HOST_CFLAGS) -O2 -fPIC -shared $(CORE_SRC) -o $@

$(HOST_BUILD)/test_core: $(CORE_SRC) $(TEST_SRC) $(wildcard core/*.h) $(wildcard $(TEST_DIR)/*.h)
	@mkdir -p $(dir $@)
	$(HOST_CC) $(HOST_CFLAGS) -O1 $(SAN) -I$(TEST_DIR) $(CORE_SRC) $(TEST_SRC) -o $@ -lm

host-test: $(HOST_BUILD)/test_core
	$(HOST_BUILD)/test_core

# 1200-baud touch: opening the CDC port at 1200 baud and closing it (DTR drops) makes the
# running firmware reset into Caterina; then wait for the bootloader's port and flash.
flash: $(BUILD)/zumo.hex
	stty -F $(PORT) 1200 hupcl
	@if [ "$(BOOT_PORT)" = "$(PORT)" ]; then \
	  for i in $$(seq 20); do [ -e $(PORT) ] || break; sleep 0.1; done; fi
	@for i in $$(seq 80); do [ -e $(BOOT_PORT) ] && break; sleep 0.1; done; \
	  [ -e $(BOOT_PORT) ] || { echo "bootloader port $(BOOT_PORT) did not appear"; exit 1; }
	avrdude -c avr109 -p m32u4 -P $(BOOT_PORT) -b 57600 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)

-include $(AVR_OBJ:.o=.d)
