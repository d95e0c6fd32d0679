/* vuno: the virtual UNO. Runs a real AVR program (ELF or Intel HEX) on simavr's ATmega328P at 16 MHz,
 * with UART0 on a pseudo-terminal, an MPU6050 on TWI, a quadrature encoder on PD2/PD3, the motor
 * outputs (OC1A duty, DIR on PB0) readable, GPIOR0 profiling markers, optiboot, and persistent flash and
 * EEPROM. Usage and exit codes: docs/vuno.md (and `vuno --help`). */
#define _GNU_SOURCE
#include <ctype.h>
#include <errno.h>
#include <getopt.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_hex.h"
#include "sim_core.h"
#include "sim_cycle_timers.h"
#include "sim_interrupts.h"
#include "avr_ioport.h"
#include "avr_eeprom.h"
#include "avr_uart.h"
#include "eeprom_timing.h"
#include "mpu6050.h"
#include "profiler.h"
#include "pty_bridge.h"
#include "twi.h"
#include "uart_line.h"

enum {
	EXIT_OK = 0,          /* firmware stopped (sleep with interrupts off), `quit`, SIGINT/SIGTERM, stdin EOF */
	EXIT_USAGE = 1,       /* bad arguments, unreadable firmware, pty failure */
	EXIT_SIM_LIMIT = 3,   /* --max-cycles / --max-seconds reached */
	EXIT_WALL_LIMIT = 4,  /* --wall-timeout reached */
	EXIT_CRASH = 5,       /* simavr crashed the core (cpu_Crashed) */
	EXIT_BAD_ACCESS = 6,  /* invalid memory access: write/read outside RAM or to the register file */
};

#define F_CPU 16000000UL
#define BOOT_START 0x7E00
#define MCUSR_DATA 0x54
#define EXTRF 1
/* Timer1 and port B data addresses (ATmega328P). */
#define PINB 0x23
#define DDRB 0x24
#define PORTB 0x25
#define TCCR1A 0x80
#define TCCR1B 0x81
#define ICR1L 0x86
#define OCR1AL 0x88
/* Sleep mode control register: SE (bit 0) enables SLEEP, SM2:0 (bits 3:1) choose the mode (0: idle). */
#define SMCR 0x53
#define SMCR_SE 0x01

static avr_t *avr;
static pty_bridge_t pty;
static twi_t twi;
static mpu6050_t mpu;
static profiler_t prof;
static eeprom_timing_t ee_timing;
static uint64_t cycle_base;       /* cycles before the last reset: simavr zeroes avr->cycle on reset */
static volatile sig_atomic_t stop_signal;
static int bad_access, bad_opcodes;
static char bad_msg[512];

/* options */
static const char *opt_firmware, *opt_bootloader, *opt_pty, *opt_flash_file, *opt_eeprom_file, *opt_profile_json;
static int opt_lockstep, opt_control, opt_realtime, opt_quiet, opt_verbose;
static uint64_t opt_max_cycles;
static double opt_wall_timeout;
static uint8_t opt_who = 0x68, opt_imu_addr = 0x68;
static int opt_swap_encoder, opt_check_stack;

/* persistence */
static uint8_t saved_flash[32768], saved_eeprom[1024];

/* encoder */
static int64_t enc_pos, enc_target;
static uint64_t enc_interval;     /* cycles between edges of the current spread */
static int enc_timer_armed;
static avr_irq_t *enc_irq_a, *enc_irq_b;
static int last_a, last_b;  /* levels last raised on PD2 / PD3 */

static inline uint64_t total_cycles(void) { return cycle_base + avr->cycle; }

/* The core is asleep (SLEEP with SE set): ours, not simavr's state, which an interrupt raised between two
 * run steps sets back to running (avr_raise_interrupt) before the wake-up has been paid for. */
static int asleep;

/* End the current batch of instructions (vuno_run) after the one running now: for hooks inside it. */
static void batch_end(void) { avr->run_cycle_count = 0; }

static double wall_now(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* ---- logging: simavr reports bad accesses through its logger; we turn them into an exit code ---- */
static void vuno_logger(avr_t *a, const int level, const char *fmt, va_list ap)
{
	(void)a;
	char raw[512], buf[512];
	vsnprintf(raw, sizeof(raw), fmt, ap);
	/* drop simavr's terminal colour escapes */
	size_t j = 0;
	for (size_t i = 0; raw[i] && j + 1 < sizeof(buf); i++) {
		if (raw[i] == 0x1b) {
			while (raw[i] && raw[i] != 'm') i++;
			if (!raw[i]) break;
			continue;
		}
		buf[j++] = raw[i];
	}
	buf[j] = 0;
	if (strstr(fmt, "Invalid write address") || strstr(fmt, "Invalid read address")) {
		if (!bad_access) {
			bad_access = 1;
			snprintf(bad_msg, sizeof(bad_msg), "%s", buf);
		}
		if (avr)
			batch_end();   /* the run stops after this instruction */
		return;
	}
	if (strstr(fmt, "Invalid Opcode")) {
		/* Erased flash (0xFFFF) runs like this on a real chip, into the bootloader: warn a few times. */
		if (bad_opcodes++ < 3)
			fprintf(stderr, "vuno: warning: %s", buf);
		return;
	}
	if (strstr(fmt, "avr_sadly_crashed") || strstr(fmt, "%s\n") == fmt)
		return; /* the crash itself is reported by the exit path */
	if (level <= (opt_verbose ? LOG_WARNING : LOG_ERROR))
		fprintf(stderr, "vuno: simavr: %s", buf);
}

/* ---- encoder: quadrature edges on PD2 (A) and PD3 (B), spread evenly over a window ---- */
static void enc_output(void)
{
	/* Gray sequence 00 -> 10 -> 11 -> 01 (A leads B when counting up). */
	static const uint8_t a[4] = {0, 1, 1, 0}, b[4] = {0, 0, 1, 1};
	/* Raise only the channel that changes: simavr's any-change INTx fires on every raise, and a low level
	 * raised while EICRA still selects low-level mode (the reset default) starts simavr 1.6's level
	 * poll, which keeps firing INTx (and costs a timer call per cycle) until the pin goes high. The pins
	 * read 0 after reset, so 0 needs no raise. */
	unsigned s = (unsigned)(enc_pos & 3);
	if (a[s] != last_a)
		avr_raise_irq(enc_irq_a, last_a = a[s]);
	if (b[s] != last_b)
		avr_raise_irq(enc_irq_b, last_b = b[s]);
}

static avr_cycle_count_t enc_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a; (void)param;
	if (enc_pos == enc_target) {
		enc_timer_armed = 0;
		return 0;
	}
	enc_pos += enc_target > enc_pos ? 1 : -1;
	enc_output();
	if (enc_pos == enc_target) {
		enc_timer_armed = 0;
		return 0;
	}
	return when + enc_interval;
}

/* Spread the remaining edges over `window` cycles starting now. */
static void enc_schedule(uint64_t window)
{
	avr_cycle_timer_cancel(avr, enc_timer, NULL);
	enc_timer_armed = 0;
	uint64_t n = (uint64_t)llabs(enc_target - enc_pos);
	if (!n)
		return;
	enc_interval = window / (n + 1);
	if (enc_interval < 1)
		enc_interval = 1;
	avr_cycle_timer_register(avr, enc_interval, enc_timer, NULL);
	enc_timer_armed = 1;
}

/* ---- motor: OC1A duty and DIR (PB0) ---- */
static void motor_read(double *duty, int *dir)
{
	uint8_t a = avr->data[TCCR1A], b = avr->data[TCCR1B];
	unsigned wgm = ((b >> 3) & 3) << 2 | (a & 3), com = a >> 6, top = 0;
	unsigned ocr = avr->data[OCR1AL] | avr->data[OCR1AL + 1] << 8;
	unsigned icr = avr->data[ICR1L] | avr->data[ICR1L + 1] << 8;
	switch (wgm) {
	case 1: case 5: top = 0xff; break;
	case 2: case 6: top = 0x1ff; break;
	case 3: case 7: top = 0x3ff; break;
	case 8: case 10: case 14: top = icr; break;
	default: top = 0; break;
	}
	int pin_out = (avr->data[DDRB] >> 1) & 1;
	if (top && (com == 2 || com == 3) && pin_out && (b & 7)) {
		double d = (double)ocr / (double)top;
		if (d > 1.0) d = 1.0;
		*duty = com == 3 ? 1.0 - d : d;
	} else {
		/* OC1A not driven by the timer: PB1 is a plain pin (or an input): its level is the duty. */
		*duty = pin_out ? (double)((avr->data[PORTB] >> 1) & 1) : 0.0;
	}
	*dir = (avr->data[DDRB] & 1) ? (avr->data[PORTB] & 1) : 0;
}

/* ---- motor: the mean signed duty over a lockstep run (`motor mean on`) ----
 * A physics step of the host lasts a whole run; the firmware writes its duty somewhere inside it. The pins'
 * state at the end of the run is what the firmware left; what the motor saw during the run is their mean.
 * Sampled every MOTOR_SAMPLE_CYCLES (12.5 us, a quarter of the 20 kHz PWM period; a write's time is known
 * to that), starting half a period into the run, so that a run of k periods holds exactly k samples. */
#define MOTOR_SAMPLE_CYCLES 200
static int motor_mean_on;
static double motor_mean_sum;
static unsigned long motor_mean_count;

/* The pins' duty now, signed by DIR (1: +). */
static double motor_signed(void)
{
	double duty;
	int dir;
	motor_read(&duty, &dir);
	return dir ? duty : -duty;
}

static avr_cycle_count_t motor_sample(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a; (void)param;
	motor_mean_sum += motor_signed();
	motor_mean_count++;
	return when + MOTOR_SAMPLE_CYCLES;
}

/* " MEAN" for a run's reply after `motor mean on` (the samples' average, or the pins' now when the run held
 * none), else "". */
static const char *motor_mean_field(void)
{
	static char field[24];
	field[0] = 0;
	if (motor_mean_on)
		snprintf(field, sizeof(field), " %.6f",
				motor_mean_count ? motor_mean_sum / (double)motor_mean_count : motor_signed());
	return field;
}

/* ---- interrupt response: the chip takes 4 cycles to enter an ISR (datasheet "Interrupt Response Time":
 * the PC is pushed and I cleared before the vector's instruction runs); simavr 1.6 enters it in 0. Added at
 * every entry. ---- */
static void isr_entry(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	if (value)
		avr->cycle += 4;
}

static void interrupt_response_init(void)
{
	for (int i = 0; i < avr->interrupts.vector_count; i++)
		avr_irq_register_notify(avr->interrupts.vector[i]->irq + AVR_INT_IRQ_RUNNING, isr_entry, NULL);
}

/* ---- reset, as the UNO's DTR line does when a client opens the port ---- */
static void do_reset(void)
{
	uint64_t before = avr->cycle;
	avr_reset(avr);
	asleep = 0;
	if (avr->cycle < before)
		cycle_base += before - avr->cycle;
	if (opt_bootloader)
		avr->data[MCUSR_DATA] |= 1 << EXTRF;
	profiler_reset_open(&prof);
	enc_timer_armed = 0;   /* avr_reset cancelled the cycle timers */
	last_a = last_b = 0;   /* the reset cleared PIND */
	enc_output();          /* the encoder keeps its position across the AVR's reset */
	if (enc_pos != enc_target)
		enc_schedule(16000);
}

/* `run N delim`: stop early once the AVR has sent a 0x00 (frame delimiter) on the serial channel. */
static int stop_on_delim;
static uint64_t delim_mark;

static void delim_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)param;
	if (stop_on_delim && (value & 0xFF) == 0)
		batch_end();   /* run_until stops after the instruction that sent it */
}

/* ---- power cycle: the board as when this process started (a sweep reuses one vuno for many runs) ---- */
static uint8_t initial_flash[32768], initial_eeprom[1024];

static void power_cycle(void)
{
	/* The encoder back at 0 with its pins low: lowered through their IRQs (simavr filters a raise to the
	 * level an IRQ already has, so a pin left high would swallow the next rising edge); the interrupts
	 * this may flag are cleared by the reset below. */
	enc_pos = enc_target = 0;
	avr_raise_irq(enc_irq_a, 0);
	avr_raise_irq(enc_irq_b, 0);
	memcpy(avr->flash, initial_flash, sizeof(initial_flash));
	avr_eeprom_desc_t d = { .ee = initial_eeprom, .offset = 0, .size = sizeof(initial_eeprom) };
	avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
	memset(avr->data, 0, avr->ramend + 1);       /* registers, I/O and RAM as avr_init leaves them */
	profiler_paint(&prof, prof.paint_from);        /* and the stack paint, as at start */
	memset(prof.r, 0, sizeof(prof.r));
	prof.unmatched_closes = 0;
	prof.sleep_cycles = prof.sleep_at_first_open = 0;
	avr->cycle = 0;                                /* before the reset: what it schedules counts from 0 */
	cycle_base = 0;
	do_reset();                                    /* everything a reset does for the board's parts */
	avr->data[MCUSR_DATA] = opt_bootloader ? 1 << EXTRF : 1;   /* as at start: PORF, or EXTRF for optiboot */
	mpu6050_power_on(&mpu);
	mpu.who_am_i = opt_who;
	twi.stuck = 0;                                 /* the fault went with the power (mpu.fault is none) */
	memset(&twi.stats, 0, sizeof(twi.stats));
	pty.ch_in_head = pty.ch_in_len = pty.ch_out_len = pty.ch_delims = 0;
	pty.ch_delim_total = pty.ch_dropped = 0;
	stop_on_delim = 0;
	bad_opcodes = 0;
}

/* ---- persistence ---- */
static int load_file(const char *path, uint8_t *buf, size_t size)
{
	FILE *f = fopen(path, "rb");
	if (!f)
		return errno == ENOENT ? 0 : -1;
	size_t n = fread(buf, 1, size, f);
	fclose(f);
	if (n != size) {
		fprintf(stderr, "vuno: %s holds %zu bytes, expected %zu\n", path, n, size);
		return -1;
	}
	return 1;
}

static void save_file(const char *path, const uint8_t *buf, size_t size)
{
	char tmp[1100];
	snprintf(tmp, sizeof(tmp), "%s.tmp", path);
	FILE *f = fopen(tmp, "wb");
	if (!f || fwrite(buf, 1, size, f) != size || fclose(f)) {
		fprintf(stderr, "vuno: cannot write %s: %s\n", path, strerror(errno));
		return;
	}
	rename(tmp, path); /* atomic: a kill mid-save never leaves half a flash image */
}

static void eeprom_get(uint8_t *buf)
{
	avr_eeprom_desc_t d = { .ee = buf, .offset = 0, .size = 1024 };
	avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &d);
	if (d.ee != buf) /* simavr 1.6 hands back a pointer into its own buffer */
		memcpy(buf, d.ee, 1024);
}

static void persist(int force)
{
	if (opt_flash_file && (force || memcmp(saved_flash, avr->flash, sizeof(saved_flash)))) {
		memcpy(saved_flash, avr->flash, sizeof(saved_flash));
		save_file(opt_flash_file, saved_flash, sizeof(saved_flash));
	}
	if (opt_eeprom_file) {
		uint8_t cur[1024];
		eeprom_get(cur);
		if (force || memcmp(saved_eeprom, cur, sizeof(cur))) {
			memcpy(saved_eeprom, cur, sizeof(cur));
			save_file(opt_eeprom_file, saved_eeprom, sizeof(saved_eeprom));
		}
	}
}

/* ---- firmware loading ---- */
static int ends_with(const char *s, const char *suf)
{
	size_t a = strlen(s), b = strlen(suf);
	return a >= b && !strcasecmp(s + a - b, suf);
}

static int load_hex(const char *path, int is_boot)
{
	ihex_chunk_p chunks = NULL;
	int n = read_ihex_chunks(path, &chunks);
	if (n <= 0) {
		fprintf(stderr, "vuno: cannot read Intel HEX %s\n", path);
		return -1;
	}
	for (int i = 0; i < n; i++) {
		uint32_t base = chunks[i].baseaddr, size = chunks[i].size;
		if (base >= 0x810000) /* EEPROM segment of an avr-objcopy'd HEX */
			continue;
		if (base + size > avr->flashend + 1) {
			fprintf(stderr, "vuno: %s: data at 0x%05x..0x%05x runs past the end of flash (0x%05x)\n", path, base,
					base + size, avr->flashend + 1);
			free_ihex_chunks(chunks);
			return -1;
		}
		memcpy(avr->flash + base, chunks[i].data, size);
		if (!is_boot && base + size > avr->codeend)
			avr->codeend = base + size;
	}
	free_ihex_chunks(chunks);
	return 0;
}

static elf_firmware_t elf;

static int load_firmware(const char *path, uint16_t *bss_end, int *bss_known)
{
	*bss_known = 0;
	if (ends_with(path, ".hex") || ends_with(path, ".ihex"))
		return load_hex(path, 0);
	memset(&elf, 0, sizeof(elf));
	if (elf_read_firmware(path, &elf)) {
		fprintf(stderr, "vuno: cannot read ELF %s\n", path);
		return -1;
	}
	if (elf.mmcu[0] && strcmp(elf.mmcu, "atmega328p"))
		fprintf(stderr, "vuno: warning: %s declares mmcu %s; running it on an atmega328p\n", path, elf.mmcu);
	if (elf.flashbase + elf.flashsize > avr->flashend + 1) {
		fprintf(stderr, "vuno: %s is %u bytes: too big for the 32 KiB flash\n", path, elf.flashsize);
		return -1;
	}
	memcpy(avr->flash + elf.flashbase, elf.flash, elf.flashsize);
	avr->codeend = elf.flashbase + elf.flashsize;
	if (elf.eeprom && elf.eesize) {
		avr_eeprom_desc_t d = { .ee = elf.eeprom, .offset = 0, .size = elf.eesize };
		avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
	}
#if ELF_SYMBOLS
	for (uint32_t i = 0; i < elf.symbolcount; i++) {
		const avr_symbol_t *s = elf.symbol[i];
		/* Data symbols carry the 0x800000 offset of avr-ld's data segment. The end of static RAM is the
		 * highest of these: .noinit (the firmware's watchdog marker) lies after __bss_end, and a program
		 * without malloc has no __heap_start. */
		if (!strcmp(s->symbol, "__heap_start") || !strcmp(s->symbol, "_end") || !strcmp(s->symbol, "__bss_end")) {
			uint16_t a = (uint16_t)(s->addr & 0xffff);
			if (!*bss_known || a > *bss_end)
				*bss_end = a;
			*bss_known = 1;
		}
	}
#endif
	if (!*bss_known) {
		*bss_end = (uint16_t)(0x100 + elf.datasize + elf.bsssize);
		*bss_known = 1;
	}
	return 0;
}

/* ---- the main loop ---- */
static double wall_start, pace_wall0;
static uint64_t pace_cycle0;
static int pacing;
static double last_persist;
static int exit_code = -1;
static const char *exit_reason = "";
static int stdin_eof;
static double hold_until; /* free-running: the AVR is held in reset until this wall time */

static void set_exit(int code, const char *why)
{
	if (exit_code < 0) {
		exit_code = code;
		exit_reason = why;
	}
}

static void service(void)
{
	pty_bridge_service(&pty);
	static int seen_rises;
	if (pty.dtr_rises != seen_rises) {
		seen_rises = pty.dtr_rises;
		do_reset(); /* from the main loop only: avr_reset in a callback corrupts simavr's state */
		/* Free-running, hold the AVR in reset for 50 ms of wall time, as the UNO's DTR pulse and
		 * start-up delay do: the client finishes opening (pyserial flushes its input at the end of
		 * open()) before the firmware's first byte. In lockstep, time only moves on `run`; paced to the
		 * wall clock (--lockstep --realtime: the virtual bike) the hold passes inside `run` (run_until). */
		if (!opt_lockstep || opt_realtime)
			hold_until = wall_now() + 0.05;
	}
	/* Wall-clock pacing while the bootloader runs (avrdude's timeouts assume a real chip) or always
	 * with --realtime. */
	int want = opt_realtime || (opt_bootloader && avr->pc >= BOOT_START);
	double now = wall_now();
	if (want && !pacing) {
		pace_wall0 = now;
		pace_cycle0 = total_cycles();
	}
	pacing = want;
	if (pacing) {
		double ahead = (double)(total_cycles() - pace_cycle0) / avr->frequency - (now - pace_wall0);
		if (ahead > 0.0005) {
			struct timespec ts = { 0, (long)(ahead * 1e9) };
			nanosleep(&ts, NULL);
		} else if (ahead < -0.25) { /* fell far behind (host busy): do not race to catch up */
			pace_wall0 = now;
			pace_cycle0 = total_cycles();
		}
	}
	if (now - last_persist > 0.5) {
		last_persist = now;
		persist(0);
	}
	if (opt_wall_timeout > 0 && now - wall_start > opt_wall_timeout)
		set_exit(EXIT_WALL_LIMIT, "wall-clock timeout");
	if (stop_signal)
		set_exit(EXIT_OK, "signal");
}


/* ---- the run step: many instructions per call, and the chip's SLEEP ----
 * simavr 1.6 steps the core one instruction per avr_run() (its run_cycle_limit is 1 after every reset), and
 * its run step (avr_callback_run_raw) moves a sleeping core's clock to one cycle past its next cycle timer at
 * once, whatever a lockstep `run` asked for (1000 cycles when no timer is armed), and sleeps whatever SMCR.SE
 * says. Here the run step is ours (vuno_run):
 * - Awake, avr_run_one executes instructions for as long as its budget (run_cycle_count) is larger than the
 *   next instruction's cycles, no interrupt is pending and the core runs. The budget (run_budget) ends at
 *   the next cycle timer and at the end of the run, so each timer is processed after the same instruction
 *   as when stepping one instruction at a time, and an interrupt is taken after the same instruction too:
 *   the same cycles, fewer calls. What needs to see an instruction ends the batch early (the delimiter of
 *   `run N delim`, an invalid access: batch_end); the stack profiler sees SP as it is written (profiler.c).
 * - SLEEP only puts the core to sleep, and the run loop moves the time (sleep_to): to the next cycle timer (a
 *   timer's compare match or overflow, the UART's and TWI's byte times, the watchdog, the encoder's edges:
 *   nothing else changes while the core sleeps), never past the end of the run, processing each timer at
 *   its own cycle, until an interrupt wakes the core. No instruction is simulated in between: that is what
 *   makes a firmware that sleeps when idle cheap to run.
 * On the chip (datasheet "Sleep Modes", "Interrupt Response Time"): SLEEP with SE clear does nothing; with
 * SE set the core sleeps even when an interrupt is already pending (flagged while interrupts were off: it
 * wakes the core at once); an interrupt wakes it, "the MCU is halted for four cycles in addition to the
 * start-up time" (none from idle: the clock runs on), then the interrupt's response follows as usual. */
#define WAKE_CYCLES 4
#define SLEEP_OPCODE 0x9588

/* The budget of the next avr_run(): up to the next cycle timer and to avr->cycle `limit`. */
static void run_budget(avr_cycle_count_t limit)
{
	avr_cycle_count_t n = limit > avr->cycle ? limit - avr->cycle : 1;
	if (prof.check_on)
		n = 1;   /* --check-stack: one instruction per avr_run() */
	avr_cycle_timer_slot_p t = avr->cycle_timers.timer;   /* sorted: the earliest first */
	if (t) {
		avr_cycle_count_t d = t->when > avr->cycle ? t->when - avr->cycle : 1;
		if (d < n)
			n = d;
	}
	avr->run_cycle_count = n;
}

static void take_interrupt(void)
{
	profiler_settle(&prof);        /* an SPL written alone before: that SP is the interrupted program's */
	prof.entering_interrupt = 1;   /* the SP write in it is the entry's PC push */
	avr_service_interrupts(avr);
	prof.entering_interrupt = 0;
}

static void vuno_run(avr_t *a);

/* One step of a sleeping core, up to avr->cycle `limit` at most: the time to the next cycle timer (or to
 * limit), the timers due then, and the wake-up if an interrupt is pending after them. */
static int sleep_to(avr_cycle_count_t limit)
{
	avr->state = cpu_Sleeping;
	if (!avr_has_pending_interrupts(avr)) {
		avr_cycle_timer_slot_p next = avr->cycle_timers.timer;
		avr_cycle_count_t to = next && next->when < limit ? next->when : limit;
		if (to > avr->cycle) {
			prof.sleep_cycles += to - avr->cycle;
			avr->cycle = to;
		}
		avr_cycle_timer_process(avr);
		if (avr->run != vuno_run) {     /* a part wants the next run step: the watchdog's reset */
			asleep = 0;
			return avr_run(avr);
		}
		if (!avr_has_pending_interrupts(avr))
			return avr->state;          /* still asleep (a timer without an enabled interrupt) */
	}
	/* an enabled interrupt is pending: the core wakes, halted WAKE_CYCLES more, then takes it */
	asleep = 0;
	avr->state = cpu_Running;
	avr->cycle += WAKE_CYCLES;
	prof.sleep_cycles += WAKE_CYCLES;
	avr_cycle_timer_process(avr);       /* what fell due in those cycles */
	/* The SEI just before the SLEEP may still hold interrupts back "for one instruction": that one was
	 * the SLEEP. (Each call counts the hold down by one; I is set.) */
	for (int i = 0; i < 2 && avr->interrupt_state < 0; i++)
		avr_service_interrupts(avr);
	if (avr->interrupt_state)
		take_interrupt();
	return avr->state;
}

/* The run step, in place of simavr's (the same order: instructions unless asleep, the cycle timers due, at
 * most one interrupt taken), with the chip's SLEEP: see above. */
static void vuno_run(avr_t *a)
{
	avr_flashaddr_t new_pc = a->pc;
	if (a->state == cpu_Running) {
		new_pc = avr_run_one(a);
		/* a->pc is the last instruction run (avr_run_one moves it on only to run another) */
		if ((a->state == cpu_Running || a->state == cpu_Sleeping) && a->pc < a->flashend &&
				(a->flash[a->pc] | a->flash[a->pc + 1] << 8) == SLEEP_OPCODE) {
			static int warned;
			if (!a->sreg[S_I])
				a->state = cpu_Sleeping;      /* stays so: the program has stopped (exit 0, below) */
			else if (!(a->data[SMCR] & SMCR_SE))
				a->state = cpu_Running;       /* SE clear: a no-op on the chip (simavr sleeps) */
			else
				a->state = cpu_Sleeping;      /* also with an interrupt pending: it wakes at once */
			if (a->state == cpu_Sleeping && a->sreg[S_I] && (a->data[SMCR] & 0x0E) && !warned) {
				warned = 1;
				fprintf(stderr, "vuno: warning: sleep mode %u (SMCR 0x%02x) is run as idle: the timers, UART "
						"and TWI keep running\n", (a->data[SMCR] >> 1) & 7, a->data[SMCR]);
			}
		}
	}
	avr_cycle_timer_process(a);
	a->pc = new_pc;
	if (a->state == cpu_Sleeping) {
		if (!a->sreg[S_I])
			a->state = cpu_Done;   /* asleep with interrupts off: nothing can wake it (the vuno's stop) */
		else
			asleep = 1;            /* run_until moves the time (sleep_to) */
		return;
	}
	if (a->interrupt_state)
		take_interrupt();
}

/* Run until total cycle `target` (or an exit condition). Services the pty every `chunk` cycles. */
static void run_until(uint64_t target)
{
	const uint64_t chunk = 16000; /* 1 ms of AVR time */
	while (exit_code < 0 && total_cycles() < target) {
		if (stop_on_delim && pty.ch_delim_total != delim_mark)
			break;
		uint64_t end = total_cycles() + chunk;
		if (end > target)
			end = target;
		if (opt_max_cycles && end > opt_max_cycles)
			end = opt_max_cycles;
		if (opt_lockstep && wall_now() < hold_until) {
			/* paced lockstep, the AVR held in reset after a port open: time passes, nothing runs, nothing
			 * is received */
			cycle_base += end - total_cycles();
			pty.in_len = pty.in_head = 0;
			uart_line_flush();
			service();
			continue;
		}
		while (total_cycles() < end) {
			uint64_t before = avr->cycle;
			avr_flashaddr_t pc_before = avr->pc;
			int st, ran = !asleep;
			if (asleep) {
				st = sleep_to(end - cycle_base);
			} else {
				run_budget(end - cycle_base);
				st = avr_run(avr);
			}
			profiler_settle(&prof);
			if (prof.check_on)
				profiler_check_step(&prof, pc_before, ran);
			if (avr->cycle < before) /* the watchdog reset the core (and its cycle counter) */
				cycle_base += before;
			if (st == cpu_Done) {
				set_exit(EXIT_OK, "firmware stopped (sleep with interrupts disabled)");
				break;
			}
			if (bad_access) {
				set_exit(EXIT_BAD_ACCESS, "invalid memory access");
				break;
			}
			if (st == cpu_Crashed) {
				set_exit(EXIT_CRASH, "AVR crashed");
				break;
			}
			if (stop_on_delim && pty.ch_delim_total != delim_mark)
				break;
		}
		if (opt_max_cycles && total_cycles() >= opt_max_cycles)
			set_exit(EXIT_SIM_LIMIT, "simulated-time limit");
		service();
	}
}

/* ---- the command channel (stdin lines, one reply line each on stdout) ---- */
static void reply(const char *fmt, ...)
{
	va_list ap;
	va_start(ap, fmt);
	vfprintf(stdout, fmt, ap);
	va_end(ap);
	fputc('\n', stdout);
	fflush(stdout);
}

/* ---- lockstep: running, the serial channel's bytes, and `step` (one round trip per physics step) ---- */

/* `run N [delim]`: run at least n cycles (delim: stop after the instruction that sends a 0x00 on the serial
 * channel). NULL, or why the run cannot be done. */
static const char *lockstep_run(unsigned long long n, int delim)
{
	if (delim && !pty.channel)
		return "run N delim needs the serial channel (serial on)";
	if (!opt_lockstep)
		return "run is a lockstep command (start with --lockstep)";
	if (enc_pos != enc_target && !enc_timer_armed)
		enc_schedule(n);
	stop_on_delim = delim;
	delim_mark = pty.ch_delim_total;
	motor_mean_sum = 0.0;
	motor_mean_count = 0;
	if (motor_mean_on)
		avr_cycle_timer_register(avr, n < MOTOR_SAMPLE_CYCLES ? n / 2 + 1 : MOTOR_SAMPLE_CYCLES / 2, motor_sample, NULL);
	run_until(total_cycles() + n);
	avr_cycle_timer_cancel(avr, motor_sample, NULL);
	stop_on_delim = 0;
	return NULL;
}

static int hex_nibble(int c)
{
	if (c >= '0' && c <= '9') return c - '0';
	if (c >= 'a' && c <= 'f') return c - 'a' + 10;
	if (c >= 'A' && c <= 'F') return c - 'A' + 10;
	return -1;
}

/* Queue the bytes of a hex string for UART0 RX at this cycle (`serial send HEX`). NULL, or what is wrong. */
static const char *serial_queue_hex(const char *hex)
{
	static char err[80];
	size_t len = strlen(hex);
	uint8_t buf[2000];
	if (len % 2 || len / 2 > sizeof(buf))
		return "serial send needs an even number of hex digits (at most 2000 bytes)";
	for (size_t i = 0; i < len / 2; i++) {
		int hi = hex_nibble((unsigned char)hex[2 * i]), lo = hex_nibble((unsigned char)hex[2 * i + 1]);
		if (hi < 0 || lo < 0) {
			snprintf(err, sizeof(err), "serial send: not hex at offset %zu", 2 * i);
			return err;
		}
		buf[i] = (uint8_t)(hi << 4 | lo);
	}
	if (pty_bridge_channel_send(&pty, buf, len / 2))
		return "serial send: input queue full (4096 bytes)";
	return NULL;
}

/* `HEX|- DELIM_CYCLES|- DROPPED`: what the AVR sent on the serial channel since the last take, the cycle of
 * each 0x00 in it, and the bytes dropped so far; the captured output is cleared. */
static const char *serial_take(void)
{
	static const char digits[] = "0123456789abcdef";
	static char out[2 * sizeof(pty.ch_out) + 21 * 512 + 64];
	size_t o = 0;
	if (!pty.ch_out_len)
		out[o++] = '-';
	for (size_t i = 0; i < pty.ch_out_len; i++) {
		out[o++] = digits[pty.ch_out[i] >> 4];
		out[o++] = digits[pty.ch_out[i] & 15];
	}
	out[o++] = ' ';
	if (!pty.ch_delims)
		out[o++] = '-';
	for (size_t i = 0; i < pty.ch_delims; i++)
		o += (size_t)sprintf(out + o, i ? ",%llu" : "%llu", (unsigned long long)pty.ch_delim_cycle[i]);
	sprintf(out + o, " %llu", (unsigned long long)pty.ch_dropped);
	pty.ch_out_len = 0;
	pty.ch_delims = 0;
	return out;
}

/* `step N [imu AX AY AZ T GX GY GZ] [enc COUNT] [send HEX] [delim]`: the batched lockstep command, one line
 * and one reply per physics step instead of one per action: set the MPU6050 sample, move the encoder (its
 * edges spread over this run), queue serial bytes at this cycle, run N cycles (or to the first 0x00 sent),
 * and report the motor pins with the serial output:
 * `ok CYCLES DUTY DIR ENC EXIT HEX|- DELIM_CYCLES|- DROPPED [MEAN]` (the three `- - 0` without `serial on`;
 * MEAN after `motor mean on`, as `run`'s).
 * Each part does exactly what its own command does (serial send, imu, enc, run, serial recv); nothing is
 * done unless every part is valid. */
static void step_command(char **save)
{
	char *a = strtok_r(NULL, " \t\r\n", save), *endp = NULL;
	unsigned long long n = a ? strtoull(a, &endp, 10) : 0;
	if (!a || *endp || !n) {
		reply("err step needs a positive cycle count: step N [imu AX AY AZ T GX GY GZ] [enc COUNT] [send HEX] [delim]");
		return;
	}
	int16_t imu[7];
	int have_imu = 0, have_enc = 0, delim = 0;
	long long enc = 0;
	const char *hex = NULL;
	for (char *w = strtok_r(NULL, " \t\r\n", save); w; w = strtok_r(NULL, " \t\r\n", save)) {
		if (!strcmp(w, "imu")) {
			for (int i = 0; i < 7; i++) {
				char *v = strtok_r(NULL, " \t\r\n", save);
				long x = v ? strtol(v, &endp, 10) : 0;
				if (!v || *endp || x < -32768 || x > 32767) {
					reply("err step: imu needs 7 int16 values: ax ay az temp gx gy gz");
					return;
				}
				imu[i] = (int16_t)x;
			}
			have_imu = 1;
		} else if (!strcmp(w, "enc")) {
			char *v = strtok_r(NULL, " \t\r\n", save);
			enc = v ? strtoll(v, &endp, 10) : 0;
			if (!v || *endp) {
				reply("err step: enc needs a count");
				return;
			}
			have_enc = 1;
		} else if (!strcmp(w, "send")) {
			hex = strtok_r(NULL, " \t\r\n", save);
			if (!hex) {
				reply("err step: send needs hex bytes");
				return;
			}
			if (!pty.channel) {
				reply("err step: send needs the serial channel (serial on)");
				return;
			}
		} else if (!strcmp(w, "delim")) {
			delim = 1;
		} else {
			reply("err step: unknown part %s (imu, enc, send, delim)", w);
			return;
		}
	}
	if (delim && !pty.channel) {
		reply("err step: delim needs the serial channel (serial on)");
		return;
	}
	if (!opt_lockstep) {
		reply("err step is a lockstep command (start with --lockstep)");
		return;
	}
	if (hex) {   /* first: a refused queue leaves everything as it was (no AVR cycle passes until the run) */
		const char *err = serial_queue_hex(hex);
		if (err) {
			reply("err step: %s", err);
			return;
		}
	}
	if (have_imu)
		mpu6050_set_sample(&mpu, imu);
	if (have_enc) {
		enc_target = enc;
		avr_cycle_timer_cancel(avr, enc_timer, NULL);   /* as `enc` in lockstep: spread over this run */
		enc_timer_armed = 0;
	}
	lockstep_run(n, delim);
	double duty;
	int dir;
	motor_read(&duty, &dir);
	reply("ok %llu %.6f %d %lld %d %s%s", (unsigned long long)total_cycles(), duty, dir, (long long)enc_pos,
			exit_code < 0 ? -1 : exit_code, pty.channel ? serial_take() : "- - 0", motor_mean_field());
}

static void command(char *line)
{
	char *save = NULL, *cmd = strtok_r(line, " \t\r\n", &save);
	if (!cmd)
		return;
	if (!strcmp(cmd, "run")) {
		char *a = strtok_r(NULL, " \t\r\n", &save);
		char *endp = NULL;
		unsigned long long n = a ? strtoull(a, &endp, 10) : 0;
		char *flag = strtok_r(NULL, " \t\r\n", &save);
		if (!a || *endp || !n || (flag && strcmp(flag, "delim"))) {
			reply("err run needs a positive cycle count (and optionally `delim`)");
			return;
		}
		const char *err = lockstep_run(n, flag != NULL);
		if (err) {
			reply("err %s", err);
			return;
		}
		double duty;
		int dir;
		motor_read(&duty, &dir);
		reply("ok %llu %.6f %d %lld %d%s", (unsigned long long)total_cycles(), duty, dir, (long long)enc_pos,
				exit_code < 0 ? -1 : exit_code, motor_mean_field());
	} else if (!strcmp(cmd, "step")) {
		step_command(&save);
	} else if (!strcmp(cmd, "imu")) {
		int16_t v[7];
		for (int i = 0; i < 7; i++) {
			char *a = strtok_r(NULL, " \t\r\n", &save), *endp = NULL;
			long x = a ? strtol(a, &endp, 10) : 0;
			if (!a || *endp || x < -32768 || x > 32767) {
				reply("err imu needs 7 int16 values: ax ay az temp gx gy gz");
				return;
			}
			v[i] = (int16_t)x;
		}
		mpu6050_set_sample(&mpu, v);
		reply("ok");
	} else if (!strcmp(cmd, "enc")) {
		char *a = strtok_r(NULL, " \t\r\n", &save), *w = strtok_r(NULL, " \t\r\n", &save), *endp = NULL;
		long long c = a ? strtoll(a, &endp, 10) : 0;
		if (!a || *endp) {
			reply("err enc needs a count");
			return;
		}
		enc_target = c;
		unsigned long long window = w ? strtoull(w, NULL, 10) : 0;
		/* In lockstep the edges spread over the next `run`; otherwise over `window` (default 1 ms). */
		if (window || !opt_lockstep)
			enc_schedule(window ? window : 16000);
		else {
			avr_cycle_timer_cancel(avr, enc_timer, NULL);
			enc_timer_armed = 0;
		}
		reply("ok");
	} else if (!strcmp(cmd, "motor")) {
		char *what = strtok_r(NULL, " \t\r\n", &save);
		if (what) {   /* `motor mean on|off`: `run` and `step` replies carry the run's mean signed duty */
			char *v = strtok_r(NULL, " \t\r\n", &save);
			if (strcmp(what, "mean") || !v || (strcmp(v, "on") && strcmp(v, "off"))) {
				reply("err motor takes no argument, or `mean on` / `mean off`");
				return;
			}
			motor_mean_on = !strcmp(v, "on");
			reply("ok");
			return;
		}
		double duty;
		int dir;
		motor_read(&duty, &dir);
		reply("ok %.6f %d %u %u %u %u", duty, dir, avr->data[OCR1AL] | avr->data[OCR1AL + 1] << 8,
				avr->data[ICR1L] | avr->data[ICR1L + 1] << 8, avr->data[TCCR1A], avr->data[TCCR1B]);
	} else if (!strcmp(cmd, "cycles")) {
		reply("ok %llu", (unsigned long long)total_cycles());
	} else if (!strcmp(cmd, "profile")) {
		char *what = strtok_r(NULL, " \t\r\n", &save);
		if (what && !strcmp(what, "reset")) {   /* statistics of a window: from now (the stack's paint kept) */
			profiler_reset_stats(&prof, total_cycles());
			reply("ok");
			return;
		}
		if (what) {
			reply("err profile | profile reset");
			return;
		}
		fputs("ok ", stdout);
		profiler_json(&prof, stdout, total_cycles());
		reply("");
	} else if (!strcmp(cmd, "mpu")) {
		char *what = strtok_r(NULL, " \t\r\n", &save), *val = strtok_r(NULL, " \t\r\n", &save);
		if (what && val && !strcmp(what, "who")) {
			mpu.who_am_i = (uint8_t)strtoul(val, NULL, 0);
			reply("ok");
		} else if (what && val && !strcmp(what, "fault")) {
			if (!strcmp(val, "none")) mpu.fault = MPU_FAULT_NONE;
			else if (!strcmp(val, "absent")) mpu.fault = MPU_FAULT_ABSENT;
			else if (!strcmp(val, "frozen")) mpu.fault = MPU_FAULT_FROZEN;
			else if (!strcmp(val, "stuck")) mpu.fault = MPU_FAULT_STUCK;
			else { reply("err mpu fault is none, absent, frozen or stuck"); return; }
			twi.stuck = mpu.fault == MPU_FAULT_STUCK; /* it holds SCL low: no bus operation ends */
			reply("ok");
		} else if (what && !strcmp(what, "regs")) {
			reply("ok %u %u %u %u %u %lu %lu", mpu.regs[MPU_REG_PWR_MGMT_1], mpu.regs[MPU_REG_CONFIG],
					mpu.regs[MPU_REG_GYRO_CONFIG], mpu.regs[MPU_REG_ACCEL_CONFIG], mpu.regs[MPU_REG_SMPLRT_DIV],
					(unsigned long)mpu.transactions, (unsigned long)mpu.bursts);
		} else
			reply("err mpu who VALUE | mpu fault none|absent|frozen|stuck | mpu regs");
	} else if (!strcmp(cmd, "twi")) {
		/* ok TRANSACTIONS BYTES NACKS BUS HELD LAST_BUS LAST_HELD LAST_CYCLES SCL_PERIOD (cycles) */
		const twi_stats_t *st = &twi.stats;
		reply("ok %llu %llu %llu %llu %llu %llu %llu %llu %u", (unsigned long long)st->transactions,
				(unsigned long long)st->bytes, (unsigned long long)st->nacks, (unsigned long long)st->bus_cycles,
				(unsigned long long)st->held_cycles, (unsigned long long)st->last_bus,
				(unsigned long long)st->last_held, (unsigned long long)st->last_cycles, twi_scl_period(&twi));
	} else if (!strcmp(cmd, "uart")) {
		char *what = strtok_r(NULL, " \t\r\n", &save), *arg = strtok_r(NULL, " \t\r\n", &save);
		if (what && !strcmp(what, "tap")) {
			/* `uart tap on|off`; `uart tap`: ok OUT|- IN|- DROPPED, the pty's traffic since the last call */
			if (arg && (!strcmp(arg, "on") || !strcmp(arg, "off"))) {
				pty.tap = !strcmp(arg, "on");
				pty.tap_out_len = pty.tap_in_len = 0;
				reply("ok");
				return;
			}
			if (arg || !pty.tap) {
				reply("err uart tap on|off, then uart tap");
				return;
			}
			static char out[2 * (sizeof(pty.tap_out) + sizeof(pty.tap_in)) + 64];
			size_t o = 0;
			const uint8_t *bufs[2] = { pty.tap_out, pty.tap_in };
			size_t lens[2] = { pty.tap_out_len, pty.tap_in_len };
			for (int d = 0; d < 2; d++) {
				if (!lens[d])
					out[o++] = '-';
				for (size_t i = 0; i < lens[d]; i++)
					o += (size_t)sprintf(out + o, "%02x", bufs[d][i]);
				out[o++] = ' ';
			}
			out[o] = 0;
			reply("ok %s%llu", out, (unsigned long long)pty.tap_dropped);
			pty.tap_out_len = pty.tap_in_len = 0;
			return;
		}
		if (what) {
			reply("err uart | uart tap on|off | uart tap");
			return;
		}
		reply("ok %d %lu %llu %llu %llu %llu", pty.connected, pty_bridge_firmware_baud(avr),
				(unsigned long long)pty.bytes_to_client, (unsigned long long)pty.bytes_from_client,
				(unsigned long long)pty.bytes_dropped, (unsigned long long)uart_line_overruns());
	} else if (!strcmp(cmd, "serial")) {
		/* The simulated-time serial channel (docs/vuno.md): `serial on`, `serial send HEX`, `serial recv`. */
		char *what = strtok_r(NULL, " \t\r\n", &save), *arg = strtok_r(NULL, " \t\r\n", &save);
		if (what && !strcmp(what, "on")) {
			pty.channel = 1;
			reply("ok");
		} else if (what && !strcmp(what, "send") && arg && pty.channel) {
			const char *err = serial_queue_hex(arg);
			if (err) {
				reply("err %s", err);
				return;
			}
			reply("ok %llu", (unsigned long long)total_cycles());
		} else if (what && !strcmp(what, "recv") && pty.channel) {
			/* ok HEX|- DELIM_CYCLES|- DROPPED: what the AVR sent since the last recv, and the cycle of each 0x00 */
			reply("ok %s", serial_take());
		} else
			reply("err serial on | serial send HEX | serial recv (after serial on)");
	} else if (!strcmp(cmd, "peek")) {
		/* peek ADDR N: N bytes of data memory (RAM or I/O) as hex, for tests and debugging */
		char *a = strtok_r(NULL, " \t\r\n", &save), *b = strtok_r(NULL, " \t\r\n", &save);
		unsigned long addr = a ? strtoul(a, NULL, 0) : 0, n = b ? strtoul(b, NULL, 0) : 1;
		if (!a || n == 0 || n > 256 || addr + n > (unsigned long)avr->ramend + 1) {
			reply("err peek ADDR N: N in 1..256 within data memory");
			return;
		}
		char out[600];
		for (unsigned long i = 0; i < n; i++)
			sprintf(out + 2 * i, "%02x", avr->data[addr + i]);
		reply("ok %s", out);
	} else if (!strcmp(cmd, "reset")) {
		do_reset();
		reply("ok");
	} else if (!strcmp(cmd, "power-cycle")) {
		if (opt_flash_file || opt_eeprom_file) {
			reply("err power-cycle restores the flash and EEPROM of the start: not with --flash-file/--eeprom-file");
			return;
		}
		power_cycle();
		reply("ok");
	} else if (!strcmp(cmd, "quit")) {
		reply("ok");
		set_exit(EXIT_OK, "quit command");
	} else
		reply("err unknown command %s", cmd);
}

static char cmdbuf[4096];
static size_t cmdlen;

/* Read what stdin has and run complete lines. Blocking in lockstep mode. */
static void read_commands(int block)
{
	struct pollfd p = { .fd = 0, .events = POLLIN };
	if (!block && poll(&p, 1, 0) <= 0)
		return;
	ssize_t n = read(0, cmdbuf + cmdlen, sizeof(cmdbuf) - 1 - cmdlen);
	if (n <= 0) {
		if (n == 0 || (errno != EINTR && errno != EAGAIN))
			stdin_eof = 1;
		return;
	}
	cmdlen += (size_t)n;
	char *nl;
	while (exit_code < 0 && (nl = memchr(cmdbuf, '\n', cmdlen))) {
		*nl = 0;
		size_t used = (size_t)(nl - cmdbuf) + 1;
		char line[4096];
		memcpy(line, cmdbuf, used);
		memmove(cmdbuf, cmdbuf + used, cmdlen - used);
		cmdlen -= used;
		command(line);
	}
	if (cmdlen == sizeof(cmdbuf) - 1) {
		reply("err command line too long");
		cmdlen = 0;
	}
}

static void on_signal(int s) { (void)s; stop_signal = 1; }
static void no_sleep(avr_t *a, avr_cycle_count_t howlong) { (void)a; (void)howlong; }

static void usage(FILE *f)
{
	fprintf(f,
		"usage: vuno [options] [FIRMWARE.elf|FIRMWARE.hex]\n"
		"  Runs FIRMWARE on a simulated ATmega328P at 16 MHz; UART0 on a new pseudo-terminal whose path is\n"
		"  printed as the first line on stdout. A client opening it resets the AVR (the UNO's DTR reset)\n"
		"  unless the previous client closed it with HUPCL cleared (DTR kept asserted).\n"
		"  --bootloader HEX     load HEX (optiboot) at 0x7E00 and boot into it with MCUSR=EXTRF\n"
		"  --pty PATH           also make PATH a symlink to the pty (removed at exit)\n"
		"  --flash-file F       load flash from F at start (if it exists), save it at exit and on change\n"
		"  --eeprom-file F      the same for the 1 KiB EEPROM\n"
		"  --lockstep           time advances only by `run N` commands on stdin (see docs/vuno.md)\n"
		"  --control            free-running, but stdin commands (imu, enc, motor, profile...) are served;\n"
		"                       the end of stdin ends the run (as in --lockstep)\n"
		"  --realtime           pace simulated time to the wall clock (always on while in the bootloader)\n"
		"  --max-cycles N, --max-seconds S   simulated-time limit (exit 3)\n"
		"  --wall-timeout S     wall-clock limit (exit 4)\n"
		"  --profile-json F     write the region profile and stack high-water mark to F at exit\n"
		"  --check-stack        step one instruction at a time and track SP also after every instruction (the\n"
		"                       second method): the profile's stack_check beside stack; slower\n"
		"  --who-am-i V         the MPU6050's WHO_AM_I (default 0x68; clones 0x98, 0x70)\n"
		"  --imu-address A      the MPU6050's 7-bit bus address (default 0x68; 0x69 with AD0 high)\n"
		"  --swap-encoder       the encoder's A and B wires swapped (A on PD3, B on PD2)\n"
		"  --quiet              no summary line at exit\n"
		"  --verbose            also show simavr's warnings (not only its errors)\n"
		"exit codes: 0 stopped/quit/signal, 1 usage or load error, 3 simulated-time limit, 4 wall timeout,\n"
		"            5 AVR crash, 6 invalid memory access\n");
}

int main(int argc, char **argv)
{
	static const struct option longopts[] = {
		{"firmware", required_argument, 0, 'f'}, {"bootloader", required_argument, 0, 'b'},
		{"pty", required_argument, 0, 'p'}, {"flash-file", required_argument, 0, 'F'},
		{"eeprom-file", required_argument, 0, 'E'}, {"lockstep", no_argument, 0, 'l'},
		{"control", no_argument, 0, 'c'}, {"realtime", no_argument, 0, 'r'},
		{"max-cycles", required_argument, 0, 'm'}, {"max-seconds", required_argument, 0, 's'},
		{"wall-timeout", required_argument, 0, 'w'}, {"profile-json", required_argument, 0, 'j'},
		{"check-stack", no_argument, 0, 'K'},
		{"who-am-i", required_argument, 0, 'W'}, {"imu-address", required_argument, 0, 'A'},
		{"swap-encoder", no_argument, 0, 'S'}, {"quiet", no_argument, 0, 'q'}, {"verbose", no_argument, 0, 'v'},
		{"help", no_argument, 0, 'h'}, {0, 0, 0, 0},
	};
	int c;
	char *endp;
	while ((c = getopt_long(argc, argv, "h", longopts, NULL)) != -1) {
		switch (c) {
		case 'f': opt_firmware = optarg; break;
		case 'b': opt_bootloader = optarg; break;
		case 'p': opt_pty = optarg; break;
		case 'F': opt_flash_file = optarg; break;
		case 'E': opt_eeprom_file = optarg; break;
		case 'l': opt_lockstep = 1; break;
		case 'c': opt_control = 1; break;
		case 'r': opt_realtime = 1; break;
		case 'q': opt_quiet = 1; break;
		case 'v': opt_verbose = 1; break;
		case 'm':
			opt_max_cycles = strtoull(optarg, &endp, 10);
			if (*endp || !opt_max_cycles) { fprintf(stderr, "vuno: --max-cycles needs a positive integer\n"); return EXIT_USAGE; }
			break;
		case 's': {
			double s = strtod(optarg, &endp);
			if (*endp || !(s > 0)) { fprintf(stderr, "vuno: --max-seconds needs a positive number\n"); return EXIT_USAGE; }
			opt_max_cycles = (uint64_t)(s * F_CPU + 0.5);
			break;
		}
		case 'w':
			opt_wall_timeout = strtod(optarg, &endp);
			if (*endp || !(opt_wall_timeout > 0)) { fprintf(stderr, "vuno: --wall-timeout needs a positive number\n"); return EXIT_USAGE; }
			break;
		case 'j': opt_profile_json = optarg; break;
		case 'K': opt_check_stack = 1; break;
		case 'W': opt_who = (uint8_t)strtoul(optarg, NULL, 0); break;
		case 'A': {
			unsigned long a = strtoul(optarg, &endp, 0);
			if (*endp || a < 0x08 || a > 0x77) { fprintf(stderr, "vuno: --imu-address needs a 7-bit address 0x08..0x77\n"); return EXIT_USAGE; }
			opt_imu_addr = (uint8_t)a;
			break;
		}
		case 'S': opt_swap_encoder = 1; break;
		case 'h': usage(stdout); return EXIT_OK;
		default: usage(stderr); return EXIT_USAGE;
		}
	}
	if (optind < argc) {
		if (opt_firmware || optind + 1 < argc) { usage(stderr); return EXIT_USAGE; }
		opt_firmware = argv[optind];
	}
	if (!opt_firmware && !opt_bootloader && !opt_flash_file) {
		fprintf(stderr, "vuno: nothing to run: give a firmware, --bootloader or --flash-file\n");
		return EXIT_USAGE;
	}
	if (opt_firmware && access(opt_firmware, R_OK)) {
		fprintf(stderr, "vuno: cannot read firmware %s: %s\n", opt_firmware, strerror(errno));
		return EXIT_USAGE;
	}
	if (opt_bootloader && access(opt_bootloader, R_OK)) {
		fprintf(stderr, "vuno: cannot read bootloader %s: %s\n", opt_bootloader, strerror(errno));
		return EXIT_USAGE;
	}

	avr_global_logger_set(vuno_logger);
	avr = avr_make_mcu_by_name("atmega328p");
	if (!avr) { fprintf(stderr, "vuno: simavr has no atmega328p core\n"); return EXIT_USAGE; }
	avr_init(avr);
	avr->frequency = F_CPU;
	avr->log = LOG_WARNING;
	avr->gdb_port = 0;        /* a crash must end the run, not wait for gdb */
	avr->sleep = no_sleep;    /* simavr's raw sleep usleeps; we pace ourselves (or not at all) */
	avr->run = vuno_run;      /* our run step: the chip's SLEEP, time moved by run_until (sleep_to) */
	memset(avr->flash, 0xff, avr->flashend + 1);
	avr->codeend = 0;

	/* Flash: the persisted image first, then a given firmware programmed over it (like an ISP). */
	if (opt_flash_file) {
		int r = load_file(opt_flash_file, avr->flash, avr->flashend + 1);
		if (r < 0) return EXIT_USAGE;
		if (r > 0) avr->codeend = avr->flashend;
	}
	uint16_t bss_end = 0x100;
	int bss_known = 0;
	if (opt_firmware && load_firmware(opt_firmware, &bss_end, &bss_known))
		return EXIT_USAGE;
	if (opt_bootloader) {
		if (load_hex(opt_bootloader, 1)) return EXIT_USAGE;
		avr->codeend = avr->flashend; /* the bootloader writes the whole application section */
		avr->reset_pc = BOOT_START;   /* simavr ignores the BOOTRST fuse */
		avr->pc = BOOT_START;
		avr->data[MCUSR_DATA] = 1 << EXTRF; /* optiboot stays only after an external reset */
	}
	if (opt_eeprom_file) {
		uint8_t ee[1024];
		int r = load_file(opt_eeprom_file, ee, sizeof(ee));
		if (r < 0) return EXIT_USAGE;
		if (r > 0) {
			avr_eeprom_desc_t d = { .ee = ee, .offset = 0, .size = sizeof(ee) };
			avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
		}
	}
	memcpy(saved_flash, avr->flash, sizeof(saved_flash));
	eeprom_get(saved_eeprom);
	memcpy(initial_flash, saved_flash, sizeof(initial_flash));
	memcpy(initial_eeprom, saved_eeprom, sizeof(initial_eeprom));

	/* The chip's TWI and UART timing in place of simavr 1.6's (docs/vuno.md "Timing as on the chip"). */
	twi_init(&twi, avr);
	if (uart_line_init(avr))
		return EXIT_USAGE;
	mpu6050_init(&mpu, opt_imu_addr);
	mpu.who_am_i = opt_who;
	twi_attach(&twi, &mpu.slave);
	interrupt_response_init(); /* after every vector (ours too) is registered */
	eeprom_timing_attach(avr, &ee_timing);   /* EEPE busy for 3.4 ms per byte, as on the chip */
	profiler_init(&prof, avr, &cycle_base);
	prof.check_on = opt_check_stack;
	prof.bss_known = bss_known;
	/* With a HEX we do not know where .bss ends: paint from the start of RAM (crt0 overwrites .data
	 * and .bss, the stack scan stops at the first untouched run anyway). */
	profiler_paint(&prof, bss_known ? bss_end : 0x100);
	/* A on PD2, B on PD3; --swap-encoder wires them the other way round (the reverse Gray sequence) */
	enc_irq_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), opt_swap_encoder ? 3 : 2);
	enc_irq_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), opt_swap_encoder ? 2 : 3);
	enc_output();

	if (pty_bridge_open(&pty, avr, opt_pty))
		return EXIT_USAGE;
	pty.clock = total_cycles;
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), delim_out_hook, NULL);
	printf("%s\n", pty.slave_path);
	fflush(stdout);

	signal(SIGINT, on_signal);
	signal(SIGTERM, on_signal);
	signal(SIGPIPE, SIG_IGN);
	wall_start = last_persist = wall_now();

	if (opt_lockstep) {
		while (exit_code < 0 && !stdin_eof) {
			read_commands(1);
			service();
		}
		if (exit_code < 0)
			set_exit(stop_signal ? EXIT_OK : EXIT_OK, stop_signal ? "signal" : "end of commands");
	} else {
		while (exit_code < 0) {
			if (wall_now() < hold_until) {
				struct timespec ts = { 0, 1000000 };
				nanosleep(&ts, NULL);
				service();
				pty.in_len = pty.in_head = 0; /* a chip in reset receives nothing */
				uart_line_flush();
				if (opt_control && !stdin_eof)
					read_commands(0);
				continue;
			}
			run_until(total_cycles() + 16000);
			if (opt_control && !stdin_eof)
				read_commands(0);
			if (stop_signal) /* a signal first: its stdin closing behind it is the same stop */
				set_exit(EXIT_OK, "signal");
			if (opt_control && stdin_eof) /* whoever held our stdin is gone: do not run on, orphaned */
				set_exit(EXIT_OK, "end of commands");
		}
	}

	persist(0);
	if (exit_code == EXIT_BAD_ACCESS)
		fprintf(stderr, "vuno: invalid memory access by the AVR at cycle %llu: %s", (unsigned long long)total_cycles(), bad_msg);
	if (exit_code == EXIT_CRASH)
		fprintf(stderr, "vuno: the AVR crashed at cycle %llu, PC=0x%04x\n", (unsigned long long)total_cycles(), avr->pc);
	if (opt_profile_json) {
		FILE *f = fopen(opt_profile_json, "w");
		if (f) {
			profiler_json(&prof, f, total_cycles());
			fputc('\n', f);
			fclose(f);
		} else
			fprintf(stderr, "vuno: cannot write %s: %s\n", opt_profile_json, strerror(errno));
	}
	double wall = wall_now() - wall_start, sim = (double)total_cycles() / avr->frequency;
	if (!opt_quiet)
		fprintf(stderr, "vuno: exit %d (%s): %llu cycles = %.3f s simulated in %.3f s wall (%.2fx real time)\n",
				exit_code, exit_reason, (unsigned long long)total_cycles(), sim, wall, wall > 0 ? sim / wall : 0.0);
	pty_bridge_close(&pty);
	return exit_code;
}
