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

.PHONY: fwsize rig rxstall
# the receive-stall test build (tests/test_firmware_rx_overflow.py): build-rxstall/
rxstall:
	$(MAKE) OBJDIR=$(CURDIR)/build-rxstall FW_DEFS=-DRIG_RX_STALL

fwsize: $(TARGET_ELF)
	avr-size --format=avr --mcu=atmega2560 $(TARGET_ELF)

rig: $(TARGET_ELF)
	$(MAKE) -C rig
