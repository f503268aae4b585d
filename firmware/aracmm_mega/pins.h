// aracmm_mega: the pin map (Arduino Mega 2560). The only file to edit for different wiring.
//
// The step and direction pins of the six joints must each sit on ONE port, bit j = joint j
// (J1 = bit 0), because the step interrupt writes all six pulses with one port write. The
// limit inputs likewise share one port. The probe must be on an external-interrupt pin.
// docs/firmware.md has the same map as a wiring table.
#ifndef ARACMM_PINS_H
#define ARACMM_PINS_H

#include <avr/io.h>

// Step pulses: PORTA bits 0..5 = Arduino D22 (J1) .. D27 (J6). Active high.
#define STEP_PORT PORTA
#define STEP_DDR DDRA
#define STEP_MASK 0x3F

// Direction: PORTC bits 0..5 = D37 (J1), D36 (J2), D35 (J3), D34 (J4), D33 (J5), D32 (J6).
// High = positive step direction (unless the joint's INVERT_DIR flag is set).
#define DIR_PORT PORTC
#define DIR_DDR DDRC
#define DIR_MASK 0x3F

// Driver enable (all six drivers share it, through a buffer: docs/firmware.md): D38 = PD7.
// Polarity is a build setting, ENABLE_ACTIVE_HIGH (0: low = enabled, as DM542/TB6600 ENA- and
// A4988 /EN expect; build with -DENABLE_ACTIVE_HIGH=1 for drivers enabled by a high level). The
// pin is driven to the disabled level by the first instructions of the firmware (.init0), and
// CONFIG's ENABLE_ACTIVE_HIGH flag must match the build (else BAD_ARGUMENT).
#define ENABLE_PORT PORTD
#define ENABLE_DDR DDRD
#define ENABLE_BIT 7
#ifndef ENABLE_ACTIVE_HIGH
#define ENABLE_ACTIVE_HIGH 0
#endif

// Limit switches: PINL bits 0..5 = D49 (J1), D48 (J2), D47 (J3), D46 (J4), D45 (J5), D44 (J6).
// Internal pull-ups on; polarity per joint (LIMIT_ACTIVE_LOW flag; AR3 default active high).
#define LIMIT_PIN PINL
#define LIMIT_PORT PORTL
#define LIMIT_DDR DDRL
#define LIMIT_MASK 0x3F

// Touch probe: D2 = PE4 = INT4 (external interrupt). Internal pull-up on; polarity per the
// global PROBE_ACTIVE_LOW flag (AR3 default: normally-closed probe, active = high = open).
#define PROBE_PIN PINE
#define PROBE_PORT PORTE
#define PROBE_DDR DDRE
#define PROBE_BIT 4
#define PROBE_INT 4

// E-stop input: D39 = PG2. Internal pull-up on; monitored if ESTOP_PRESENT is configured (the
// host's default); polarity per ESTOP_ACTIVE_LOW (default active high: a normally-closed
// contact to GND, so a pressed button or a broken wire reads active).
#define ESTOP_PIN PING
#define ESTOP_PORT PORTG
#define ESTOP_DDR DDRG
#define ESTOP_BIT 2

// Diagnostic outputs (optional, leave unconnected): D13 = PB7 (the on-board LED) goes high
// when the probe latch happens and low on CLEAR; D12 = PB6 is high while the step interrupt
// runs (for measuring its cost with a scope or logic analyser, and in the simavr rig).
#define DIAG_PORT PORTB
#define DIAG_DDR DDRB
#define DIAG_LATCH_BIT 7
#define DIAG_ISR_BIT 6

#endif
