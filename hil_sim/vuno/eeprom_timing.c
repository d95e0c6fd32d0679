/* EEPROM write time. On the chip (ATmega328P datasheet, 8.4.2 and Table 8-2) setting EEPE within four cycles
 * of EEMPE starts a byte write that takes 3.4 ms, during which EEPE reads 1; avr-libc's eeprom_update_byte and
 * eeprom_busy_wait poll it. simavr 1.6 writes the byte at once and clears EEPE in the same instruction, so a
 * firmware that writes 134 bytes of parameters never waits on the vuno where a chip waits 0.46 s. This module
 * keeps EEPE set for the programming time after each write that simavr starts. (The byte itself is in the
 * EEPROM from the start of the write: a reset in the middle of one leaves it written, where a chip may leave
 * the old or a damaged byte.) */
#include "eeprom_timing.h"
#include "sim_cycle_timers.h"
#include "sim_time.h"

#define EECR_DATA 0x3F   /* EECR: I/O 0x1F */
#define EERE 0
#define EEPE 1
#define EEMPE 2

static avr_cycle_count_t write_done(avr_t *avr, avr_cycle_count_t when, void *param)
{
	eeprom_timing_t *t = (eeprom_timing_t *)param;
	(void)when;
	t->busy = 0;
	avr->data[EECR_DATA] &= (uint8_t)~(1 << EEPE);
	return 0;
}

/* Runs after simavr's own EECR handler (registered at avr_init: the shared write runs them in order),
 * which has done the write and cleared EEPE and EERE. */
static void eecr_write(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	eeprom_timing_t *t = (eeprom_timing_t *)param;
	(void)addr;
	int started = (v & (1 << EEPE)) && t->mpe && avr->cycle - t->mpe_cycle <= 4 && !t->busy;
	t->mpe = (v & (1 << EEMPE)) && !(v & (1 << EEPE));
	if (t->mpe)
		t->mpe_cycle = avr->cycle;
	if (started) {
		t->busy = 1;
		t->writes++;
		avr_cycle_timer_register_usec(avr, EEPROM_WRITE_US, write_done, t);
	}
	if (t->busy)
		avr->data[EECR_DATA] |= 1 << EEPE;   /* still programming (simavr's handler cleared it) */
}

static void timing_reset(avr_io_t *io)
{
	eeprom_timing_t *t = (eeprom_timing_t *)io;
	t->busy = t->mpe = 0;   /* avr_reset cancelled the cycle timer and cleared EECR */
}

void eeprom_timing_attach(avr_t *avr, eeprom_timing_t *t)
{
	t->io.kind = "eeprom-timing";
	t->io.reset = timing_reset;
	avr_register_io(avr, &t->io);
	avr_register_io_write(avr, EECR_DATA, eecr_write, t);
}
