/* The EEPROM's write time, as the ATmega328P datasheet gives it (simavr 1.6 writes at once): see .c. */
#ifndef VUNO_EEPROM_TIMING_H
#define VUNO_EEPROM_TIMING_H
#include <stdint.h>
#include "sim_avr.h"
#include "sim_io.h"

#define EEPROM_WRITE_US 3400   /* datasheet, Table 8-2: EEPROM programming time 3.4 ms */

typedef struct eeprom_timing_t {
	avr_io_t io;             /* a peripheral of its own: reset() forgets a write in progress */
	uint64_t mpe_cycle;      /* avr->cycle of the write that set EEMPE */
	int mpe;                 /* EEMPE was set by a write (valid for 4 cycles) */
	int busy;                /* a write is in progress: EEPE reads 1 */
	uint64_t writes;         /* EEPROM byte writes started */
} eeprom_timing_t;

void eeprom_timing_attach(avr_t *avr, eeprom_timing_t *t);
#endif
