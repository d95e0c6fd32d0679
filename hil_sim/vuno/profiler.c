#include <string.h>
#include "sim_io.h"
#include "profiler.h"

#define GPIOR0_DATA 0x3E

static void gpior0_write(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	profiler_t *p = (profiler_t *)param;
	avr->data[addr] = v;
	/* During an I/O write simavr's avr->cycle still holds the cycle at which the `out` began (the
	 * instruction's own cycle is added after it executes); so close - open - 1 is exactly the cycles of
	 * the code between the two marker writes. */
	uint64_t now = *p->cycle_base + avr->cycle;
	unsigned id = v & 0x7f;
	if (id == 0)
		return;
	prof_region_t *r = &p->r[id];
	if (v & 0x80) {
		r->open_at = now;
		r->is_open = 1;
		if (!r->seen) {
			r->seen = 1;
			r->first_open = now;
			if (id == 1)
				p->sleep_at_first_open = p->sleep_cycles;
		}
		return;
	}
	if (!r->is_open) {
		p->unmatched_closes++;
		return;
	}
	uint64_t d = now - r->open_at - 1;
	r->is_open = 0;
	if (!r->count || d < r->min)
		r->min = d;
	if (d > r->max)
		r->max = d;
	r->sum += d;
	r->count++;
}

/* ---- the stack pointer (profiler.h) ---- */
#define SP_PAIR_WINDOW 8   /* cycles from `out SPH` to its `out SPL`: gcc puts one `out SREG` between them */

/* SP has a new, complete value, set by the instruction at `pc` (for an interrupt's entry: the return address). */
static void sp_moved(profiler_t *p, avr_flashaddr_t pc)
{
	const avr_t *avr = p->avr;
	uint16_t sp = (uint16_t)(avr->data[R_SPL] | avr->data[R_SPH] << 8);
	if (p->entering_interrupt && !p->isr_entry_sp)
		p->isr_entry_sp = (uint16_t)(sp + 2);   /* the PC push of an interrupt's entry: 2 bytes below */
	if (sp < p->min_sp) {
		p->min_sp = sp;
		p->deepest_pc = pc;
	}
	if (p->isr_entry_sp) {
		if (sp >= p->isr_entry_sp)
			p->isr_entry_sp = 0;                /* reti (or a reset: SP = RAMEND) */
		else if (p->isr_entry_sp - sp > p->isr_max)
			p->isr_max = (uint16_t)(p->isr_entry_sp - sp);
	}
	if (!p->isr_entry_sp && sp < p->main_min_sp) {
		p->main_min_sp = sp;
		p->main_deepest_pc = pc;
	}
}

void profiler_sp_settle(profiler_t *p)
{
	p->low_pending = 0;   /* SPL was written alone: SP is complete */
	sp_moved(p, p->low_pc);
}

static void spl_write(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	profiler_t *p = (profiler_t *)param;
	if (p->low_pending)
		profiler_sp_settle(p);                  /* an earlier instruction wrote SPL alone */
	avr->data[addr] = v;
	if (p->sp_half && avr->cycle - p->half_cycle <= SP_PAIR_WINDOW) {
		p->sp_half = 0;                         /* `out SPL` after `out SPH`: the frame move is done */
		sp_moved(p, avr->pc);
		return;
	}
	p->sp_half = 0;
	p->low_pending = 1;                         /* SPH may follow in this instruction */
	p->low_cycle = avr->cycle;
	p->low_pc = avr->pc;
}

static void sph_write(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	profiler_t *p = (profiler_t *)param;
	/* During an instruction (and an interrupt's entry) simavr's cycle and PC stay those it began with. */
	int same = p->low_pending && p->low_cycle == avr->cycle && p->low_pc == avr->pc;
	if (p->low_pending && !same)
		profiler_sp_settle(p);
	avr->data[addr] = v;
	if (same) {
		p->low_pending = 0;                     /* the second byte of a 16-bit update */
		sp_moved(p, avr->pc);
		return;
	}
	p->sp_half = 1;                             /* SPH alone: SPL follows */
	p->half_cycle = avr->cycle;
}

#define PROF_VECTORS_END (26 * 4)   /* ATmega328P: 26 vectors of 4 bytes (jmp) from address 0 */

void profiler_check_step(profiler_t *p, avr_flashaddr_t pc_before, int ran)
{
	const avr_t *avr = p->avr;
	if (ran) {
		uint16_t op = (uint16_t)(avr->flash[pc_before] | avr->flash[pc_before + 1] << 8);
		if ((op & 0xF800) == 0xB800) {   /* out A, Rr: 1011 1AAr rrrr AAAA */
			unsigned a = ((op >> 5) & 0x30) | (op & 0x0F);
			if (a == 0x3E)
				p->check.sp_half = 1;     /* SPH written, SPL still to come */
			else if (a == 0x3D)
				p->check.sp_half = 0;
		}
	}
	uint16_t sp = (uint16_t)(avr->data[R_SPL] | avr->data[R_SPH] << 8);
	if (!p->check.isr_entry_sp && avr->pc && avr->pc < PROF_VECTORS_END) {
		p->check.isr_entry_sp = (uint16_t)(sp + 2);   /* the 2-byte return address is already pushed */
		p->check.sp_half = 0;
	}
	if (p->check.sp_half)
		return;
	if (sp < p->check.min_sp)
		p->check.min_sp = sp;
	if (p->check.isr_entry_sp) {
		if (sp >= p->check.isr_entry_sp)
			p->check.isr_entry_sp = 0;
		else if (p->check.isr_entry_sp - sp > p->check.isr_max)
			p->check.isr_max = (uint16_t)(p->check.isr_entry_sp - sp);
	}
	if (!p->check.isr_entry_sp && sp < p->check.main_min_sp)
		p->check.main_min_sp = sp;
}

void profiler_init(profiler_t *p, avr_t *avr, const uint64_t *cycle_base)
{
	memset(p, 0, sizeof(*p));
	p->avr = avr;
	p->cycle_base = cycle_base;
	p->min_sp = p->main_min_sp = 0xFFFF;
	p->check.min_sp = p->check.main_min_sp = 0xFFFF;
	avr_register_io_write(avr, GPIOR0_DATA, gpior0_write, p);
	avr_register_io_write(avr, R_SPL, spl_write, p);
	avr_register_io_write(avr, R_SPH, sph_write, p);
}

void profiler_paint(profiler_t *p, uint16_t from)
{
	if (from < 0x100)
		from = 0x100;
	p->paint_from = from;
	for (unsigned a = from; a <= p->avr->ramend; a++)
		p->avr->data[a] = PROF_PAINT;
}

void profiler_reset_open(profiler_t *p)
{
	for (int i = 0; i < PROF_REGIONS; i++)
		p->r[i].is_open = 0;
}

void profiler_reset_stats(profiler_t *p, uint64_t now)
{
	for (int i = 0; i < PROF_REGIONS; i++) {
		prof_region_t *r = &p->r[i];
		r->count = r->sum = r->min = r->max = 0;
		if (r->seen)
			r->first_open = now;
	}
	p->unmatched_closes = 0;
}

/* The second method, for checking the first: the lowest painted byte that is no longer paint, scanning up
 * from the end of .bss. It cannot see a stack byte that was reserved but never written (a local buffer
 * used only in part), nor one that was written with the paint value, so it may only report less stack than
 * SP tracking, never more (unless something other than the stack writes above .bss: the firmware has no
 * heap). Scanning down from RAMEND for the first untouched run, as this profiler once did, stops at the
 * first partly written buffer and under-counts badly. */
static unsigned painted_lowest(const profiler_t *p)
{
	const uint8_t *d = p->avr->data;
	unsigned a = p->paint_from;
	while (a <= p->avr->ramend && d[a] == PROF_PAINT)
		a++;
	return a;   /* RAMEND + 1: nothing touched */
}

void profiler_json(const profiler_t *p, FILE *f, uint64_t now)
{
	fprintf(f, "{\"cycles\": %llu, \"frequency\": %u, \"regions\": {", (unsigned long long)now, p->avr->frequency);
	int first = 1;
	for (int i = 1; i < PROF_REGIONS; i++) {
		const prof_region_t *r = &p->r[i];
		if (!r->seen)
			continue;
		fprintf(f, "%s\"%d\": {\"count\": %llu, \"min\": %llu, \"mean\": %.3f, \"max\": %llu, \"total\": %llu, \"open\": %s}",
				first ? "" : ", ", i, (unsigned long long)r->count, (unsigned long long)r->min,
				r->count ? (double)r->sum / (double)r->count : 0.0, (unsigned long long)r->max,
				(unsigned long long)r->sum, r->is_open ? "true" : "false");
		first = 0;
	}
	fprintf(f, "}, ");
	/* CPU load of the control loop: cycles inside region 1 (the control step) over the cycles since
	 * region 1 first opened. */
	const prof_region_t *c = &p->r[1];
	if (c->seen && now > c->first_open)
		fprintf(f, "\"cpu_load\": %.6f, ", (double)c->sum / (double)(now - c->first_open));
	else
		fprintf(f, "\"cpu_load\": null, ");
	/* The whole CPU's load over the same span, the second view: the cycles it was awake (region 1, the
	 * interrupts, the main loop's own passes) over all. 1 for a program that never sleeps. */
	fprintf(f, "\"sleep_cycles\": %llu, ", (unsigned long long)p->sleep_cycles);
	if (c->seen && now > c->first_open)
		fprintf(f, "\"awake_load\": %.6f, ",
				1.0 - (double)(p->sleep_cycles - p->sleep_at_first_open) / (double)(now - c->first_open));
	else
		fprintf(f, "\"awake_load\": null, ");
	unsigned ramend = p->avr->ramend;
	if (p->check_on) {
		unsigned cl = p->check.min_sp > ramend ? ramend : p->check.min_sp;
		unsigned cm = p->check.main_min_sp > ramend ? ramend : p->check.main_min_sp;
		fprintf(f, "\"stack_check\": {\"used\": %u, \"main_used\": %u, \"isr_max\": %u}, ", ramend - cl, ramend - cm,
				p->check.isr_max);
	}
	unsigned low = p->min_sp > ramend ? ramend : p->min_sp;          /* no instruction run yet: nothing used */
	unsigned main_low = p->main_min_sp > ramend ? ramend : p->main_min_sp;
	unsigned bound_used = ramend - main_low + p->isr_max;
	fprintf(f, "\"unmatched_closes\": %llu, \"stack\": {\"used\": %u, \"lowest_sp\": %u, \"ramend\": %u, "
			"\"painted_from\": %u, \"deepest_pc\": %u, \"main_deepest_pc\": %u, \"main_used\": %u, \"isr_max\": %u, "
			"\"bound_used\": %u, ",
			(unsigned long long)p->unmatched_closes, ramend - low, low, ramend, p->paint_from, (unsigned)p->deepest_pc,
			(unsigned)p->main_deepest_pc, ramend - main_low, p->isr_max, bound_used);
	if (p->bss_known) {
		unsigned pl = painted_lowest(p);
		fprintf(f, "\"free\": %d, \"bound_free\": %d, \"painted\": {\"lowest\": %u, \"used\": %u, \"free\": %u}}}",
				(int)low + 1 - (int)p->paint_from, (int)(ramend + 1 - p->paint_from) - (int)bound_used, pl,
				ramend + 1 - pl, pl - p->paint_from);
	} else
		fprintf(f, "\"free\": null, \"bound_free\": null, \"painted\": null}}");
}
