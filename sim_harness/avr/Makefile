# sim_harness/avr: the simavr target and the firmware emulator's motor/stepping library.
#   build/zumo_sim          runs firmware_zumo/build/zumo.hex (or zumo_usb.hex, --transport usb) on a
#                           simulated ATmega32U4
#   build/libzumo_emu.so    motor model + tick stepping around the host-built firmware core
#   build/testfw.hex        a tiny firmware that exercises the harness without the real one
CC ?= gcc
CFLAGS ?= -O2 -g
CFLAGS += -std=c11 -Wall -Wextra -Werror
SIMAVR_LIBS := -lsimavrparts -lsimavr -lutil -lpthread -lelf -lm
AVR_CC := avr-gcc
AVR_CFLAGS := -mmcu=atmega32u4 -DF_CPU=16000000UL -Os -std=gnu11 -Wall -Wextra -Werror
BUILD := build

.PHONY: all clean
all: $(BUILD)/zumo_sim $(BUILD)/libzumo_emu.so $(BUILD)/testfw.hex

$(BUILD):
	mkdir -p $@

ZUMO_SIM_SRC := zumo_sim.c motor_model.c usb_host.c tty_baud.c
$(BUILD)/zumo_sim: $(ZUMO_SIM_SRC) motor_model.h usb_host.h tty_baud.h | $(BUILD)
	$(CC) $(CFLAGS) -I/usr/include/simavr -o $@ $(ZUMO_SIM_SRC) $(SIMAVR_LIBS)

# -ffp-contract=off: world.c must round as numpy does (no fused multiply-add)
$(BUILD)/libzumo_emu.so: emu.c motor_model.c motor_model.h world.c world.h host_rx.c ../../firmware_zumo/core/udssc_proto.h | $(BUILD)
	$(CC) $(CFLAGS) -ffp-contract=off -fPIC -shared -o $@ emu.c motor_model.c world.c host_rx.c -lm

$(BUILD)/testfw.elf: testfw/testfw.c | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -o $@ $<

$(BUILD)/testfw.hex: $(BUILD)/testfw.elf
	avr-objcopy -O ihex -R .eeprom $< $@

clean:
	rm -rf $(BUILD)
