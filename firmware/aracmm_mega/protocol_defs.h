// aracmm link protocol v1: constants (docs/protocol.md; mirrors aracmm/link/protocol/, and
// tests/test_protocol_defs.py checks every value against it).
#ifndef ARACMM_PROTOCOL_DEFS_H
#define ARACMM_PROTOCOL_DEFS_H

#define PROTOCOL_VERSION 1
#define FW_MAJOR 1
#define FW_MINOR 0
#define FW_PATCH 0
#define N_JOINTS 6
#define QUEUE_SIZE 64  // power of two: slot = segment index & (QUEUE_SIZE - 1)
#define MAX_SEGMENTS_PER_FRAME 4
#define DEDUP_WINDOW 16
#define RX_RING 256  // advertised as rx_window
#define TX_RING 256
#define MAX_PAYLOAD 64
#ifndef MAX_STEP_RATE
#define MAX_STEP_RATE 20000u  // steps/s per joint with all six moving (advertised)
#endif
#define CONFIG_PART_SIZE 21
#define N_CONFIG_PARTS 7

#define B_FLAG 0x7E
#define B_ESC 0x7D
#define B_STOP 0x18

// message types
#define T_HELLO 0x01
#define T_PING 0x02
#define T_QUERY_STATUS 0x03
#define T_QUERY_POSITION 0x04
#define T_QUERY_PROBE 0x05
#define T_CONFIG 0x10
#define T_ENABLE 0x11
#define T_HOME 0x12
#define T_SET_POSITION 0x13
#define T_CLEAR 0x14
#define T_SEGMENTS 0x15
#define T_ACK 0x80
#define T_HELLO_REPLY 0x81
#define T_PONG 0x82
#define T_STATUS_REPLY 0x83
#define T_POSITION_REPLY 0x84
#define T_PROBE_REPLY 0x85
#define T_BOOT 0xC0
#define T_NAK 0xC1
#define T_PROGRESS 0xC2
#define T_PROBE 0xC3
#define T_ALARM 0xC4
#define T_HOMED 0xC5

// codes (section 12)
#define C_OK 0x00
#define C_BAD_CRC 0x01
#define C_BAD_FRAME 0x02
#define C_OUT_OF_ORDER 0x03
#define C_RX_OVERFLOW 0x04
#define C_UNKNOWN_COMMAND 0x10
#define C_BAD_LENGTH 0x11
#define C_BAD_ARGUMENT 0x12
#define C_NO_SESSION 0x13
#define C_PROTOCOL_MISMATCH 0x14
#define C_NOT_CONFIGURED 0x15
#define C_CONFIG_MISMATCH 0x16
#define C_MOTORS_DISABLED 0x17
#define C_NOT_HOMED 0x18
#define C_BAD_STATE 0x19
#define C_HALTED 0x1A
#define C_QUEUE_FULL 0x1B
#define C_SEGMENT_INDEX 0x1C
#define C_SOFT_LIMIT 0x1D
#define C_TOO_FAST 0x1E
#define C_CLEAR_REFUSED 0x1F
#define C_LIMIT_ACTIVE 0x20
#define C_STOPPED 0x40
#define C_PROBE_CONTACT 0x41
#define C_PROBE_ALREADY_TRIGGERED 0x42
#define C_PROBE_NO_CONTACT 0x43
#define C_PROBE_UNEXPECTED 0x44
#define C_LIMIT_HIT 0x45
#define C_ESTOP 0x46
#define C_HOMING_FAILED 0x47
#define C_QUEUE_UNDERRUN 0x48
#define C_WATCHDOG 0x49
#define C_DISABLED_WHILE_MOVING 0x4A
#define C_INTERNAL 0x4B

// states
#define S_IDLE 0
#define S_RUNNING 1
#define S_HOMING 2
#define S_HALTED 3

// status flags
#define F_SESSION 0x01
#define F_CONFIGURED 0x02
#define F_ENABLED 0x04
#define F_HOMED 0x08
#define F_PROBE 0x10
#define F_ESTOP 0x20
#define F_LIMIT 0x40

// segment flags
#define SEG_PROBE 0x01
#define SEG_CHAIN 0x02
#define SEG_RESERVED 0xFC

// joint / global configuration flags
#define JF_HOME_TO_MAX 0x01
#define JF_INVERT_DIR 0x02
#define JF_LIMIT_ACTIVE_LOW 0x04
#define JF_RESERVED 0xF8
#define GF_PROBE_ACTIVE_LOW 0x01
#define GF_ESTOP_PRESENT 0x02
#define GF_ESTOP_ACTIVE_LOW 0x04
#define GF_ENABLE_ACTIVE_HIGH 0x08
#define GF_RESERVED 0xF0

#endif
