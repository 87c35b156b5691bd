# The PWM bridge firmware: both boards, the host unit tests and the simavr harness.
#   make                    both boards (build/bridge_mega.hex, build/bridge_uno.hex) and their sizes
#   make test               the core's unit tests on this machine
#   make sim                the simavr harness (build/simboard) the pytest simavr tests run
#   make cycles             the core's cost in AVR cycles on both chips (test/cycles.c in simavr)
#   make flash-mega PORT=/dev/ttyACM0    make flash-uno PORT=/dev/ttyUSB0    (avrdude)
#   make flash-show-mega PORT=... SHOW=show.hex    (a standalone show beside the firmware)
# Everything lands in $(BUILD) (default build/; the tests pass their own).

BUILD ?= build
F_CPU := 16000000UL
WARN := -std=c99 -Wall -Wextra -Werror
AVR_CFLAGS := $(WARN) -Os -DF_CPU=$(F_CPU) -ffunction-sections -fdata-sections -Icore -Iavr
AVR_LDFLAGS := -Wl,--gc-sections
CORE := core/dxl.c core/servo.c core/bridge.c core/frames.c core/show.c
CORE_H := $(wildcard core/*.h) avr/board.h
MEGA_SRC := $(CORE) avr/common.c avr/main.c avr/pwm_m2560.c
UNO_SRC := $(CORE) avr/common.c avr/main.c avr/pwm_m328p.c avr/twi.c
PORT ?= /dev/ttyACM0

.PHONY: all mega uno sizes test sim cycles flash-mega flash-uno flash-show-mega flash-show-uno clean

all: mega uno sizes

mega: $(BUILD)/bridge_mega.hex
uno: $(BUILD)/bridge_uno.hex

# FRAMES_MAX: frames in the timed-frame buffer (core/frames.h), 8 + 2 bytes a channel each
MEGA_DEFS := -mmcu=atmega2560 -DBRIDGE_MAX_CHANNELS=12 -DDXL_RX_MAX=256 -DFRAMES_MAX=16
# (the ATmega328P's 2 KB: 2 frames, and READs of up to 80 bytes (the driver's widest is 77), leave the
# stack 88 bytes it never reached in the tests, an EEPROM write's path included; 3 frames left 43)
UNO_DEFS := -mmcu=atmega328p -DBRIDGE_MAX_CHANNELS=18 -DDXL_RX_MAX=104 -DRX_SIZE=128 -DFRAMES_MAX=2 -DREPLY_MAX=80

$(BUILD)/bridge_mega.elf: $(MEGA_SRC) $(CORE_H) | $(BUILD)
	avr-gcc $(MEGA_DEFS) $(AVR_CFLAGS) $(MEGA_SRC) $(AVR_LDFLAGS) -o $@

$(BUILD)/bridge_uno.elf: $(UNO_SRC) $(CORE_H) avr/twi.h | $(BUILD)
	avr-gcc $(UNO_DEFS) $(AVR_CFLAGS) $(UNO_SRC) $(AVR_LDFLAGS) -o $@

# The core timed on each chip (the Mega's 12 channels, the Uno's 18), run in simavr's own runner
cycles: $(BUILD)/cycles_mega.elf $(BUILD)/cycles_uno.elf
	@for b in mega:atmega2560 uno:atmega328p; do \
	  echo "$${b%%:*}:"; timeout 60 simavr -m $${b#*:} -f 16000000 $(BUILD)/cycles_$${b%%:*}.elf 2>&1 | \
	    sed 's/\x1b\[[0-9;]*m//g' | grep -a -o '[a-z0-9_]*=[0-9]*'; \
	done

$(BUILD)/cycles_mega.elf: $(CORE) $(CORE_H) test/cycles.c | $(BUILD)
	avr-gcc $(MEGA_DEFS) $(AVR_CFLAGS) $(CORE) test/cycles.c $(AVR_LDFLAGS) -o $@

$(BUILD)/cycles_uno.elf: $(CORE) $(CORE_H) test/cycles.c | $(BUILD)
	avr-gcc $(UNO_DEFS) $(AVR_CFLAGS) $(CORE) test/cycles.c $(AVR_LDFLAGS) -o $@

%.hex: %.elf
	avr-objcopy -O ihex -R .eeprom $< $@

# Flash and RAM use (RAM: .data + .bss, what is left is the stack's)
sizes: $(BUILD)/bridge_mega.elf $(BUILD)/bridge_uno.elf
	@for b in mega:atmega2560:262144:8192:131072 uno:atmega328p:32768:2048:18432; do \
	  name=$${b%%:*}; rest=$${b#*:}; mcu=$${rest%%:*}; rest=$${rest#*:}; flash=$${rest%%:*}; rest=$${rest#*:}; \
	  ram=$${rest%%:*}; show=$${rest#*:}; \
	  avr-size -A $(BUILD)/bridge_$$name.elf | awk -v n=$$name -v m=$$mcu -v f=$$flash -v r=$$ram -v s=$$show \
	    '$$1==".text"||$$1==".data"{fl+=$$2} $$1==".data"||$$1==".bss"{ra+=$$2} \
	     END{printf "bridge_%s (%s): flash %d bytes (%.1f%% of %d), RAM %d bytes (%.1f%% of %d)\n", n, m, fl, 100*fl/f, f, ra, 100*ra/r, r; \
	         if (fl > s) {printf "bridge_%s: the firmware reaches past the show area at %d (avr/common.c)\n", n, s; exit 1}}' || exit 1; \
	done

test: $(BUILD)/test_core
	$(BUILD)/test_core

$(BUILD)/test_core: $(CORE) $(CORE_H) test/test_core.c | $(BUILD)
	cc $(WARN) -O1 -Icore $(CORE) test/test_core.c -o $@

sim: $(BUILD)/simboard

$(BUILD)/simboard: sim/harness.c sim/pca9685.c sim/pca9685.h | $(BUILD)
	cc $(WARN) -D_DEFAULT_SOURCE -O2 -I/usr/include/simavr sim/harness.c sim/pca9685.c \
	  -o $@ -lsimavr -lutil

flash-mega: $(BUILD)/bridge_mega.hex
	avrdude -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

flash-uno: $(BUILD)/bridge_uno.hex
	avrdude -p atmega328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

# A standalone show (`animaface bake SHOW --out FILE.hex --board mega|uno`) beside the firmware: -D
# keeps the firmware (and flashing the firmware again keeps the show)
flash-show-mega:
	@test -n "$(SHOW)" || { echo "give SHOW=FILE.hex (animaface bake SHOW --out FILE.hex --board mega)"; exit 2; }
	avrdude -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$(SHOW):i

flash-show-uno:
	@test -n "$(SHOW)" || { echo "give SHOW=FILE.hex (animaface bake SHOW --out FILE.hex --board uno)"; exit 2; }
	avrdude -p atmega328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$(SHOW):i

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)
