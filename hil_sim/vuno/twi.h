/* The ATmega328P's TWI in master mode, as the datasheet ("2-wire Serial Interface") gives it, in place
 * of simavr 1.6's (which ignores TWBR, raises TWINT before TWSR is valid and reports wrong status codes: docs/vuno.md).
 * It takes over the TWI registers' I/O handlers and the TWI interrupt vector; the slaves on the bus are
 * called directly (twi_slave_t). Slave mode (TWAR) is not modelled: nothing on the UNO uses it. */
#ifndef VUNO_TWI_H
#define VUNO_TWI_H
#include <stdint.h>
#include "sim_avr.h"
#include "sim_interrupts.h"

/* A device on the bus. Each call happens when the bus phase it answers ends (the 9th SCL period of its
 * byte), so what a slave decides (ACK, the byte it drives) is fixed at that cycle. */
typedef struct twi_slave_t {
	uint8_t addr7;
	void *ctx;
	int (*start)(void *ctx, uint8_t sla);       /* its address after a (repeated) START: 1 = ACK */
	int (*write)(void *ctx, uint8_t byte);      /* a data byte from the master: 1 = ACK */
	uint8_t (*read)(void *ctx, int master_ack); /* the byte it sends; master_ack: the master asks for more */
	void (*stop)(void *ctx);                    /* STOP condition */
} twi_slave_t;

#define TWI_MAX_SLAVES 4

/* What the bus did, for tests and the `twi` command: a transaction runs from the START that takes an idle
 * bus to the end of its STOP. bus cycles: the TWI clocking (conditions, bytes); held: SCL held low with
 * TWINT set, waiting for the program (the datasheet's clock stretching by the master). */
typedef struct twi_stats_t {
	uint64_t transactions, bytes, nacks;
	uint64_t bus_cycles, held_cycles;                 /* totals since start */
	uint64_t last_bus, last_held, last_cycles;        /* the last finished transaction */
} twi_stats_t;

typedef struct twi_t {
	avr_t *avr;
	avr_io_t io;                       /* only for the reset hook: an AVR reset clears the TWI */
	avr_int_vector_t vector;           /* TWI_vect: TWIE enables it, TWINT is its flag */
	twi_slave_t *slaves[TWI_MAX_SLAVES];
	int nslaves;
	int phase;                         /* TWI_PHASE_* */
	int op;                            /* the operation in progress (TWI_OP_*), TWI_OP_NONE if none */
	int start_after_stop;              /* TWSTA with TWSTO: a START follows the STOP */
	int master_ack;                    /* TWEA at the start of a received byte */
	uint8_t tx;                        /* the byte being shifted out */
	twi_slave_t *peer;                 /* the slave that acknowledged its address, or NULL */
	int reading;                       /* SLA+R was sent */
	uint64_t bus_free_at;              /* cycle after which a START may begin (t_BUF after a STOP) */
	uint64_t op_began, held_since, trans_began;
	twi_stats_t stats, trans;          /* trans: the transaction in progress */
	int stuck;                         /* a slave holds SCL low: no operation ends (until TWEN is cleared) */
} twi_t;

void twi_init(twi_t *t, avr_t *avr);
int twi_attach(twi_t *t, twi_slave_t *s);           /* 0, or -1 when the bus is full */
/* SCL period in CPU cycles from TWBR and TWPS: 16 + 2 TWBR 4^TWPS (SCL = F_CPU / that). */
uint32_t twi_scl_period(const twi_t *t);
#endif
