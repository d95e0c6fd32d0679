/* Cycle-exact region profiler fed by GPIOR0 marker writes (docs/architecture.md): 0x80|id opens region
 * id, id closes it. Plus the painted-stack high-water mark. */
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
} profiler_t;

void profiler_init(profiler_t *p, avr_t *avr, const uint64_t *cycle_base);
void profiler_paint(profiler_t *p, uint16_t from);   /* paint RAM [from, RAMEND] */
void profiler_reset_open(profiler_t *p);            /* an AVR reset abandons open regions */
/* The regions' statistics start again at `now` (count, sum, min, max, cpu_load's start); a region open now
 * stays open and counts when it closes. The stack's paint is kept. */
void profiler_reset_stats(profiler_t *p, uint64_t now);
/* Stack high-water: lowest address the stack reached (scan from RAMEND down to the first run of
 * 8 untouched paint bytes), so bytes used = RAMEND - low + 1. */
void profiler_stack(const profiler_t *p, unsigned *used, unsigned *low, int *free_known, int *free_bytes);
void profiler_json(const profiler_t *p, FILE *f, uint64_t now_total);
#endif
