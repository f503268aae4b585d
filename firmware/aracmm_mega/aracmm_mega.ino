// aracmm_mega: firmware for an AR3-style 6-DoF stepper arm with a touch probe, on an Arduino
// Mega 2560, speaking the aracmm link protocol v1 (docs/protocol.md).
//
// The code lives in aracmm_fw.cpp (plain C++, so the Arduino IDE's prototype generator does not
// touch it); the pin map is pins.h. The sketch does not use Serial: it owns USART0 (115200 8N1)
// with its own interrupt-driven rings so its receive interrupt can catch the STOP byte.
// Build: `make -C firmware` (Debian arduino-mk) or open this folder in the Arduino IDE
// (board "Arduino Mega or Mega 2560", processor ATmega2560). See docs/firmware.md.

#include "aracmm_fw.h"

void setup() { fw_setup(); }

void loop() { fw_loop(); }
