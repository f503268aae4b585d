// aracmm_mega firmware: link protocol v1 (docs/protocol.md), segment queue, step generation,
// probe latch, homing, limits, E-stop. Ported from the Python reference aracmm/link/protocol/
// (Decoder, classify_seq, validate_segments, validate_config_part, bresenham_offsets).
//
// Interrupts (highest priority first):
//   INT4          probe edge (both edges): latches the six step counters and pauses the step
//                 timer; the contact is committed only if the input stays active for
//                 probe_confirm_us (TIMER1_COMPB), otherwise discarded and the motion resumes
//   TIMER2_COMPA  1 kHz: uptime, limit/E-stop/probe sampling and debouncing, watchdog
//   TIMER1_COMPA  step generation (Timer1 free-running at 2 MHz, output compare scheduling)
//   TIMER1_COMPB  the end of a probe confirmation window
//   USART0_RX     receive ring; the STOP byte 0x18 halts here and is never stored
//   USART0_UDRE   transmit ring
// (TIMER0_OVF of the Arduino core also runs; its millis() is not used.)
// The frame parser and every command run in the main loop.

#include <Arduino.h>
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <string.h>
#include <util/atomic.h>
#include <util/crc16.h>

#include "aracmm_fw.h"
#include "pins.h"
#include "protocol_defs.h"

#define QMASK (QUEUE_SIZE - 1)
#define TIMER_HZ 2000000UL        // Timer1: 16 MHz / 8
#define PULSE_COUNTS 6            // step pulse high time: >= 3 us (6 counts of 0.5 us)
#define START_LEAD_COUNTS 40      // first tick of a motion: 20 us after it is queued
#define HOME_TICK_HZ 20000U       // homing step generator: one DDA tick every 50 us
#define HOME_TICK_COUNTS (TIMER_HZ / HOME_TICK_HZ)
#define MIN_AHEAD_COUNTS 2        // a compare less than 1 us ahead is "late": re-armed 2 us out
#define LATE_REARM_COUNTS 4

// ------------------------------------------------------------------------------------------
// boot: the driver enable pin at its disabled level by the very first instructions (.init0,
// before the C runtime sets up anything), then MCUSR copied and the watchdog stopped (.init3).

extern "C" void fw_safe_pins(void) __attribute__((naked, used, section(".init0")));
extern "C" void fw_safe_pins(void) {
#if ENABLE_ACTIVE_HIGH
  asm volatile("cbi %0, %1" ::"I"(_SFR_IO_ADDR(ENABLE_PORT)), "I"(ENABLE_BIT));
#else
  asm volatile("sbi %0, %1" ::"I"(_SFR_IO_ADDR(ENABLE_PORT)), "I"(ENABLE_BIT));
#endif
  asm volatile("sbi %0, %1" ::"I"(_SFR_IO_ADDR(ENABLE_DDR)), "I"(ENABLE_BIT));
}

// The reset cause. The Mega's stk500v2 bootloader clears MCUSR (and jumps straight to the
// firmware after a watchdog reset), so the bits are reconstructed: MCUSR itself if it is not
// zero (no bootloader, or one that keeps it); else a watchdog reset if the firmware's own
// watchdog interrupt marked it just before the reset; else power-on if the .noinit magic is
// not there (RAM content is lost without power); else an external reset (DTR, the button).
#define NOINIT_MAGIC 0xA55Au
#define WDT_MARK 0x5Au
uint8_t mcusr_mirror __attribute__((section(".noinit")));
uint16_t noinit_magic __attribute__((section(".noinit")));
volatile uint8_t wdt_mark __attribute__((section(".noinit")));
extern "C" void fw_get_mcusr(void) __attribute__((naked, used, section(".init3")));
extern "C" void fw_get_mcusr(void) {
  mcusr_mirror = MCUSR;
  MCUSR = 0;
  wdt_disable();
}

static uint8_t reset_cause_get(void) {
  uint8_t c = mcusr_mirror & 0x1F;
  if (!c) {
    if (noinit_magic != NOINIT_MAGIC)
      c = _BV(PORF);
    else if (wdt_mark == WDT_MARK)
      c = _BV(WDRF);
    else
      c = _BV(EXTRF);
  }
  noinit_magic = NOINIT_MAGIC;
  wdt_mark = 0;
  return c;
}

// ------------------------------------------------------------------------------------------
// the segment queue: slot = segment index & QMASK; records are pre-computed when queued

struct Seg {
  uint16_t ad[N_JOINTS];  // |delta_j|
  uint16_t n;             // ticks: max |delta_j| (1 for a dwell)
  uint16_t r;             // (2 T) mod n
  uint32_t q;             // (2 T) div n: timer counts per tick
  uint8_t dirneg;         // bit j: joint j moves in the negative direction
  uint8_t movemask;       // bit j: joint j moves
  uint8_t dirlevel;       // direction pin levels for the moving joints
  uint8_t flags;          // PROBE, CHAIN
};  // 24 bytes: a slot's address is a shift

static Seg queue[QUEUE_SIZE];
static volatile uint16_t next_index;  // index the next queued segment must carry (main writes)
static volatile uint16_t done;        // segments retired = index of the active one (ISR writes)

// ------------------------------------------------------------------------------------------
// shared state

static volatile uint8_t state = S_IDLE;
// Absolute step counters, split so the step ISR only counts in 16 bits: the position of joint
// j is pos_base[j] + cnt[j]; cnt_neg bit j is the direction joint j steps in (set: -1 per
// step). The main loop folds a count into its base once it exceeds FOLD_AT (every ms; at the
// 65,000 steps/s bench cap a count needs 0.5 s to reach the 16-bit limit, and the hardware
// watchdog resets a main loop stuck that long), so a segment start never has to.
#define FOLD_AT 4096
static int32_t pos_base[N_JOINTS];
static int16_t cnt[N_JOINTS];
static uint8_t cnt_neg;
static int16_t latched_cnt[N_JOINTS];  // cnt and pos_base at a probe latch
static int32_t latched_base[N_JOINTS];
static int32_t planned[N_JOINTS];           // position at the end of the queue (main)
static int32_t stop_pos[N_JOINTS];          // position at the last non-probe halt
static volatile uint8_t referenced;         // joint mask

#define MODE_NONE 0
#define MODE_SEG 1
#define MODE_HOME 2
static volatile uint8_t mode = MODE_NONE;
static volatile uint8_t stepping;     // step timer interrupt running
static uint32_t wait_left;  // ISR and main with interrupts off
static uint16_t t_nom;      // nominal time of the next compare (the timeline; OCR1A may lag)   // timer counts still to wait before the next tick
static volatile uint8_t ran_empty;    // the queue ran empty after a segment without CHAIN
static volatile uint16_t late_ticks;  // diagnostics: ticks scheduled too late

// current segment (step ISR working set)
static uint16_t cur_ad[N_JOINTS];
static uint16_t cur_acc[N_JOINTS];
static uint16_t cur_n, cur_ticks, cur_r, cur_racc;
static uint32_t cur_q;
static volatile uint8_t cur_flags;
static volatile uint8_t cur_toward;  // the active segment's joints moving toward their switch

// halt request (ISRs and main), completed by the main loop (finish_halt)
static volatile uint8_t halt_flag, halt_req_code, halt_req_detail;
static volatile uint16_t halt_req_index;
static volatile uint8_t halt_req_seg;  // the halt stopped segment motion (steps may be lost)
static uint8_t refs_lost;              // joints whose reference the last halt cleared
static uint8_t halt_code, halt_detail;
static uint16_t halt_index;
static uint8_t event_pending;  // T_PROBE / T_ALARM event to send after the current reply

// probe confirmation (INT4 edge -> TIMER1_COMPB)
static volatile uint8_t probe_pend;       // an edge latched, waiting for the confirmation
static volatile uint8_t probe_pend_code;  // the code it commits
static volatile uint16_t probe_pend_index;
static volatile uint16_t probe_discards;  // edges discarded (glitches), saturating
static volatile uint16_t cfg_confirm_counts = 60;  // Timer1 counts (0.5 us); 0 = no filter

// decelerating stops (STOP byte, WATCHDOG): requested by an ISR, run by the main loop
static volatile uint8_t decel_req;         // code of a requested decelerating stop
static volatile uint8_t decel_on;          // a decelerating stop is running
static volatile uint16_t dscale = 256;     // step interval scale (Q8) while decelerating
static volatile uint32_t dextra;           // = (dscale - 256) / 256 x the segment's tick (counts)
static volatile uint16_t decel_ms;         // ms since the request (1 kHz ISR)
static uint16_t decel_t_ms;                // ramp length and stop time (main)
static uint16_t decel_stop_ms;
static uint16_t cfg_stop_ms = 100;         // ramp time from max_rate to 0; 0 = abrupt stops

// probe record
static uint8_t probe_result, probe_count;
static uint16_t probe_index;
static int32_t probe_steps[N_JOINTS];

// configuration (as received) and derived values
static uint8_t config[N_CONFIG_PARTS][CONFIG_PART_SIZE];
static uint8_t config_parts;  // mask of parts received since boot
static uint8_t configured;
static uint32_t config_hash;
static int32_t cfg_max_steps[N_JOINTS];
static int32_t cfg_home_steps[N_JOINTS];
static uint16_t cfg_max_rate[N_JOINTS], cfg_fast[N_JOINTS], cfg_slow[N_JOINTS];
static uint16_t cfg_backoff[N_JOINTS];
static uint32_t cfg_travel[N_JOINTS];
static uint8_t cfg_jflags[N_JOINTS];
static uint8_t cfg_dir_invert;    // mask of INVERT_DIR joints
static uint8_t cfg_limit_invert;  // mask of LIMIT_ACTIVE_LOW joints
static uint8_t cfg_home_max;      // mask of HOME_TO_MAX joints (switch at the positive end)
static volatile uint8_t cfg_gflags;
static volatile uint8_t cfg_debounce = 3;
static volatile uint16_t cfg_watchdog_ms;
static volatile uint8_t cfg_rearm_ms = 20;
static uint8_t enabled;

// 1 kHz sampling
static volatile uint32_t uptime_ms;
static volatile uint8_t ms_tick;      // set every ms for the main loop
static volatile uint8_t lim_db;       // debounced active limit inputs
static uint8_t lim_cnt[N_JOINTS];
static uint8_t lim_counting;  // joints whose lim_cnt is not 0
static int32_t lim_first_pos[N_JOINTS];
static volatile int32_t lim_conf_pos[N_JOINTS];  // position at the first confirming sample
static volatile uint8_t probe_quiet_ms;          // ms the probe input has been inactive
static uint8_t estop_cnt;
static volatile uint8_t estop_db;
static volatile uint32_t last_frame_ms;

// homing (step ISR part)
static volatile uint16_t hrate[N_JOINTS];  // steps/s, 0 = joint stopped
static uint16_t hacc[N_JOINTS];
static volatile uint32_t hleft[N_JOINTS];   // steps still allowed in this phase
static volatile uint32_t hmoved[N_JOINTS];  // steps issued in this phase
static volatile uint8_t harm;               // bit j: skip one tick (direction setup time)
static volatile uint8_t hstop_active;       // bit j: stop the joint when its switch confirms
static volatile uint8_t h1_pending;         // bit j: phase 1, switch to back-off on release

// homing (main part)
#define HP_DONE 0
#define HP_1A 1
#define HP_1B 2
#define HP_2 3
#define HP_3 4
#define HP_3W 5
#define HP_4 6
#define HP_5 7
static uint8_t hphase[N_JOINTS];
static uint8_t hwait[N_JOINTS];
static uint8_t home_stages[N_JOINTS];
static uint8_t home_stage;

// link
static uint8_t rx_buf[RX_RING];
static volatile uint16_t rx_head, rx_tail;  // free-running; index = value & 0xFF
static uint8_t tx_buf[TX_RING];
static volatile uint8_t tx_head, tx_tail;
static volatile uint8_t tx_used;
static volatile uint8_t rx_overflow_flag;   // bytes lost since the last NAK
static volatile uint16_t rx_overflows;      // saturating
static uint16_t crc_errors, frame_errors, duplicates;
static uint16_t rx_count;
static uint8_t session, expected, nak_sent, evseq;
static uint8_t res_code[DEDUP_WINDOW], res_detail[DEDUP_WINDOW];
static uint16_t boot_id;
static uint8_t reset_cause;
static uint32_t last_tx_ms;
static uint16_t last_sent_done;

// parser (section 3.4)
static uint8_t fb[MAX_PAYLOAD + 6];
static uint8_t fb_len;
static uint8_t f_open, f_any, f_esc, f_bad;

// reply payload
static uint8_t ob[40];

// ------------------------------------------------------------------------------------------
// small helpers

static inline uint16_t rd16(const uint8_t *p) { return (uint16_t)p[0] | ((uint16_t)p[1] << 8); }
static inline uint32_t rd32(const uint8_t *p) {
  return (uint32_t)rd16(p) | ((uint32_t)rd16(p + 2) << 16);
}
static inline void wr16(uint8_t *p, uint16_t v) {
  p[0] = (uint8_t)v;
  p[1] = (uint8_t)(v >> 8);
}
static inline void wr32(uint8_t *p, uint32_t v) {
  wr16(p, (uint16_t)v);
  wr16(p + 2, (uint16_t)(v >> 16));
}
static inline uint16_t sat_inc(uint16_t v) { return v == 0xFFFF ? v : (uint16_t)(v + 1); }

static inline __attribute__((always_inline)) uint8_t probe_active(void) {
  uint8_t lvl = (PROBE_PIN >> PROBE_BIT) & 1;
  return lvl ^ (cfg_gflags & GF_PROBE_ACTIVE_LOW ? 1 : 0);
}
static inline uint8_t estop_raw_active(void) {
  if (!(cfg_gflags & GF_ESTOP_PRESENT)) return 0;
  uint8_t lvl = (ESTOP_PIN >> ESTOP_BIT) & 1;
  return lvl ^ (cfg_gflags & GF_ESTOP_ACTIVE_LOW ? 1 : 0);
}
static uint32_t uptime(void) {
  uint32_t v;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { v = uptime_ms; }
  return v;
}
static uint16_t get_done(void) {
  uint16_t v;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { v = done; }
  return v;
}
static uint8_t queue_free(void) {
  uint16_t used;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { used = (uint16_t)(next_index - done); }
  return (uint8_t)(QUEUE_SIZE - used);
}
// position of joint j (interrupts off, or in an ISR)
static inline __attribute__((always_inline)) int32_t pos_get(uint8_t j) {
  return pos_base[j] + cnt[j];
}
// fold the count of joint j into its base (interrupts off, or in an ISR)
static inline __attribute__((always_inline)) void pos_fold(uint8_t j) {
  pos_base[j] = pos_get(j);
  cnt[j] = 0;
}
static void pos_set(uint8_t j, int32_t v) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    pos_base[j] = v;
    cnt[j] = 0;
  }
}
static void read_pos(int32_t *out) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    for (uint8_t j = 0; j < N_JOINTS; j++) out[j] = pos_get(j);
  }
}

static void drivers_set(uint8_t on) {
  uint8_t high = ENABLE_ACTIVE_HIGH ? on : !on;
  if (high)
    ENABLE_PORT |= _BV(ENABLE_BIT);
  else
    ENABLE_PORT &= ~_BV(ENABLE_BIT);
  enabled = on;
}

// ------------------------------------------------------------------------------------------
// halts (section 11): requested from any context with interrupts disabled

static inline __attribute__((always_inline)) void isr_halt(uint8_t code, uint8_t detail) {
  if (code != C_ESTOP) {
    if (halt_flag) return;
    if (state == S_HALTED) return;
  }
  halt_req_seg = stepping && mode == MODE_SEG;
  TIMSK1 &= ~(_BV(OCIE1A) | _BV(OCIE1B));
  stepping = 0;
  probe_pend = 0;
  STEP_PORT &= ~STEP_MASK;
  halt_req_code = code;
  halt_req_detail = detail;
  halt_req_index = done;
  halt_flag = 1;
}

// A stop that is not an emergency (the STOP byte, WATCHDOG): while segments run, the main loop
// decelerates first (decel_poll); otherwise (homing at its start/stop rates, IDLE) at once.
static inline __attribute__((always_inline)) void isr_stop(uint8_t code) {
  if (halt_flag || state == S_HALTED || decel_req) return;
  if (cfg_stop_ms && mode == MODE_SEG && stepping) {
    decel_ms = 0;
    decel_req = code;
    return;
  }
  isr_halt(code, 0);
}

static inline __attribute__((always_inline)) void latch_now(void) {
  for (uint8_t j = 0; j < N_JOINTS; j++) latched_cnt[j] = cnt[j];  // the instant that counts
  memcpy(latched_base, pos_base, sizeof pos_base);
}

static inline __attribute__((always_inline)) void stop_timer(void) {
  TIMSK1 &= ~_BV(OCIE1A);
  stepping = 0;
}

// ------------------------------------------------------------------------------------------
// step generation (section 8.2)

static inline __attribute__((always_inline)) void schedule(uint32_t iv) {
  if (iv > 30000) {
    wait_left = iv - 16384;
    iv = 16384;
  }
  // The timeline is t_nom; a tick that is already due (another interrupt delayed this one)
  // fires as soon as possible and the following ticks catch up: no drift.
  uint16_t t = t_nom + (uint16_t)iv;
  t_nom = t;
  OCR1A = t;
  uint16_t ahead = t - TCNT1;
  if (ahead < MIN_AHEAD_COUNTS || ahead > 32768) {
    OCR1A = TCNT1 + LATE_REARM_COUNTS;
    late_ticks++;
  }
}

static inline __attribute__((always_inline)) uint32_t next_interval(void) {
  uint32_t iv = cur_q;
  cur_racc += cur_r;
  if (cur_racc >= cur_n) {
    cur_racc -= cur_n;
    iv++;
  }
  return iv;
}

// Unrolled per joint (constant indices and masks: no variable shifts, direct addresses).
#define LOADJ(j)         \
  cur_ad[j] = s->ad[j]; \
  cur_acc[j] = half;

// Make segment s current. Returns its first tick interval, or 0 if it halted instead.
static inline __attribute__((always_inline)) uint32_t seg_load(const Seg *s) {
  if ((s->flags & SEG_PROBE) && probe_active()) {
    latch_now();
    isr_halt(C_PROBE_ALREADY_TRIGGERED, 0);
    return 0;
  }
  DIR_PORT = (DIR_PORT & ~s->movemask) | s->dirlevel;
  cnt_neg = s->dirneg;
  uint16_t n = s->n;
  cur_n = n;
  cur_ticks = n;
  cur_q = s->q;
  cur_r = s->r;
  cur_racc = 0;
  cur_flags = s->flags;
  cur_toward = s->movemask & (uint8_t)(s->dirneg ^ cfg_home_max);
  uint16_t half = n >> 1;
  LOADJ(0) LOADJ(1) LOADJ(2) LOADJ(3) LOADJ(4) LOADJ(5)
  return next_interval();
}

// The last tick of the active segment (index `done`) has been issued.
static inline __attribute__((always_inline)) uint32_t seg_end(void) {
  uint8_t fl = cur_flags;
  uint16_t left = (uint16_t)(next_index - done);  // includes the active one
  const Seg *nx = left > 1 ? &queue[(uint8_t)(done + 1) & QMASK] : 0;
  if ((fl & SEG_PROBE) && (!(fl & SEG_CHAIN) || (nx && !(nx->flags & SEG_PROBE)))) {
    latch_now();
    isr_halt(C_PROBE_NO_CONTACT, 0);  // index: this, the last PROBE segment of the run
    return 0;
  }
  done = done + 1;
  if (!nx) {
    if (fl & SEG_CHAIN) {
      isr_halt(decel_req ? decel_req : C_QUEUE_UNDERRUN, 0);
      return 0;
    }
    stop_timer();
    mode = MODE_NONE;
    state = S_IDLE;
    ran_empty = 1;
    return 0;
  }
  return seg_load(nx);
}

static inline __attribute__((always_inline)) void pulse_end(uint16_t t0) {
  while ((uint16_t)(TCNT1 - t0) < PULSE_COUNTS) {
  }
  STEP_PORT &= ~STEP_MASK;
}

// One joint's Bresenham step (constant index: the compiler uses direct addresses).
#define BRES(j)                         \
  {                                     \
    uint16_t a = cur_acc[j] + cur_ad[j]; \
    if (a >= n) {                       \
      a -= n;                           \
      bits |= (1 << j);                 \
    }                                   \
    cur_acc[j] = a;                     \
  }
#define POS(j)                    \
  if (up & (1 << j)) cnt[j]++;     \
  else if (dn & (1 << j)) cnt[j]--;

static inline __attribute__((always_inline)) void seg_tick(void) {
  uint8_t bits = 0;
  uint16_t n = cur_n;
  BRES(0) BRES(1) BRES(2) BRES(3) BRES(4) BRES(5)
  if (bits) {
    STEP_PORT |= bits;
    uint16_t t0 = TCNT1;
    uint8_t dn = bits & cnt_neg, up = bits & ~cnt_neg;
    POS(0) POS(1) POS(2) POS(3) POS(4) POS(5)
    pulse_end(t0);
  }
  uint32_t iv;
  if (--cur_ticks)
    iv = next_interval();
  else
    iv = seg_end();
  if (!iv) return;
  schedule(iv + dextra);  // dextra: a decelerating stop's stretch (0 otherwise)
}

// One homing joint's DDA tick and its step (unrolled: constant masks, direct addresses).
#define HACC(j)                                \
  {                                            \
    uint16_t r = hrate[j];                     \
    if (r) {                                   \
      if (harm & (1 << j)) {                   \
        harm &= (uint8_t)~(1 << j);            \
      } else {                                 \
        uint16_t a = hacc[j] + r;              \
        if (a >= HOME_TICK_HZ) {               \
          a -= HOME_TICK_HZ;                   \
          bits |= (1 << j);                    \
        }                                      \
        hacc[j] = a;                           \
      }                                        \
    }                                          \
  }
#define HSTEP(j)                                   \
  if (bits & (1 << j)) {                           \
    cnt[j] += (cnt_neg & (1 << j)) ? -1 : 1;       \
    hmoved[j]++;                                   \
    if (--hleft[j] == 0) hrate[j] = 0;             \
  }

static inline __attribute__((always_inline)) void home_tick(void) {
  uint8_t bits = 0;
  HACC(0) HACC(1) HACC(2) HACC(3) HACC(4) HACC(5)
  if (bits) {
    STEP_PORT |= bits;
    uint16_t t0 = TCNT1;
    HSTEP(0) HSTEP(1) HSTEP(2) HSTEP(3) HSTEP(4) HSTEP(5)
    pulse_end(t0);
  }
  schedule(HOME_TICK_COUNTS);
}

ISR(TIMER1_COMPA_vect) {
  DIAG_PORT |= _BV(DIAG_ISR_BIT);
  if (halt_flag) {
    stop_timer();
  } else if (wait_left) {
    uint32_t c = wait_left > 30000 ? 16384 : wait_left;
    wait_left -= c;
    t_nom += (uint16_t)c;
    OCR1A = t_nom;
  } else if (mode == MODE_SEG) {
    seg_tick();
  } else if (mode == MODE_HOME) {
    home_tick();
  } else {
    stop_timer();
  }
  DIAG_PORT &= ~_BV(DIAG_ISR_BIT);
}

// Start the step timer: the first tick `first_iv` counts after a short lead.
static void timer_start(uint32_t first_iv) {
  wait_left = 0;
  t_nom = TCNT1 + START_LEAD_COUNTS;
  schedule(first_iv);
  TIFR1 = _BV(OCF1A);
  TIMSK1 |= _BV(OCIE1A);
  stepping = 1;
}

// Start executing the queue if it is not running (main loop; segments are queued).
static void seg_kick(void) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    if (!stepping && !halt_flag && next_index != done && state != S_HALTED) {
      mode = MODE_SEG;
      state = S_RUNNING;
      uint32_t iv = seg_load(&queue[(uint8_t)done & QMASK]);
      if (iv) timer_start(iv);
    }
  }
}

// ------------------------------------------------------------------------------------------
// the probe (section 9): external interrupt INT4

// A latched edge that did not last: forget it, resume the paused step timer.
static inline __attribute__((always_inline)) void probe_discard(void) {
  probe_pend = 0;
  TIMSK1 &= ~_BV(OCIE1B);
  probe_discards = sat_inc(probe_discards);
  DIAG_PORT &= ~_BV(DIAG_LATCH_BIT);
  if (stepping && !halt_flag) TIMSK1 |= _BV(OCIE1A);  // a tick due meanwhile fires at once
}

static inline __attribute__((always_inline)) void probe_commit(void) {
  uint16_t idx = probe_pend_index;
  uint8_t had = halt_flag;
  probe_pend = 0;
  isr_halt(probe_pend_code, 0);
  if (!had && halt_flag) halt_req_index = idx;  // the segment of the edge
}

// Any change of the probe input. An active edge while stepping latches the counts and pauses
// the step timer (no pulse after the latch); the contact is committed when the input is still
// active probe_confirm_us later (TIMER1_COMPB), and discarded if it goes inactive first.
ISR(INT4_vect) {
  if (!probe_active()) {
    if (probe_pend) probe_discard();
    return;
  }
  if (!stepping || probe_pend) return;  // edges while IDLE or HALTED are ignored
  uint8_t code;
  if (mode == MODE_SEG && (cur_flags & SEG_PROBE))
    code = C_PROBE_CONTACT;
  else if (probe_quiet_ms >= cfg_rearm_ms)
    code = C_PROBE_UNEXPECTED;
  else
    return;
  TIMSK1 &= ~_BV(OCIE1A);  // no pulse after the latch
  latch_now();
  DIAG_PORT |= _BV(DIAG_LATCH_BIT);
  probe_pend_code = code;
  probe_pend_index = done;
  probe_pend = 1;
  uint16_t c = cfg_confirm_counts;
  if (!c) {
    probe_commit();
    return;
  }
  OCR1B = TCNT1 + c;
  TIFR1 = _BV(OCF1B);
  TIMSK1 |= _BV(OCIE1B);
}

ISR(TIMER1_COMPB_vect) {
  TIMSK1 &= ~_BV(OCIE1B);
  if (!probe_pend) return;
  if (probe_active())
    probe_commit();
  else
    probe_discard();
}

static void probe_edge_config(void) {
  // INT4 on any logical change (ISC4 = 01): the active edge latches, the inactive one discards
  EIMSK &= ~_BV(INT4);
  EICRB = (EICRB & ~(_BV(ISC41) | _BV(ISC40))) | _BV(ISC40);
  EIFR = _BV(INTF4);
  EIMSK |= _BV(INT4);
}

// ------------------------------------------------------------------------------------------
// 1 kHz: uptime, limits (debounced), probe quiet time, E-stop, watchdog (Timer2)

ISR(TIMER2_COMPA_vect) {
  uptime_ms++;
  ms_tick = 1;
  uint8_t raw = (LIMIT_PIN ^ cfg_limit_invert) & LIMIT_MASK;
  uint8_t db = lim_db, became_active = 0, became_inactive = 0;
  uint8_t diff = raw ^ db;
  if (diff | lim_counting) {  // most milliseconds: no switch changing, nothing to do
    uint8_t deb = cfg_debounce, counting = 0, m = 1;
    for (uint8_t j = 0; j < N_JOINTS; j++, m <<= 1) {
      if (diff & m) {
        if (lim_cnt[j] == 0)
          lim_first_pos[j] = pos_base[j] + cnt[j];
        if (++lim_cnt[j] >= deb) {
          lim_cnt[j] = 0;
          db ^= m;
          if (db & m) {
            became_active |= m;
            lim_conf_pos[j] = lim_first_pos[j];
          } else {
            became_inactive |= m;
          }
        } else {
          counting |= m;
        }
      } else {
        lim_cnt[j] = 0;
      }
    }
    lim_counting = counting;
    lim_db = db;
  }
  // while RUNNING: a switch that becomes active, or an active one the segment moves toward
  uint8_t hit = state == S_RUNNING ? (uint8_t)(became_active | (db & cur_toward)) : 0;
  if (hit) {
    uint8_t j = 0;
    while (!(hit & (1 << j))) j++;
    isr_halt(C_LIMIT_HIT, j);
  } else if (became_active) {
    if (mode == MODE_HOME) {
      uint8_t stop = became_active & hstop_active;
      for (uint8_t j = 0; j < N_JOINTS; j++)
        if (stop & (1 << j)) hrate[j] = 0;
      hstop_active &= ~stop;
    }
  }
  if (became_inactive && mode == MODE_HOME) {
    uint8_t rel = became_inactive & h1_pending;
    for (uint8_t j = 0; j < N_JOINTS; j++)
      if (rel & (1 << j)) hleft[j] = cfg_backoff[j];
    h1_pending &= ~rel;
  }
  if (probe_active())
    probe_quiet_ms = 0;
  else if (probe_quiet_ms != 255)
    probe_quiet_ms++;
  if (estop_raw_active()) {
    if (estop_cnt < 2 && ++estop_cnt == 2) {
      estop_db = 1;
      isr_halt(C_ESTOP, 0);
    }
  } else {
    estop_cnt = 0;
    estop_db = 0;
  }
  if (cfg_watchdog_ms && (state == S_RUNNING || state == S_HOMING) &&
      (uptime_ms - last_frame_ms) >= cfg_watchdog_ms)
    isr_stop(C_WATCHDOG);
  if (decel_req) {  // a decelerating stop that overruns its ramp (main loop stuck) ends now
    if (++decel_ms > cfg_stop_ms + 50u || !decel_ms) isr_halt(decel_req, 0);
  }
}

// The hardware watchdog's first timeout (interrupt-and-reset mode): mark the reset to come, so
// that the next boot reports WDRF (the bootloader clears MCUSR).
ISR(WDT_vect) { wdt_mark = WDT_MARK; }

// ------------------------------------------------------------------------------------------
// USART0

ISR(USART0_RX_vect) {
  uint8_t st = UCSR0A;
  uint8_t b = UDR0;
  if (st & _BV(DOR0)) {
    rx_overflows = sat_inc(rx_overflows);
    rx_overflow_flag = 1;
  }
  if (b == B_STOP) {  // out of band (11.3): stop, never stored, never counted
    if (state != S_HALTED) isr_stop(C_STOPPED);
    return;
  }
  uint16_t h = rx_head;
  if ((uint16_t)(h - rx_tail) >= RX_RING) {
    rx_overflows = sat_inc(rx_overflows);
    rx_overflow_flag = 1;
    return;
  }
  rx_buf[(uint8_t)h] = b;
  rx_head = h + 1;
}

ISR(USART0_UDRE_vect) {
  if (tx_used) {
    UDR0 = tx_buf[tx_tail++];
    tx_used--;
  } else {
    UCSR0B &= ~_BV(UDRIE0);
  }
}

static void tx_put(uint8_t b) {
  while (tx_used == 0xFF) {  // at most 22 ms on a real UART (simavr's may pause for its pty)
    wdt_reset();
  }
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    tx_buf[tx_head++] = b;
    tx_used++;
    UCSR0B |= _BV(UDRIE0);
  }
}

static inline void tx_esc(uint8_t b) {
  if (b == B_FLAG || b == B_ESC || b == B_STOP) {
    tx_put(B_ESC);
    tx_put(b ^ 0x20);
  } else {
    tx_put(b);
  }
}

static void send_frame(uint8_t seq, uint8_t type, const uint8_t *p, uint8_t len) {
  uint16_t crc = 0xFFFF;
  crc = _crc_xmodem_update(crc, len);
  crc = _crc_xmodem_update(crc, seq);
  crc = _crc_xmodem_update(crc, type);
  for (uint8_t i = 0; i < len; i++) crc = _crc_xmodem_update(crc, p[i]);
  tx_put(B_FLAG);
  tx_esc(len);
  tx_esc(seq);
  tx_esc(type);
  for (uint8_t i = 0; i < len; i++) tx_esc(p[i]);
  tx_esc((uint8_t)crc);
  tx_esc((uint8_t)(crc >> 8));
  tx_put(B_FLAG);
  last_tx_ms = uptime();
}

// ------------------------------------------------------------------------------------------
// board messages

static uint8_t status_flags(void) {
  uint8_t f = 0;
  if (session) f |= F_SESSION;
  if (configured) f |= F_CONFIGURED;
  if (enabled) f |= F_ENABLED;
  if (referenced == 0x3F) f |= F_HOMED;
  if (probe_active()) f |= F_PROBE;
  if (estop_raw_active()) f |= F_ESTOP;
  if (lim_db) f |= F_LIMIT;
  return f;
}

static void put_status(uint8_t *o) {
  uint8_t st = state;
  uint16_t d = get_done();
  o[0] = st;
  o[1] = status_flags();
  o[2] = queue_free();
  o[3] = st == S_HALTED ? halt_code : 0;
  wr16(o + 4, rx_count);
  wr16(o + 6, d);
  last_sent_done = d;
}

static void send_reply(uint8_t seq, uint8_t type, uint8_t len) { send_frame(seq, type, ob, len); }
static void send_event(uint8_t type, uint8_t len) { send_frame(evseq++, type, ob, len); }

static void send_ack(uint8_t seq, uint8_t code, uint8_t detail) {
  put_status(ob);
  ob[8] = code;
  ob[9] = detail;
  send_reply(seq, T_ACK, 10);
}

static void put_steps(uint8_t *o, const int32_t *s) {
  for (uint8_t j = 0; j < N_JOINTS; j++) wr32(o + 4 * j, (uint32_t)s[j]);
}

static void put_probe_record(void) {
  put_status(ob);
  ob[8] = probe_result;
  ob[9] = probe_count;
  wr16(ob + 10, probe_index);
  put_steps(ob + 12, probe_steps);
}

static void send_nak(uint8_t reason) {
  if (!session || nak_sent) return;
  if (rx_overflow_flag) {
    reason = C_RX_OVERFLOW;
    rx_overflow_flag = 0;
  }
  nak_sent = 1;
  put_status(ob);
  ob[8] = expected;
  ob[9] = reason;
  send_event(T_NAK, 10);
}

static void send_progress(void) {
  put_status(ob);
  send_event(T_PROGRESS, 8);
}

static void send_halt_event(void) {
  uint8_t t = event_pending;
  event_pending = 0;
  if (t == T_PROBE) {
    put_probe_record();
    send_event(T_PROBE, 36);
  } else {
    put_status(ob);
    ob[8] = halt_code;
    ob[9] = halt_detail;
    wr16(ob + 10, halt_index);
    put_steps(ob + 12, stop_pos);
    send_event(T_ALARM, 36);
  }
}

// Complete a requested halt: flush, record, event (sent by the main loop after any reply).
static void finish_halt(void) {
  uint8_t code, detail, seg;
  uint16_t index, sc;
  uint8_t was_halted = state == S_HALTED;  // only an E-stop halts a HALTED board again
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    code = halt_req_code;
    detail = halt_req_detail;
    index = halt_req_index;
    seg = halt_req_seg;
    sc = dscale;
    halt_req_seg = 0;
    decel_req = 0;
    decel_on = 0;
    dscale = 256;
    dextra = 0;
    halt_flag = 0;
    stop_timer();
    mode = MODE_NONE;
    wait_left = 0;
    STEP_PORT &= ~STEP_MASK;
    done = next_index;
    for (uint8_t j = 0; j < N_JOINTS; j++) hrate[j] = 0;
    state = S_HALTED;
  }
  read_pos(planned);
  halt_code = code;
  halt_detail = detail;
  if (!was_halted) halt_index = index;  // an E-stop while HALTED keeps the halt's segment
  ran_empty = 0;
  if (code == C_ESTOP || code == C_DISABLED_WHILE_MOVING) {
    drivers_set(0);
    referenced = 0;
  }
  // An abrupt stop while a joint stepped faster than its home_fast_rate (the rate homing starts
  // and stops at without a ramp) may have lost steps: that joint's reference is cleared.
  refs_lost = 0;
  if (seg) {
    float per = (float)cur_q * cur_n + cur_r;  // segment time in counts (the 2 MHz timer)
    float k = (float)TIMER_HZ * 256.0f / (per * (float)sc);
    for (uint8_t j = 0; j < N_JOINTS; j++)
      if ((float)cur_ad[j] * k > (float)cfg_fast[j]) refs_lost |= (uint8_t)(1 << j);
    refs_lost &= referenced;
    referenced &= ~refs_lost;
  }
  if (code >= C_PROBE_CONTACT && code <= C_PROBE_UNEXPECTED) {
    probe_result = code;
    probe_count++;
    probe_index = index;
    for (uint8_t j = 0; j < N_JOINTS; j++)  // the counts and base at the latch
      probe_steps[j] = latched_base[j] + latched_cnt[j];
    event_pending = T_PROBE;
  } else {
    read_pos(stop_pos);
    event_pending = T_ALARM;
  }
}

static void main_halt(uint8_t code, uint8_t detail) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { isr_halt(code, detail); }
  if (halt_flag) finish_halt();
}

// ------------------------------------------------------------------------------------------
// configuration (section 13)

static uint32_t crc32_update(uint32_t crc, uint8_t b) {
  crc ^= b;
  for (uint8_t i = 0; i < 8; i++) crc = (crc >> 1) ^ (0xEDB88320UL & (uint32_t)(-(int32_t)(crc & 1)));
  return crc;
}

// validate_config_part: (code << 8) | detail, 0 if accepted
static uint16_t validate_config_part(uint8_t part, const uint8_t *d) {
  if (part >= N_CONFIG_PARTS) return (C_BAD_ARGUMENT << 8) | 0;
  if (part == N_JOINTS) {
    if (d[0] & GF_RESERVED) return (C_BAD_ARGUMENT << 8) | 1;
    // the enable polarity is a build setting (pins.h): the flag must agree with it
    if (!(d[0] & GF_ENABLE_ACTIVE_HIGH) != !ENABLE_ACTIVE_HIGH) return (C_BAD_ARGUMENT << 8) | 1;
    if (d[1] < 1 || d[1] > 50) return (C_BAD_ARGUMENT << 8) | 2;
    for (uint8_t k = 8; k < CONFIG_PART_SIZE; k++)
      if (d[k]) return (C_BAD_ARGUMENT << 8) | (uint8_t)(1 + k);
    return 0;
  }
  int32_t mx = (int32_t)rd32(d);
  uint16_t rate = rd16(d + 8), fast = rd16(d + 10), slow = rd16(d + 12), backoff = rd16(d + 14);
  uint32_t travel = rd32(d + 16);
  if (mx < 1) return (C_BAD_ARGUMENT << 8) | 1;
  if (rate < 1 || rate > MAX_STEP_RATE) return (C_BAD_ARGUMENT << 8) | 9;
  if (fast < 1 || fast > rate) return (C_BAD_ARGUMENT << 8) | 11;
  if (slow < 1 || slow > fast) return (C_BAD_ARGUMENT << 8) | 13;
  if (backoff < 1) return (C_BAD_ARGUMENT << 8) | 15;
  if (travel < 1) return (C_BAD_ARGUMENT << 8) | 17;
  if (d[20] & JF_RESERVED) return (C_BAD_ARGUMENT << 8) | 21;
  return 0;
}

static void apply_part(uint8_t part) {
  const uint8_t *d = config[part];
  if (part == N_JOINTS) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
      cfg_gflags = d[0];
      cfg_debounce = d[1];
      cfg_watchdog_ms = rd16(d + 2);
      cfg_rearm_ms = d[4];
      cfg_confirm_counts = 2u * d[5];
      cfg_stop_ms = rd16(d + 6);
    }
    drivers_set(enabled);  // the enable pin's polarity may have changed (motors are off)
    probe_edge_config();
    return;
  }
  uint8_t j = part, m = (uint8_t)(1 << part);
  cfg_max_steps[j] = (int32_t)rd32(d);
  cfg_home_steps[j] = (int32_t)rd32(d + 4);
  cfg_max_rate[j] = rd16(d + 8);
  cfg_fast[j] = rd16(d + 10);
  cfg_slow[j] = rd16(d + 12);
  cfg_backoff[j] = rd16(d + 14);
  cfg_travel[j] = rd32(d + 16);
  cfg_jflags[j] = d[20];
  if (d[20] & JF_INVERT_DIR)
    cfg_dir_invert |= m;
  else
    cfg_dir_invert &= ~m;
  if (d[20] & JF_HOME_TO_MAX)
    cfg_home_max |= m;
  else
    cfg_home_max &= ~m;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    if (d[20] & JF_LIMIT_ACTIVE_LOW)
      cfg_limit_invert |= m;
    else
      cfg_limit_invert &= ~m;
  }
}

// ------------------------------------------------------------------------------------------
// commands (section 7)

#define RES(code, detail) (uint16_t)(((uint16_t)(code) << 8) | (uint8_t)(detail))

static uint8_t len_ok(uint8_t type, uint8_t len) {
  switch (type) {
    case T_PING: return len == 4;
    case T_QUERY_STATUS:
    case T_QUERY_POSITION:
    case T_QUERY_PROBE:
    case T_CLEAR: return len == 0;
    case T_CONFIG: return len == 22;
    case T_ENABLE: return len == 5;
    case T_HOME: return len == 6;
    case T_SET_POSITION: return len == 25;
    case T_SEGMENTS: return len >= 17 && len <= 62 && (len - 2) % 15 == 0;
  }
  return 0;
}

static uint8_t known_type(uint8_t type) {
  return (type >= T_PING && type <= T_QUERY_PROBE) || (type >= T_CONFIG && type <= T_SEGMENTS);
}

static void do_query(uint8_t seq, uint8_t type, const uint8_t *p) {
  put_status(ob);
  switch (type) {
    case T_PING:
      memcpy(ob + 8, p, 4);
      wr32(ob + 12, uptime());
      send_reply(seq, T_PONG, 16);
      break;
    case T_QUERY_STATUS: {
      uint8_t halted = state == S_HALTED;
      ob[8] = halted ? halt_detail : 0;
      ob[9] = referenced;
      ob[10] = lim_db;
      wr16(ob + 11, halt_index);
      wr16(ob + 13, next_index);
      wr32(ob + 15, uptime());
      wr32(ob + 19, configured ? config_hash : 0);
      wr16(ob + 23, crc_errors);
      wr16(ob + 25, frame_errors);
      uint16_t ov;
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { ov = rx_overflows; }
      wr16(ob + 27, ov);
      wr16(ob + 29, duplicates);
      send_reply(seq, T_STATUS_REPLY, 31);
      break;
    }
    case T_QUERY_POSITION: {
      int32_t s[N_JOINTS];
      read_pos(s);
      ob[8] = referenced;
      put_steps(ob + 9, s);
      send_reply(seq, T_POSITION_REPLY, 33);
      break;
    }
    case T_QUERY_PROBE:
      put_probe_record();
      send_reply(seq, T_PROBE_REPLY, 36);
      break;
  }
}

static uint16_t cmd_config(const uint8_t *p) {
  if (enabled) return RES(C_BAD_STATE, 0x80);
  uint8_t part = p[0];
  uint16_t r = validate_config_part(part, p + 1);
  if (r) return r;
  memcpy(config[part], p + 1, CONFIG_PART_SIZE);
  config_parts |= (uint8_t)(1 << part);
  apply_part(part);
  if (config_parts == 0x7F) {
    configured = 1;
    uint32_t c = 0xFFFFFFFFUL;
    for (uint8_t k = 0; k < N_CONFIG_PARTS; k++)
      for (uint8_t i = 0; i < CONFIG_PART_SIZE; i++) c = crc32_update(c, config[k][i]);
    config_hash = ~c;
  }
  return 0;
}

static uint16_t cmd_enable(const uint8_t *p) {
  uint8_t on = p[0];
  if (on > 1) return RES(C_BAD_ARGUMENT, 0);
  if (on) {
    if (!configured) return RES(C_NOT_CONFIGURED, 0);
    if (state == S_HALTED) return RES(C_HALTED, 0);
    if (rd32(p + 1) != config_hash) return RES(C_CONFIG_MISMATCH, 0);
    drivers_set(1);
    return 0;
  }
  if (state == S_RUNNING || state == S_HOMING) main_halt(C_DISABLED_WHILE_MOVING, 0);
  drivers_set(0);
  referenced = 0;
  return 0;
}

static void home_joint_move(uint8_t j, uint8_t toward, uint16_t rate, uint32_t left,
                            uint8_t stop_on_active) {
  uint8_t m = (uint8_t)(1 << j);
  uint8_t plus = toward ? (cfg_jflags[j] & JF_HOME_TO_MAX) : !(cfg_jflags[j] & JF_HOME_TO_MAX);
  uint8_t level = plus ^ ((cfg_dir_invert & m) ? 1 : 0);
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    hrate[j] = 0;
    if (level)
      DIR_PORT |= m;
    else
      DIR_PORT &= ~m;
    pos_fold(j);
    if (plus)
      cnt_neg &= ~m;
    else
      cnt_neg |= m;
    hacc[j] = 0;
    hleft[j] = left;
    hmoved[j] = 0;
    if (stop_on_active)
      hstop_active |= m;
    else
      hstop_active &= ~m;
    h1_pending &= ~m;
    harm |= m;
    hrate[j] = rate;
  }
}

static void home_stage_start(void) {
  uint8_t mask = home_stages[home_stage];
  for (uint8_t j = 0; j < N_JOINTS; j++) {
    if (!(mask & (1 << j))) continue;
    if (lim_db & (1 << j)) {
      hphase[j] = HP_1A;
      home_joint_move(j, 0, cfg_fast[j], cfg_travel[j], 0);
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { h1_pending |= (uint8_t)(1 << j); }
    } else {
      hphase[j] = HP_2;
      home_joint_move(j, 1, cfg_fast[j], cfg_travel[j], 1);
    }
  }
}

static uint16_t cmd_home(const uint8_t *p) {
  if (!configured) return RES(C_NOT_CONFIGURED, 0);
  if (state == S_HALTED) return RES(C_HALTED, 0);
  if (state != S_IDLE) return RES(C_BAD_STATE, state);
  if (!enabled) return RES(C_MOTORS_DISABLED, 0);
  if (p[0] == 0) return RES(C_BAD_ARGUMENT, 0);
  uint8_t seen = 0, ended = 0;
  for (uint8_t k = 0; k < N_JOINTS; k++) {
    uint8_t m = p[k];
    if (ended) {
      if (m) return RES(C_BAD_ARGUMENT, k);
      continue;
    }
    if (m == 0) {
      ended = 1;
      continue;
    }
    if ((m & 0xC0) || (m & seen)) return RES(C_BAD_ARGUMENT, k);
    seen |= m;
  }
  memcpy(home_stages, p, N_JOINTS);
  home_stage = 0;
  referenced &= ~seen;
  for (uint8_t j = 0; j < N_JOINTS; j++) hphase[j] = HP_DONE;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    for (uint8_t j = 0; j < N_JOINTS; j++) hrate[j] = 0;
    hstop_active = 0;
    h1_pending = 0;
    state = S_HOMING;
    mode = MODE_HOME;
    timer_start(HOME_TICK_COUNTS);
  }
  home_stage_start();
  return 0;
}

static void home_fail(uint8_t phase, uint8_t j) { main_halt(C_HOMING_FAILED, (phase << 4) | j); }

// Homing phases (section 10), run every ms from the main loop.
static void home_poll(void) {
  if (state != S_HOMING || halt_flag) return;
  uint8_t mask = home_stages[home_stage];
  uint8_t busy = 0;
  for (uint8_t j = 0; j < N_JOINTS; j++) {
    uint8_t m = (uint8_t)(1 << j);
    if (!(mask & m) || hphase[j] == HP_DONE) continue;
    uint16_t r;
    uint32_t moved;
    uint8_t db, pend;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
      r = hrate[j];
      moved = hmoved[j];
      db = lim_db & m;
      pend = h1_pending & m;
    }
    switch (hphase[j]) {
      case HP_1A:  // moving off an active switch; the 1 kHz ISR converts to the back-off
        if (!pend)
          hphase[j] = HP_1B;
        else if (!r)
          return home_fail(1, j);
        break;
      case HP_1B:
        if (!r) {
          if (moved > cfg_travel[j] || db) return home_fail(1, j);
          hphase[j] = HP_2;
          home_joint_move(j, 1, cfg_fast[j], cfg_travel[j], 1);
        }
        break;
      case HP_2:
        if (db) {
          hphase[j] = HP_3;
          home_joint_move(j, 0, cfg_fast[j], cfg_backoff[j], 0);
        } else if (!r) {
          return home_fail(2, j);
        }
        break;
      case HP_3:
        if (!r) {
          hphase[j] = HP_3W;
          hwait[j] = cfg_debounce + 2;
        }
        break;
      case HP_3W:
        if (--hwait[j] == 0) {
          if (db) return home_fail(3, j);
          hphase[j] = HP_4;
          home_joint_move(j, 1, cfg_slow[j], 2UL * cfg_backoff[j], 1);
        }
        break;
      case HP_4:
        if (db) {
          ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            int32_t now = pos_get(j);
            pos_base[j] = cfg_home_steps[j] + (now - lim_conf_pos[j]);
            cnt[j] = 0;
          }
          hphase[j] = HP_5;
          home_joint_move(j, 0, cfg_slow[j], cfg_backoff[j], 0);
        } else if (!r) {
          return home_fail(4, j);
        }
        break;
      case HP_5:
        if (!r) {
          hphase[j] = HP_DONE;
          referenced |= m;
        }
        break;
    }
    if (hphase[j] != HP_DONE) busy = 1;
  }
  if (busy) return;
  home_stage++;
  if (home_stage < N_JOINTS && home_stages[home_stage]) {
    home_stage_start();
    return;
  }
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    stop_timer();
    mode = MODE_NONE;
    state = S_IDLE;
  }
  read_pos(planned);
  put_status(ob);
  ob[8] = referenced;
  send_event(T_HOMED, 9);
}

static uint16_t cmd_set_position(const uint8_t *p) {
  if (!configured) return RES(C_NOT_CONFIGURED, 0);
  if (state == S_RUNNING || state == S_HOMING) return RES(C_BAD_STATE, state);
  uint8_t mask = p[0];
  if (mask & 0xC0) return RES(C_BAD_ARGUMENT, 0);
  for (uint8_t j = 0; j < N_JOINTS; j++) {
    if (!(mask & (1 << j))) continue;
    int32_t v = (int32_t)rd32(p + 1 + 4 * j);
    if (v < 0 || v > cfg_max_steps[j]) return RES(C_BAD_ARGUMENT, 1 + 4 * j);
  }
  for (uint8_t j = 0; j < N_JOINTS; j++) {
    if (!(mask & (1 << j))) continue;
    int32_t v = (int32_t)rd32(p + 1 + 4 * j);
    pos_set(j, v);
    planned[j] = v;
  }
  referenced |= mask;
  return 0;
}

static uint16_t cmd_clear(void) {
  if (state != S_HALTED) return 0;
  if (estop_raw_active()) return RES(C_CLEAR_REFUSED, 0);
  halt_code = 0;
  halt_detail = 0;
  state = S_IDLE;
  DIAG_PORT &= ~_BV(DIAG_LATCH_BIT);
  return 0;
}

static uint16_t cmd_segments(const uint8_t *p, uint8_t len) {
  uint8_t n = (len - 2) / 15;
  if (!configured) return RES(C_NOT_CONFIGURED, 0);
  uint8_t st = state;
  if (st == S_HALTED || halt_flag || decel_req) return RES(C_HALTED, 0);  // stopping: refused
  if (st == S_HOMING) return RES(C_BAD_STATE, st);
  if (!enabled) return RES(C_MOTORS_DISABLED, 0);
  if (referenced != 0x3F) return RES(C_NOT_HOMED, ~referenced & 0x3F);
  uint16_t first = rd16(p);
  if (first != next_index) return RES(C_SEGMENT_INDEX, next_index & 0xFF);
  uint8_t freeq = queue_free();
  if (n > freeq) return RES(C_QUEUE_FULL, freeq);
  int32_t pl[N_JOINTS];
  memcpy(pl, planned, sizeof pl);
  const uint8_t *rec = p + 2;
  for (uint8_t k = 0; k < n; k++, rec += 15) {  // validate_segments
    uint16_t dur = rd16(rec + 12);
    if ((rec[14] & SEG_RESERVED) || dur == 0) return RES(C_BAD_ARGUMENT, (k << 4) | 0x0F);
    for (uint8_t j = 0; j < N_JOINTS; j++) {
      int16_t d = (int16_t)rd16(rec + 2 * j);
      uint32_t ad = d < 0 ? (uint32_t)(-(int32_t)d) : (uint32_t)d;
      // |d| * 1e6 > rate * dur  <=>  |d| * 15625 > floor(rate * dur / 64)
      if (ad * 15625UL > (((uint32_t)cfg_max_rate[j] * dur) >> 6)) return RES(C_TOO_FAST, (k << 4) | j);
    }
    for (uint8_t j = 0; j < N_JOINTS; j++) {
      int32_t e = pl[j] + (int16_t)rd16(rec + 2 * j);
      if (e < 0 || e > cfg_max_steps[j]) return RES(C_SOFT_LIMIT, (k << 4) | j);
    }
    uint8_t act = lim_db;
    for (uint8_t j = 0; j < N_JOINTS; j++) {  // toward an active limit switch
      int16_t d = (int16_t)rd16(rec + 2 * j);
      uint8_t m = (uint8_t)(1 << j);
      if ((act & m) && d && ((d > 0) == !!(cfg_home_max & m))) return RES(C_LIMIT_ACTIVE, (k << 4) | j);
    }
    for (uint8_t j = 0; j < N_JOINTS; j++) pl[j] += (int16_t)rd16(rec + 2 * j);
  }
  rec = p + 2;
  for (uint8_t k = 0; k < n; k++, rec += 15) {
    Seg *s = &queue[(uint8_t)(first + k) & QMASK];
    uint16_t nmax = 0;
    uint8_t neg = 0, mv = 0, lvl = 0;
    for (uint8_t j = 0; j < N_JOINTS; j++) {
      int16_t d = (int16_t)rd16(rec + 2 * j);
      uint8_t m = (uint8_t)(1 << j);
      uint16_t ad = d < 0 ? (uint16_t)(-d) : (uint16_t)d;
      s->ad[j] = ad;
      if (ad > nmax) nmax = ad;
      if (d) {
        mv |= m;
        if (d < 0) neg |= m;
        uint8_t plus = d > 0;
        if (plus ^ ((cfg_dir_invert & m) ? 1 : 0)) lvl |= m;
      }
    }
    if (nmax == 0) nmax = 1;  // a dwell: one tick without steps at the end
    uint32_t t2 = 2UL * rd16(rec + 12);
    s->n = nmax;
    s->q = t2 / nmax;
    s->r = (uint16_t)(t2 % nmax);
    s->dirneg = neg;
    s->movemask = mv;
    s->dirlevel = lvl;
    s->flags = rec[14];
  }
  memcpy(planned, pl, sizeof pl);
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { next_index = first + n; }
  seg_kick();
  return 0;
}

static uint16_t do_action(uint8_t type, const uint8_t *p, uint8_t len) {
  switch (type) {
    case T_CONFIG: return cmd_config(p);
    case T_ENABLE: return cmd_enable(p);
    case T_HOME: return cmd_home(p);
    case T_SET_POSITION: return cmd_set_position(p);
    case T_CLEAR: return cmd_clear();
    case T_SEGMENTS: return cmd_segments(p, len);
  }
  return RES(C_UNKNOWN_COMMAND, type);
}

static void do_hello(uint8_t seq, const uint8_t *p, uint8_t len) {
  if (len == 0) {
    send_ack(seq, C_BAD_LENGTH, 0);
    return;
  }
  uint8_t result = C_OK;
  if (p[0] != PROTOCOL_VERSION) {
    session = 0;
    result = C_PROTOCOL_MISMATCH;
  } else {
    session = 1;
    expected = seq + 1;
    memset(res_code, 0, sizeof res_code);
    memset(res_detail, 0, sizeof res_detail);
    rx_count = 0;
    evseq = 0;
    nak_sent = 0;
  }
  put_status(ob);
  ob[8] = PROTOCOL_VERSION;
  ob[9] = result;
  ob[10] = FW_MAJOR;
  ob[11] = FW_MINOR;
  ob[12] = FW_PATCH;
  ob[13] = N_JOINTS;
  ob[14] = QUEUE_SIZE;
  ob[15] = MAX_SEGMENTS_PER_FRAME;
  ob[16] = DEDUP_WINDOW;
  wr16(ob + 17, RX_RING);
  wr16(ob + 19, boot_id);
  wr16(ob + 21, next_index);
  wr16(ob + 23, MAX_STEP_RATE);
  wr32(ob + 25, configured ? config_hash : 0);
  wr32(ob + 29, uptime());
  send_reply(seq, T_HELLO_REPLY, 33);
}

// A frame that passed the checks of 3.4 (section 4.2).
static void process_frame(uint8_t seq, uint8_t type, const uint8_t *p, uint8_t len) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { last_frame_ms = uptime_ms; }
  if (type == T_HELLO) {
    do_hello(seq, p, len);
    return;
  }
  if (!session) {
    send_ack(seq, C_NO_SESSION, 0);
    return;
  }
  uint8_t d = (uint8_t)(expected - seq);
  uint8_t query = type >= 0x01 && type <= 0x0F;
  if (d == 0) {  // NEW
    expected++;
    nak_sent = 0;
    uint16_t r;
    if (!known_type(type))
      r = RES(C_UNKNOWN_COMMAND, type);
    else if (!len_ok(type, len))
      r = RES(C_BAD_LENGTH, len);
    else if (query) {
      do_query(seq, type, p);
      return;
    } else
      r = do_action(type, p, len);
    if (!query) {
      res_code[seq & (DEDUP_WINDOW - 1)] = (uint8_t)(r >> 8);
      res_detail[seq & (DEDUP_WINDOW - 1)] = (uint8_t)r;
    }
    send_ack(seq, (uint8_t)(r >> 8), (uint8_t)r);
  } else if (d <= DEDUP_WINDOW) {  // DUPLICATE
    duplicates = sat_inc(duplicates);
    if (query) {
      if (!known_type(type))
        send_ack(seq, C_UNKNOWN_COMMAND, type);
      else if (!len_ok(type, len))
        send_ack(seq, C_BAD_LENGTH, len);
      else
        do_query(seq, type, p);
    } else {
      send_ack(seq, res_code[seq & (DEDUP_WINDOW - 1)], res_detail[seq & (DEDUP_WINDOW - 1)]);
    }
  } else {  // AHEAD
    send_nak(C_OUT_OF_ORDER);
  }
}

// CLOSE (3.4): the unescaped bytes between two flags.
static void close_frame(void) {
  if (f_bad || f_esc || fb_len < 5 || fb_len != fb[0] + 5) {
    frame_errors = sat_inc(frame_errors);
    send_nak(C_BAD_FRAME);
    return;
  }
  uint16_t crc = 0xFFFF;
  uint8_t n = fb_len - 2;
  for (uint8_t i = 0; i < n; i++) crc = _crc_xmodem_update(crc, fb[i]);
  if (crc != rd16(fb + n)) {
    crc_errors = sat_inc(crc_errors);
    send_nak(C_BAD_CRC);
    return;
  }
  process_frame(fb[1], fb[2], fb + 3, fb[0]);
}

static void parse_byte(uint8_t b) {
  if (b == B_FLAG) {
    if (f_open && f_any) close_frame();
    f_open = 1;
    fb_len = 0;
    f_any = f_esc = f_bad = 0;
    return;
  }
  if (!f_open) return;  // garbage before the first FLAG
  f_any = 1;
  if (f_bad) return;
  if (f_esc) {
    f_esc = 0;
    if (b != 0x5E && b != 0x5D && b != 0x38) {
      f_bad = 1;
      return;
    }
    b ^= 0x20;
  } else if (b == B_ESC) {
    f_esc = 1;
    return;
  }
  fb[fb_len++] = b;
  if (fb_len == 1) {
    if (b > MAX_PAYLOAD) f_bad = 1;
  } else if (fb_len > fb[0] + 5) {
    f_bad = 1;
  }
}

// ------------------------------------------------------------------------------------------
// setup and main loop

void fw_setup(void) {
  cli();
  reset_cause = reset_cause_get();
  // outputs
  STEP_PORT &= ~STEP_MASK;
  STEP_DDR |= STEP_MASK;
  DIR_PORT &= ~DIR_MASK;
  DIR_DDR |= DIR_MASK;
  DIAG_PORT &= ~(_BV(DIAG_LATCH_BIT) | _BV(DIAG_ISR_BIT));
  DIAG_DDR |= _BV(DIAG_LATCH_BIT) | _BV(DIAG_ISR_BIT);
  drivers_set(0);
  ENABLE_DDR |= _BV(ENABLE_BIT);
  // inputs with pull-ups
  LIMIT_DDR &= ~LIMIT_MASK;
  LIMIT_PORT |= LIMIT_MASK;
  PROBE_DDR &= ~_BV(PROBE_BIT);
  PROBE_PORT |= _BV(PROBE_BIT);
  ESTOP_DDR &= ~_BV(ESTOP_BIT);
  ESTOP_PORT |= _BV(ESTOP_BIT);
  // Timer1: normal mode, clk/8 = 2 MHz, compare A schedules the step ticks
  TCCR1A = 0;
  TCCR1B = _BV(CS11);
  TCCR1C = 0;
  TIMSK1 = 0;
  // Timer2: CTC, clk/64, OCR2A = 249 -> 1 kHz
  TCCR2A = _BV(WGM21);
  TCCR2B = _BV(CS22);
  OCR2A = 249;
  TIMSK2 = _BV(OCIE2A);
  // USART0: 115200 8N1 (U2X, UBRR 16), RX interrupt on
  UCSR0A = _BV(U2X0);
  UBRR0H = 0;
  UBRR0L = 16;
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
  // drop what the bootloader left unread (avrdude's last bytes); this read of UCSR0A is also
  // what lets simavr's USART ask its pty for input again after the bootloader
  while (UCSR0A & _BV(RXC0)) (void)UDR0;
  probe_edge_config();
  // boot id: EEPROM counter
  boot_id = eeprom_read_word((const uint16_t *)0) + 1;
  eeprom_update_word((uint16_t *)0, boot_id);
  // the hardware watchdog: 250 ms, interrupt then reset (the main loop feeds it every pass)
  wdt_reset();
  WDTCSR = _BV(WDCE) | _BV(WDE);
  WDTCSR = _BV(WDIE) | _BV(WDE) | _BV(WDP2);
  sei();
  put_status(ob);
  ob[8] = PROTOCOL_VERSION;
  ob[9] = reset_cause;
  wr16(ob + 10, boot_id);
  send_event(T_BOOT, 12);
}

// A requested decelerating stop (isr_stop): the step intervals are stretched by dscale so that
// every joint slows down linearly, reaching 0 after stop_ms x (its rate / its max_rate) at the
// latest; the halt completes as soon as each joint is at or below its home_fast_rate (a rate it
// can stop from at once), or when the queue runs out.
static void decel_poll(void) {
  uint8_t code = decel_req;
  if (!code || halt_flag) return;
  if (state != S_RUNNING) {  // the queue ran out (a planned stop): nothing left to slow down
    main_halt(code, 0);
    return;
  }
  uint16_t t;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = decel_ms; }
  if (!decel_on) {
    uint16_t ad[N_JOINTS];
    float per;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
      memcpy(ad, cur_ad, sizeof ad);
      per = ((float)cur_q * cur_n + cur_r) / (float)TIMER_HZ;  // seconds
    }
    float tr = 0.0f, fstop = 1.0f;
    for (uint8_t j = 0; j < N_JOINTS; j++) {
      if (!ad[j]) continue;
      float v = (float)ad[j] / per;
      float r = v / (float)cfg_max_rate[j];
      if (r > tr) tr = r;
      float f = (float)cfg_fast[j] / v;
      if (f < fstop) fstop = f;
    }
    if (fstop >= 1.0f) {  // slow enough already
      main_halt(code, 0);
      return;
    }
    decel_t_ms = (uint16_t)((float)cfg_stop_ms * tr) + 1;
    // the halt comes at the first ms past the time the slowest-to-stop joint is at 90 % of its
    // home_fast_rate (the scale in force until then is the previous ms's: a margin)
    decel_stop_ms = (uint16_t)((float)decel_t_ms * (1.0f - 0.9f * fstop)) + 1;
    if (decel_stop_ms >= decel_t_ms) decel_stop_ms = decel_t_ms - 1;
    decel_on = 1;
  }
  if (t >= decel_stop_ms) {
    main_halt(code, 0);
    return;
  }
  uint32_t sc = (256UL * decel_t_ms) / (uint16_t)(decel_t_ms - t);
  if (sc > 0xFFFF) sc = 0xFFFF;
  uint32_t q;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { q = cur_q; }
  uint32_t ex = q < 0x10000UL ? (q * (sc - 256)) >> 8 : 0;  // the stretch of one tick
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    dscale = (uint16_t)sc;
    dextra = ex;
  }
}

void fw_loop(void) {
  for (;;) {
    wdt_reset();
    if (wdt_mark) {  // the watchdog interrupt fired but the loop recovered: re-arm it
      wdt_mark = 0;
      WDTCSR |= _BV(WDIE);
    }
    // bytes from the receive ring, at most one frame's worth per pass
#ifdef RIG_RX_STALL
    // test builds only (firmware/Makefile rxstall): the simavr rig's rx_stall holds PF0 high
    // to stall these reads, so that the receive ring overflows for real
    for (uint8_t k = 0; k < ((PINF & 1) ? 0 : 80); k++) {
#else
    for (uint8_t k = 0; k < 80; k++) {
#endif
      uint16_t h;
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { h = rx_head; }
      uint16_t t = rx_tail;
      if (t == h) break;
      uint8_t b = rx_buf[(uint8_t)t];
      ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { rx_tail = t + 1; }
      rx_count++;
      parse_byte(b);
      if (halt_flag) finish_halt();
      if (event_pending) send_halt_event();
    }
    if (halt_flag) finish_halt();
    if (event_pending) send_halt_event();
    if (ran_empty) {
      ran_empty = 0;
      send_progress();
    }
    if (decel_req) decel_poll();
    if (ms_tick) {
      ms_tick = 0;
      for (uint8_t j = 0; j < N_JOINTS; j++) {  // keep the 16-bit counts small (FOLD_AT)
        int16_t c;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { c = cnt[j]; }
        if (c > FOLD_AT || c < -FOLD_AT) ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { pos_fold(j); }
      }
      home_poll();
      if (state == S_RUNNING && get_done() != last_sent_done && tx_used < TX_RING - 32 &&
          (uint32_t)(uptime() - last_tx_ms) >= 10)
        send_progress();
    }
  }
}
