/* Cycle-exact region profiler fed by GPIOR0 marker writes (docs/architecture.md): 0x80|id opens region
 * id, id closes it. Plus the stack low-water mark, measured two ways (docs/vuno.md, Profiling). */
#ifndef VUNO_PROFILER_H
#define VUNO_PROFILER_H
#include <stdint.h>
#include <stdio.h>
#include "sim_avr.h"

#define PROF_REGIONS 128
#define PROF_PAINT 0xA5
#define PROF_VECTORS_END (26 * 4)   /* ATmega328P: 26 vectors of 4 bytes (jmp) from address 0 */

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
	/* SP after every instruction (profiler_track_sp): */
	uint16_t min_sp;              /* lowest SP seen: the deepest stack byte is min_sp + 1 */
	uint16_t main_min_sp;         /* lowest SP outside interrupt handlers */
	uint16_t isr_entry_sp;        /* SP before the PC push of the interrupt being served, 0: none */
	uint16_t isr_max;             /* most bytes one interrupt (with what nests in it) put on the stack */
	uint32_t deepest_pc;          /* byte address of the instruction after the one that reached min_sp */
	uint32_t main_deepest_pc;     /* the same for main_min_sp (outside interrupt handlers) */
	int sp_half;                  /* SPH written, SPL not yet: SP is in transit */
} profiler_t;

void profiler_init(profiler_t *p, avr_t *avr, const uint64_t *cycle_base);
void profiler_paint(profiler_t *p, uint16_t from);   /* paint RAM [from, RAMEND] */
void profiler_reset_open(profiler_t *p);            /* an AVR reset abandons open regions */
/* The regions' statistics start again at `now` (count, sum, min, max, cpu_load's start); a region open now
 * stays open and counts when it closes. The stack's marks are kept. */
void profiler_reset_stats(profiler_t *p, uint64_t now);
void profiler_json(const profiler_t *p, FILE *f, uint64_t now_total);

/* Called after every avr_run() (one instruction, then at most one interrupt taken) with the PC the
 * instruction ran from: the stack pointer's low-water mark, exact, whatever the firmware writes or leaves
 * unwritten in its frames. simavr changes SP inside the instruction (push, call, rcall, an interrupt's PC
 * push) and after avr_run() all of that is done, so no lower SP is missed.
 * One exception: gcc moves SP for a stack frame with `out SPH` ... `out SPL` (an `out SREG` between
 * them, whose interrupt enable takes effect only after the next instruction, so no interrupt can see the
 * half-written SP). Between the two writes SP is neither the old nor the new value, up to 255 bytes off:
 * those boundaries are skipped (sp_half).
 * An interrupt is seen as the PC standing on a vector (1..25: only an interrupt goes there; 0 is the reset).
 * From there until SP is back at its entry value the stack belongs to the handler: main_min_sp and
 * isr_max give the bound "deepest main-line stack + deepest interrupt", which holds even when no interrupt
 * happened to arrive at the main line's deepest point during the run. */
static inline void profiler_track_sp(profiler_t *p, avr_flashaddr_t pc_before)
{
	const avr_t *avr = p->avr;
	uint16_t op = (uint16_t)(avr->flash[pc_before] | avr->flash[pc_before + 1] << 8);
	if ((op & 0xF800) == 0xB800) {   /* out A, Rr: 1011 1AAr rrrr AAAA */
		unsigned a = ((op >> 5) & 0x30) | (op & 0x0F);
		if (a == 0x3E)
			p->sp_half = 1;           /* SPH written, SPL still to come */
		else if (a == 0x3D)
			p->sp_half = 0;
	}
	uint16_t sp = (uint16_t)(avr->data[R_SPL] | avr->data[R_SPH] << 8);
	if (!p->isr_entry_sp && avr->pc && avr->pc < PROF_VECTORS_END) {
		p->isr_entry_sp = (uint16_t)(sp + 2);   /* the 2-byte return address is already pushed */
		p->sp_half = 0;
	}
	if (p->sp_half)
		return;
	if (sp < p->min_sp) {
		p->min_sp = sp;
		p->deepest_pc = avr->pc;
	}
	if (p->isr_entry_sp) {
		if (sp >= p->isr_entry_sp)
			p->isr_entry_sp = 0;                /* reti (or a reset: SP = RAMEND) */
		else if (p->isr_entry_sp - sp > p->isr_max)
			p->isr_max = (uint16_t)(p->isr_entry_sp - sp);
	}
	if (!p->isr_entry_sp && sp < p->main_min_sp) {
		p->main_min_sp = sp;
		p->main_deepest_pc = avr->pc;
	}
}
#endif
