/* aracmm simavr test rig: runs the aracmm_mega firmware ELF on a simulated ATmega2560 at 16 MHz,
 * exposes UART0 as a pseudo-terminal (simavr's uart_pty part), counts each joint's steps on its
 * step and direction pins and drives the probe, limit and E-stop inputs.
 *
 * Usage: rig FIRMWARE.elf|- [--realtime] [--no-wait] [--bootloader HEX]  ("-": erased application
 * flash; --bootloader: the HEX in the boot section, started by the reset vector)
 *
 * Control channel: line-based text on stdin/stdout, one reply line per command (every reply line
 * starts with "ok", "err" or the queried name). See docs/firmware.md for the full list. The first
 * lines printed are "pty /dev/pts/N" and "ready".
 *
 * Pins (must match firmware/aracmm_mega/pins.h): step PA0..PA5, dir PC0..PC5 (high = +),
 * enable PD7, limits PL0..PL5, probe PE4 (INT4), E-stop PG2, latch LED PB7, ISR busy PB6.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <stdarg.h>
#include <fcntl.h>
#include <inttypes.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <sys/select.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_cycle_timers.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_hex.h>
#include <simavr/sim_interrupts.h>
#include <simavr/sim_irq.h>
#include <simavr/parts/uart_pty.h>

#define NJ 6
#define F_CPU 16000000ULL

static avr_t *avr;
static uart_pty_t uart_pty;

static int64_t count[NJ];       /* pin-counted positions */
static uint8_t dir_level[NJ];   /* current direction pin levels */
static uint8_t step_level[NJ];
static uint64_t step_rise[NJ];
static uint64_t dir_change[NJ];
static uint8_t dir_changed[NJ]; /* a dir change since the last step edge */
static uint64_t min_pulse = UINT64_MAX, max_pulse;
static uint64_t min_setup = UINT64_MAX;  /* dir change -> next step rising edge */
static uint64_t total_steps;
static uint64_t first_step_cycle, last_step_cycle;

static avr_irq_t *probe_irq, *limit_irq[NJ], *estop_irq;
static int probe_level, limit_level[NJ], estop_level;

/* probe_at: raise the probe pin when joint pa_joint's count reaches pa_target */
static int pa_armed, pa_joint, pa_fired;
static int64_t pa_target, pa_counts[NJ];
static uint64_t pa_cycle;

/* virtual limit switches: 0 manual, -1 active when count <= at, +1 active when count >= at */
static int vs_mode[NJ];
static int64_t vs_at[NJ];

static int go; /* the simulation has been started */
static int quiet; /* a triggered command (no reply line) */

/* "at J COUNT CMD": run the control command CMD (silently) at the step edge where joint J's
 * pin count becomes COUNT */
#define N_AT 32
static struct {
  int used, joint;
  int64_t count;
  char cmd[64];
} at_tab[N_AT];
static uint64_t last_iv[NJ];  /* the last interval between two step edges of each joint */
static uint64_t prev_rise[NJ];
static uint16_t min_sp = 0xFFFF;
static uint64_t enable_high_cycle; /* first cycle with the enable pin high (0: never) */
static int command(char *line);

/* Interrupt statistics per vector (simavr's pending/running IRQs): how often it ran, its
 * longest run (entry to RETI) and its longest latency (raised to entry), in cycles. */
#define N_VEC 57
static struct {
  uint64_t n, max_run, max_lat, t_pend, t_run;
  int pend;
} vs[N_VEC];
static void vec_pending_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  int v = (int)(intptr_t)param;
  if (value && !vs[v].pend) {
    vs[v].pend = 1;
    vs[v].t_pend = avr->cycle;
  }
}
static void vec_running_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  int v = (int)(intptr_t)param;
  if (value) {
    vs[v].t_run = avr->cycle;
    if (vs[v].pend) {
      uint64_t l = avr->cycle - vs[v].t_pend;
      if (l > vs[v].max_lat) vs[v].max_lat = l;
      vs[v].pend = 0;
    }
  } else if (vs[v].t_run) {
    uint64_t r = avr->cycle - vs[v].t_run;
    vs[v].n++;
    if (r > vs[v].max_run) vs[v].max_run = r;
    vs[v].t_run = 0;
  }
}
static uint64_t latch_cycle;  /* latch LED rising edge */
static uint64_t probe_edge_cycle;
static uint64_t isr_count, isr_high_cycles, isr_rise, isr_max;
static int enable_level;

/* Hold an input pin at the rig's level even when the firmware enables its pull-up (simavr
 * otherwise lets PORTx = 1 on an input pull the pin high). */
static void set_external(char port, uint8_t mask, uint8_t value) {
  avr_ioport_external_t e;
  memset(&e, 0, sizeof e);
  e.name = (unsigned long)port;
  e.mask = mask;
  e.value = value;
  avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(port), &e);
}

static uint8_t limit_bits(void) {
  uint8_t v = 0;
  for (int j = 0; j < NJ; j++) v |= (uint8_t)(limit_level[j] << j);
  return v;
}

static void set_probe(int level) {
  if (level != probe_level) {
    probe_level = level;
    if (level) probe_edge_cycle = avr->cycle;
    set_external('E', 1 << 4, (uint8_t)(level << 4));
    avr_raise_irq(probe_irq, level);
  }
}

static void set_limit(int j, int level) {
  if (level != limit_level[j]) {
    limit_level[j] = level;
    set_external('L', 0x3F, limit_bits());
    avr_raise_irq(limit_irq[j], level);
  }
}

static void eval_switch(int j) {
  if (vs_mode[j] < 0) set_limit(j, count[j] <= vs_at[j]);
  else if (vs_mode[j] > 0) set_limit(j, count[j] >= vs_at[j]);
}

static avr_cycle_count_t probe_glitch_end(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)when;
  (void)param;
  set_probe(0);
  return 0;
}

static void set_estop(int v) {
  if (v != estop_level) {
    estop_level = v;
    set_external('G', 1 << 2, (uint8_t)(v << 2));
    avr_raise_irq(estop_irq, v);
  }
}

static avr_cycle_count_t estop_glitch_end(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)when;
  (void)param;
  set_estop(0);
  return 0;
}

static avr_cycle_count_t at_fire(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)when;
  int k = (int)(intptr_t)param;
  char buf[64];
  memcpy(buf, at_tab[k].cmd, sizeof buf);
  quiet = 1;
  command(buf);
  quiet = 0;
  return 0;
}

static avr_cycle_count_t glitch_end(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)when;
  set_limit((int)(intptr_t)param, 0);
  return 0;
}

static avr_cycle_count_t probe_at_fire(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)when;
  (void)param;
  pa_fired = 1;
  pa_cycle = avr->cycle;
  memcpy(pa_counts, count, sizeof count);
  set_probe(1);
  return 0;
}

static void step_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  int j = (int)(intptr_t)param;
  value = value ? 1 : 0;
  if (value == step_level[j]) return;
  step_level[j] = (uint8_t)value;
  uint64_t c = avr->cycle;
  if (value) {
    step_rise[j] = c;
    if (dir_changed[j]) {
      uint64_t s = c - dir_change[j];
      if (s < min_setup) min_setup = s;
      dir_changed[j] = 0;
    }
    count[j] += dir_level[j] ? 1 : -1;
    if (prev_rise[j]) last_iv[j] = c - prev_rise[j];
    prev_rise[j] = c;
    for (int k = 0; k < N_AT; k++)
      if (at_tab[k].used && at_tab[k].joint == j && at_tab[k].count == count[j]) {
        at_tab[k].used = 0;
        avr_cycle_timer_register(avr, 1, at_fire, (void *)(intptr_t)k);
      }
    if (!total_steps) first_step_cycle = c;
    last_step_cycle = c;
    total_steps++;
    eval_switch(j);
    if (pa_armed && j == pa_joint && count[j] == pa_target) {
      /* raise the probe right after the instruction that issued this step, so that the
       * other joints' pulses of the same port write are counted first */
      pa_armed = 0;
      avr_cycle_timer_register(avr, 1, probe_at_fire, NULL);
    }
  } else {
    uint64_t w = c - step_rise[j];
    if (w < min_pulse) min_pulse = w;
    if (w > max_pulse) max_pulse = w;
  }
}

static void dir_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  int j = (int)(intptr_t)param;
  value = value ? 1 : 0;
  if (value != dir_level[j]) {
    dir_level[j] = (uint8_t)value;
    dir_change[j] = avr->cycle;
    dir_changed[j] = 1;
  }
}

static void latch_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (value && !latch_cycle) latch_cycle = avr->cycle;
}

static int isr_level;
static void isr_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  value = value ? 1 : 0;
  if ((int)value == isr_level) return;
  isr_level = (int)value;
  if (value) {
    isr_rise = avr->cycle;
  } else {
    uint64_t w = avr->cycle - isr_rise;
    isr_count++;
    isr_high_cycles += w;
    if (w > isr_max) isr_max = w;
  }
}

static void enable_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  enable_level = value ? 1 : 0;
  if (enable_level && !enable_high_cycle) enable_high_cycle = avr->cycle ? avr->cycle : 1;
}

static double wall_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static double wall_start;
static uint64_t cycle_start;

static void reply(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void reply(const char *fmt, ...) {
  if (quiet) return;
  va_list ap;
  va_start(ap, fmt);
  vfprintf(stdout, fmt, ap);
  va_end(ap);
  fputc('\n', stdout);
  fflush(stdout);
}

static int parse_joint(const char *s) {
  if (s[0] == 'J' || s[0] == 'j') s++;
  int j = atoi(s);
  return (j >= 1 && j <= NJ) ? j - 1 : -1;
}

static int command(char *line) {
  char a[32] = "", b[32] = "", c[32] = "";
  int n = sscanf(line, "%31s %31s %31s", a, b, c);
  if (n <= 0) return 0;
  if (!strcmp(a, "steps?")) {
    reply("steps %" PRId64 " %" PRId64 " %" PRId64 " %" PRId64 " %" PRId64 " %" PRId64, count[0],
          count[1], count[2], count[3], count[4], count[5]);
  } else if (!strcmp(a, "cycles?")) {
    reply("cycles %" PRIu64, (uint64_t)avr->cycle);
  } else if (!strcmp(a, "speed?")) {
    double w = wall_now() - wall_start;
    double s = (double)(avr->cycle - cycle_start) / (double)F_CPU;
    reply("speed %.4f %.3f %.3f", w > 0 ? s / w : 0.0, s, w);
  } else if (!strcmp(a, "probe") && n >= 2) {
    set_probe(atoi(b) ? 1 : 0);
    reply("ok");
  } else if (!strcmp(a, "limit") && n >= 3) {
    int j = parse_joint(b);
    if (j < 0) return reply("err joint"), 0;
    vs_mode[j] = 0;
    set_limit(j, atoi(c) ? 1 : 0);
    reply("ok");
  } else if ((!strcmp(a, "limit_below") || !strcmp(a, "limit_above")) && n >= 3) {
    int j = parse_joint(b);
    if (j < 0) return reply("err joint"), 0;
    vs_mode[j] = a[6] == 'b' ? -1 : 1;
    vs_at[j] = strtoll(c, NULL, 10);
    eval_switch(j);
    reply("ok");
  } else if (!strcmp(a, "limit_glitch") && n >= 3) {
    /* a noise pulse: the limit pin goes high for CYCLES AVR cycles, then low again */
    int j = parse_joint(b);
    if (j < 0) return reply("err joint"), 0;
    vs_mode[j] = 0;
    set_limit(j, 1);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)strtoull(c, NULL, 10), glitch_end,
                             (void *)(intptr_t)j);
    reply("ok");
  } else if (!strcmp(a, "estop") && n >= 2) {
    set_estop(atoi(b) ? 1 : 0);
    reply("ok");
  } else if (!strcmp(a, "probe_glitch") && n >= 2) {
    /* a noise pulse: the probe pin goes high for CYCLES AVR cycles, then low again */
    set_probe(1);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)strtoull(b, NULL, 10), probe_glitch_end,
                             NULL);
    reply("ok");
  } else if (!strcmp(a, "estop_glitch") && n >= 2) {
    set_estop(1);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)strtoull(b, NULL, 10), estop_glitch_end,
                             NULL);
    reply("ok");
  } else if (!strcmp(a, "at") && n >= 3) {
    /* at J COUNT CMD...: the rest of the line is the command */
    int j = parse_joint(b);
    const char *rest = strstr(line, c);
    rest = rest ? rest + strlen(c) : NULL;
    while (rest && *rest == ' ') rest++;
    int k = 0;
    while (k < N_AT && at_tab[k].used) k++;
    if (j < 0 || !rest || !*rest || k == N_AT) return reply("err at"), 0;
    at_tab[k].joint = j;
    at_tab[k].count = strtoll(c, NULL, 10);
    snprintf(at_tab[k].cmd, sizeof at_tab[k].cmd, "%s", rest);
    at_tab[k].used = 1;
    reply("ok");
  } else if (!strcmp(a, "rx_stall") && n >= 2) {
    /* PF0 high: a firmware built with RIG_RX_STALL stops reading its receive ring */
    set_external('F', 1, atoi(b) ? 1 : 0);
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('F'), 0), atoi(b) ? 1 : 0);
    reply("ok");
  } else if (!strcmp(a, "peek") && n >= 2) {
    /* a data-space byte (registers, I/O, RAM), for diagnostics */
    unsigned long ad = strtoul(b, NULL, 0);
    if (ad > avr->ramend) return reply("err address"), 0;
    reply("peek %lu %u", ad, (unsigned)avr->data[ad]);
  } else if (!strcmp(a, "irq?")) {
    /* one line: "irq" then, per vector that ran, V:COUNT:MAX_RUN:MAX_LATENCY */
    char out[4096];
    size_t k = (size_t)snprintf(out, sizeof out, "irq");
    for (int v = 1; v < N_VEC && k < sizeof out - 64; v++)
      if (vs[v].n)
        k += (size_t)snprintf(out + k, sizeof out - k, " %d:%" PRIu64 ":%" PRIu64 ":%" PRIu64, v,
                              vs[v].n, vs[v].max_run, vs[v].max_lat);
    reply("%s", out);
  } else if (!strcmp(a, "irq_reset")) {
    for (int v = 0; v < N_VEC; v++) vs[v].n = vs[v].max_run = vs[v].max_lat = 0;
    reply("ok");
  } else if (!strcmp(a, "last_iv?")) {
    reply("last_iv %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64,
          last_iv[0], last_iv[1], last_iv[2], last_iv[3], last_iv[4], last_iv[5]);
  } else if (!strcmp(a, "sp?")) {
    reply("sp %u", (unsigned)min_sp);
  } else if (!strcmp(a, "enable_high?")) {
    reply("enable_high %" PRIu64, enable_high_cycle);
  } else if (!strcmp(a, "probe_at") && n >= 3) {
    int j = parse_joint(b);
    if (j < 0) return reply("err joint"), 0;
    pa_joint = j;
    pa_target = strtoll(c, NULL, 10);
    pa_armed = 1;
    pa_fired = 0;
    reply("ok");
  } else if (!strcmp(a, "probe_at?")) {
    if (!pa_fired)
      reply("probe_at %s", pa_armed ? "pending" : "off");
    else
      reply("probe_at fired %" PRIu64 " %" PRId64 " %" PRId64 " %" PRId64 " %" PRId64
            " %" PRId64 " %" PRId64,
            pa_cycle, pa_counts[0], pa_counts[1], pa_counts[2], pa_counts[3], pa_counts[4],
            pa_counts[5]);
  } else if (!strcmp(a, "latch?")) {
    reply("latch %" PRIu64 " %" PRIu64, probe_edge_cycle, latch_cycle);
  } else if (!strcmp(a, "latch_reset")) {
    latch_cycle = 0;
    probe_edge_cycle = 0;
    reply("ok");
  } else if (!strcmp(a, "isr?")) {
    reply("isr %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64 " %" PRIu64, isr_count,
          isr_high_cycles, isr_max, total_steps, first_step_cycle, last_step_cycle);
  } else if (!strcmp(a, "isr_reset")) {
    isr_count = isr_high_cycles = isr_max = total_steps = 0;
    first_step_cycle = last_step_cycle = 0;
    reply("ok");
  } else if (!strcmp(a, "timing?")) {
    reply("timing %" PRIu64 " %" PRIu64 " %" PRIu64, min_pulse == UINT64_MAX ? 0 : min_pulse,
          max_pulse, min_setup == UINT64_MAX ? 0 : min_setup);
  } else if (!strcmp(a, "enable?")) {
    reply("enable %d", enable_level);
  } else if (!strcmp(a, "zero")) {
    memset(count, 0, sizeof count);
    for (int j = 0; j < NJ; j++) eval_switch(j);
    reply("ok");
  } else if (!strcmp(a, "go")) {
    go = 1;
    reply("ok");
  } else if (!strcmp(a, "quit")) {
    reply("ok");
    return 1;
  } else {
    reply("err unknown command");
  }
  return 0;
}

static char inbuf[4096];
static size_t inlen;

/* Returns 1 to quit. */
static int poll_stdin(void) {
  fd_set fds;
  struct timeval tv = {0, 0};
  FD_ZERO(&fds);
  FD_SET(0, &fds);
  if (select(1, &fds, NULL, NULL, &tv) <= 0) return 0;
  ssize_t r = read(0, inbuf + inlen, sizeof inbuf - 1 - inlen);
  if (r <= 0) return 1; /* stdin closed: the test is gone */
  inlen += (size_t)r;
  char *start = inbuf, *nl;
  while ((nl = memchr(start, '\n', inlen - (size_t)(start - inbuf)))) {
    *nl = 0;
    if (command(start)) return 1;
    start = nl + 1;
  }
  inlen -= (size_t)(start - inbuf);
  memmove(inbuf, start, inlen);
  if (inlen == sizeof inbuf - 1) inlen = 0;
  return 0;
}

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s FIRMWARE.elf|- [--realtime] [--no-wait] [--bootloader HEX]\n",
            argv[0]);
    return 2;
  }
  int realtime = 0, nowait = 0;
  const char *boot_hex = NULL;
  for (int i = 2; i < argc; i++) {
    if (!strcmp(argv[i], "--realtime")) realtime = 1;
    if (!strcmp(argv[i], "--no-wait")) nowait = 1;
    if (!strcmp(argv[i], "--bootloader") && i + 1 < argc) boot_hex = argv[++i];
  }
  signal(SIGPIPE, SIG_IGN);
  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  int have_elf = strcmp(argv[1], "-") != 0; /* "-": no application, erased flash */
  if (have_elf && elf_read_firmware(argv[1], &fw) != 0) {
    fprintf(stderr, "rig: cannot read %s\n", argv[1]);
    return 2;
  }
  avr = avr_make_mcu_by_name("atmega2560");
  if (!avr) {
    fprintf(stderr, "rig: simavr has no atmega2560\n");
    return 2;
  }
  avr_init(avr);
  avr->frequency = (uint32_t)F_CPU;
  if (have_elf) avr_load_firmware(avr, &fw);
  avr->frequency = (uint32_t)F_CPU;
  avr->log = 0;
  if (boot_hex) {
    /* The Mega's stk500v2 bootloader in the boot section, started by the reset vector (the
     * BOOTRST fuse): avrdude uploads through it (simavr's self-programming), then it starts
     * the application, as on a real board after a DTR reset. */
    ihex_chunk_p ch = NULL;
    int nc = read_ihex_chunks(boot_hex, &ch);
    if (nc <= 0) {
      fprintf(stderr, "rig: cannot read %s\n", boot_hex);
      return 2;
    }
    uint32_t lo = UINT32_MAX;
    for (int i = 0; i < nc; i++) {
      if (ch[i].baseaddr + ch[i].size > avr->flashend + 1) {
        fprintf(stderr, "rig: %s does not fit the flash\n", boot_hex);
        return 2;
      }
      memcpy(avr->flash + ch[i].baseaddr, ch[i].data, ch[i].size);
      if (ch[i].baseaddr < lo) lo = ch[i].baseaddr;
    }
    free_ihex_chunks(ch);
    avr->reset_pc = lo;
    avr->pc = lo;
    avr->codeend = avr->flashend;
  }

  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

  /* uart_pty prints a banner on stdout: keep our channel clean */
  fflush(stdout);
  int saved = dup(1);
  dup2(2, 1);
  uart_pty_init(avr, &uart_pty);
  uart_pty_connect(&uart_pty, '0');
  fflush(stdout);
  dup2(saved, 1);
  close(saved);

  for (int j = 0; j < NJ; j++) {
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), j), step_cb,
                            (void *)(intptr_t)j);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), j), dir_cb,
                            (void *)(intptr_t)j);
    limit_irq[j] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('L'), j);
  }
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7), latch_cb, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 6), isr_cb, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 7), enable_cb, NULL);
  for (int v = 1; v < N_VEC; v++) {
    avr_irq_t *vi = avr_get_interrupt_irq(avr, (uint8_t)v);
    if (!vi) continue;
    avr_irq_register_notify(vi + AVR_INT_IRQ_PENDING, vec_pending_cb, (void *)(intptr_t)v);
    avr_irq_register_notify(vi + AVR_INT_IRQ_RUNNING, vec_running_cb, (void *)(intptr_t)v);
  }
  probe_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 4);
  estop_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 2);

  /* inputs start low (limits inactive, probe inactive for active-high polarity, E-stop low) */
  set_external('E', 1 << 4, 0);
  set_external('G', 1 << 2, 0);
  set_external('L', 0x3F, 0);
  avr_raise_irq(probe_irq, 0);
  avr_raise_irq(estop_irq, 0);
  for (int j = 0; j < NJ; j++) avr_raise_irq(limit_irq[j], 0);

  /* Raw mode on the pty (no echo, no line editing); the setting stays with the pty. */
  {
    int fd = open(uart_pty.pty.slavename, O_RDWR | O_NOCTTY);
    if (fd >= 0) {
      struct termios tio;
      if (tcgetattr(fd, &tio) == 0) {
        cfmakeraw(&tio);
        tcsetattr(fd, TCSANOW, &tio);
      }
      close(fd);
    }
  }
  int in = -1;
  if (!nowait) {
    in = inotify_init1(IN_NONBLOCK);
    if (in >= 0) inotify_add_watch(in, uart_pty.pty.slavename, IN_OPEN);
  }
  reply("pty %s", uart_pty.pty.slavename);
  reply("ready");
  /* Like a real Mega (DTR auto-reset), the firmware starts when the host opens the port:
   * wait until a client opens the pty (the master stops reporting POLLHUP), plus 50 ms for
   * the client to finish configuring (pyserial flushes its input right after opening).
   * "go" on the control channel starts at once. */
  if (!nowait) {
    /* (simavr's uart_pty keeps its own slave fd open, so POLLHUP cannot tell; inotify can) */
    for (;;) {
      char evbuf[512];
      if (in >= 0 && read(in, evbuf, sizeof evbuf) > 0) break;
      if (poll_stdin()) _exit(0);
      if (go) break;
      usleep(2000);
    }
    if (in >= 0) close(in);
    usleep(50000);
  }
  reply("started");
  wall_start = wall_now();
  cycle_start = avr->cycle;

  int st = cpu_Running;
  for (;;) {
    for (int i = 0; i < 4000; i++) {
      st = avr_run(avr);
      uint16_t sp = (uint16_t)(avr->data[0x5D] | (avr->data[0x5E] << 8));
      if (sp < min_sp && sp > 0x200) min_sp = sp;
      if (st == cpu_Done || st == cpu_Crashed) break;
    }
    if (st == cpu_Done || st == cpu_Crashed) {
      reply("err cpu stopped state %d", st);
      break;
    }
    if (realtime) {
      double ahead = (double)(avr->cycle - cycle_start) / (double)F_CPU - (wall_now() - wall_start);
      if (ahead > 0.002) usleep((useconds_t)(ahead * 1e6));
    }
    if (poll_stdin()) break;
  }
  fflush(stdout);
  _exit(0); /* uart_pty's thread is not joined: the pty goes away with the process */
}
