# aracmm_mega firmware build with Debian's arduino-mk (apt-get install arduino-mk gcc-avr avr-libc
# arduino-core-avr). `make` builds build-mega/aracmm_mega.{elf,hex}; `make size` prints avr-size.
# `make upload MONITOR_PORT=/dev/ttyACM0` also works (arduino-mk's avrdude call), but prefer
# `aracmm firmware flash --port /dev/ttyACM0`.

ARDUINO_DIR ?= /usr/share/arduino
ARDMK_DIR ?= /usr/share/arduino
AVR_TOOLS_DIR ?= /usr

BOARD_TAG = mega
BOARD_SUB = atmega2560
# Debian's avr-gcc 5.4 with arduino-core-avr 1.8.7 needs these for the core's WString.cpp.
CXXFLAGS_STD = -std=gnu++11 -DDECIMAL_DIG=17

TARGET = aracmm_mega
OBJDIR = $(CURDIR)/build-mega
LOCAL_INO_SRCS = aracmm_mega/aracmm_mega.ino
LOCAL_CPP_SRCS = aracmm_mega/aracmm_fw.cpp
LOCAL_C_SRCS =
LOCAL_CC_SRCS =
LOCAL_PDE_SRCS =
LOCAL_AS_SRCS =
ARDUINO_LIBS =
# FW_DEFS: extra -D options (benchmarks/bench_firmware.py builds with -DMAX_STEP_RATE=65000u)
CPPFLAGS += -I$(CURDIR)/aracmm_mega $(FW_DEFS)

include $(ARDMK_DIR)/Arduino.mk

.PHONY: fwsize rig rxstall ide-build
# the receive-stall test build (tests/test_firmware_rx_overflow.py): build-rxstall/
rxstall:
	$(MAKE) OBJDIR=$(CURDIR)/build-rxstall FW_DEFS=-DRIG_RX_STALL

fwsize: $(TARGET_ELF)
	avr-size --format=avr --mcu=atmega2560 $(TARGET_ELF)

rig: $(TARGET_ELF)
	$(MAKE) -C rig

# The Arduino IDE's route (docs/firmware.md): the same sketch built by arduino-builder, the IDE's
# engine (apt-get install arduino-builder arduino-core-avr), for the board "Arduino Mega or Mega
# 2560" with its ATmega2560. `make ide-build` writes build-ide/aracmm_mega.ino.{elf,hex};
# IDE_BUILD=DIR builds into DIR instead (tests/test_firmware_ide.py). Hardware: arduino-core-avr's
# arduino:avr platform and arduino-builder's own platform.txt (its ctags recipe, which the IDE
# package `arduino` ships as hardware/platform.txt). Tools: the build uses none from there (the
# platform's compiler.path is /usr/bin/), but the option is mandatory. -DDECIMAL_DIG=17 goes
# where an IDE user puts it (compiler.cpp.extra_flags), for the core's WString.cpp (avr-gcc 5).
ARDUINO_BUILDER ?= arduino-builder
IDE_BUILD ?= $(CURDIR)/build-ide
IDE_FQBN = arduino:avr:mega:cpu=atmega2560
IDE_HARDWARE = -hardware $(ARDUINO_DIR)/hardware -hardware /usr/share/arduino-builder
IDE_TOOLS = -tools /usr/share/arduino-builder
IDE_PREFS = -prefs=compiler.cpp.extra_flags=-DDECIMAL_DIG=17

ide-build:
	mkdir -p $(IDE_BUILD)
	$(ARDUINO_BUILDER) -compile $(IDE_HARDWARE) $(IDE_TOOLS) -fqbn $(IDE_FQBN) \
		-build-path $(IDE_BUILD) $(IDE_PREFS) $(CURDIR)/aracmm_mega/aracmm_mega.ino
