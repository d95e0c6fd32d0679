/* Cycle-exact region profiler fed by GPIOR0 marker writes (docs/architecture.md): 0x80|id opens region
 * id, id closes it. Plus the stack low-water mark, measured two ways (docs/vuno.md, Profiling). */
#ifndef VUNO_PROFILER_H
#define VUNO_PROFILER_H
#include <stdint.h>
#include <stdio.h>
#include "sim_avr.h"

#define PROF_REGIONS 128
#define PROF_PAINT 0xA5

typedef struct prof_region_t {
	uint64_t count, sum, min, max;
	uint64_t open_at;        /* total cycle of the opening write, valid when is_open */
	int is_open;
	uint64_t first_open;     /* for region 1's CPU load */
	int seen;
} prof_region_t;

typedef struct profiler_t {
	avr_t *avr;
	const uint64_t *cycle_base;   /* total cycles = *cycle_base + avr->cycle (simavr zeroes avr->cycle on reset) */
	prof_region_t r[PROF_REGIONS];
	uint64_t unmatched_closes;
	uint16_t paint_from;          /* first painted RAM address (end of .bss/heap start when known) */
	int bss_known;
	/* SP at every change of it (the SPL/SPH write hooks, profiler.c): */
	uint16_t min_sp;              /* lowest SP seen: the deepest stack byte is min_sp + 1 */
	uint16_t main_min_sp;         /* lowest SP outside interrupt handlers */
	uint16_t isr_entry_sp;        /* SP before the PC push of the interrupt being served, 0: none */
	uint16_t isr_max;             /* most bytes one interrupt (with what nests in it) put on the stack */
	uint32_t deepest_pc;          /* byte address of the instruction that moved SP to min_sp (for an
	                               * interrupt's entry: the instruction it interrupted, the return address) */
	uint32_t main_deepest_pc;     /* the same for main_min_sp (outside interrupt handlers) */
	int entering_interrupt;       /* set by the run step around avr_service_interrupts: the SP write now
	                               * is the PC push of an interrupt's entry */
	int sp_half;                  /* SPH written alone (gcc's frame move), SPL not yet: SP is in transit */
	uint64_t half_cycle;          /* avr->cycle of that SPH write */
	int low_pending;              /* SPL written, its instruction may still write SPH (a 16-bit update) */
	uint64_t low_cycle;           /* avr->cycle and PC of that SPL write */
	avr_flashaddr_t low_pc;
	/* Sleep (vuno.c sleep_to): cycles the core spent asleep (SLEEP to the end of the wake-up), in all and
	 * at region 1's first opening, so that awake_load covers the same span as cpu_load. */
	uint64_t sleep_cycles, sleep_at_first_open;
	/* --check-stack (vuno.c): the same figures tracked the other way, after every instruction (the core
	 * stepped one instruction per avr_run()), compared in the profile's "stack_check". */
	int check_on;
	struct {
		uint16_t min_sp, main_min_sp, isr_entry_sp, isr_max;
		int sp_half;
	} check;
} profiler_t;

void profiler_init(profiler_t *p, avr_t *avr, const uint64_t *cycle_base);
void profiler_paint(profiler_t *p, uint16_t from);   /* paint RAM [from, RAMEND] */
void profiler_reset_open(profiler_t *p);            /* an AVR reset abandons open regions */
/* The regions' statistics start again at `now` (count, sum, min, max, cpu_load's start); a region open now
 * stays open and counts when it closes. The stack's marks are kept. */
void profiler_reset_stats(profiler_t *p, uint64_t now);
void profiler_json(const profiler_t *p, FILE *f, uint64_t now_total);

/* The stack pointer's low-water mark, exact, whatever the firmware writes or leaves unwritten in its frames:
 * every change of SP is seen as it is made. simavr sets SP through the core's register write, which calls
 * the I/O write hooks profiler_init puts on SPL and SPH: a push, pop, call, return or an interrupt's entry
 * writes SPL and then SPH in the same instruction (a 16-bit update, complete at the SPH write); gcc moves SP
 * for a stack frame with `out SPH` ... `out SPL` (an `out SREG` between them, whose interrupt enable takes
 * effect only after the next instruction, so no interrupt can see the half-written SP): between those two
 * writes SP is neither the old nor the new value, up to 255 bytes off, and is not looked at (sp_half).
 * An interrupt's entry is told by the run step (entering_interrupt, vuno.c): from its PC push until SP is
 * back at its entry value the stack belongs to the handler: main_min_sp and isr_max give the bound "deepest
 * main-line stack + deepest interrupt", which holds even when no interrupt happened to arrive at the main
 * line's deepest point during the run.
 * No per-instruction hook is needed, so the core may run many instructions per avr_run() (vuno.c).
 * profiler_settle, after each avr_run(): an SPL written alone (SPH unchanged) is a complete SP too. */
void profiler_sp_settle(profiler_t *p);
/* --check-stack: after every avr_run() of one instruction (ran: an instruction ran from pc_before; 0 for a
 * step of a sleeping core), SP looked at after the instruction, as the profiler did before the hooks: an
 * `out SPH` (decoded at pc_before) starts a frame move that the next `out SPL` ends, skipped in between;
 * an interrupt's entry is the PC standing on a vector (1..25; 0 is the reset). */
void profiler_check_step(profiler_t *p, avr_flashaddr_t pc_before, int ran);
static inline void profiler_settle(profiler_t *p)
{
	if (p->low_pending)
		profiler_sp_settle(p);
}
#endif
