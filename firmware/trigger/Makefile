# The LFTRIG/1 trigger board firmware for an ATmega328p at 16 MHz (Debian: apt-get install gcc-avr avr-libc).
#   make                            trigger.elf and trigger.hex here (BUILD=DIR: in DIR)
#   make flash PORT=/dev/ttyUSB0    an Uno / Nano through its bootloader (avrdude)
#   make EXTRA=-DBATCH_MAX=1        one report line per pulse (what the link carries without batching)
MCU = atmega328p
F_CPU = 16000000
BUILD ?= .
CFLAGS = -Wall -Wextra -Werror -Os -std=gnu99 -DF_CPU=$(F_CPU)UL -mmcu=$(MCU) -ffunction-sections -fdata-sections
LDFLAGS = -Wl,--gc-sections
PORT ?= /dev/ttyUSB0

all: $(BUILD)/trigger.hex

$(BUILD)/trigger.elf: trigger.c Makefile
	avr-gcc $(CFLAGS) $(EXTRA) $(LDFLAGS) -o $@ trigger.c

$(BUILD)/trigger.hex: $(BUILD)/trigger.elf
	avr-objcopy -O ihex -R .eeprom $< $@

flash: $(BUILD)/trigger.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -f $(BUILD)/trigger.elf $(BUILD)/trigger.hex

.PHONY: all flash clean
