/* ATmega328P TWI master, timed by TWBR and TWPS (datasheet "2-wire Serial Interface"; docs/vuno.md
 * "Timing as on the chip").
 *
 * Timing, in half SCL periods h = (16 + 2 TWBR 4^TWPS) / 2 CPU cycles (the SCL high and low times the
 * bit-rate generator makes):
 *   START on a free bus   1 h   SDA falls, held for t_HD;STA, then SCL falls and TWINT is set
 *   repeated START        3 h   SCL low (SDA released), SCL high for t_SU;STA, SDA falls, t_HD;STA
 *   byte + ACK/NACK      18 h   9 SCL periods (SLA+R/W, a data byte sent or received)
 *   STOP                  2 h   SCL low (SDA low), SCL high for t_SU;STO, SDA rises: TWSTO clears
 *   bus free (t_BUF)      1 h   after a STOP, before the next START may begin
 * While TWINT is set the master holds SCL low: the program's response time adds to the transaction.
 * TWSR reads 0xF8 while an operation runs and holds its status from the moment TWINT is set. */
#include <stddef.h>
#include <string.h>
#include "sim_io.h"
#include "sim_regbit.h"
#include "sim_cycle_timers.h"
#include "twi.h"

/* ATmega328P data addresses and bits. */
#define TWBR 0xB8
#define TWSR 0xB9
#define TWDR 0xBB
#define TWCR 0xBC
#define TWINT 0x80
#define TWEA 0x40
#define TWSTA 0x20
#define TWSTO 0x10
#define TWWC 0x08
#define TWEN 0x04
#define TWIE 0x01
#define TWI_VECTOR 24

/* Status codes (the datasheet's tables for the Master Transmitter and Master Receiver modes). */
enum {
	ST_START = 0x08, ST_REP_START = 0x10,
	ST_MT_SLA_ACK = 0x18, ST_MT_SLA_NACK = 0x20, ST_MT_DATA_ACK = 0x28, ST_MT_DATA_NACK = 0x30,
	ST_MR_SLA_ACK = 0x40, ST_MR_SLA_NACK = 0x48, ST_MR_DATA_ACK = 0x50, ST_MR_DATA_NACK = 0x58,
	ST_NO_INFO = 0xF8,
};

enum { TWI_PHASE_IDLE = 0, TWI_PHASE_ADDRESS, TWI_PHASE_TRANSMIT, TWI_PHASE_RECEIVE };
enum { TWI_OP_NONE = 0, TWI_OP_START, TWI_OP_REP_START, TWI_OP_SLA, TWI_OP_SEND, TWI_OP_RECEIVE, TWI_OP_STOP };

/* Times are simavr's cycle counter (an AVR reset zeroes it, and resets the TWI too). */
static inline uint64_t now(const twi_t *t) { return t->avr->cycle; }

uint32_t twi_scl_period(const twi_t *t)
{
	const uint8_t *d = t->avr->data;
	return 16u + 2u * d[TWBR] * (1u << (2 * (d[TWSR] & 3)));
}

static uint32_t half(const twi_t *t) { return twi_scl_period(t) / 2; }

static void set_status(twi_t *t, uint8_t st)
{
	uint8_t *d = t->avr->data;
	d[TWSR] = (uint8_t)((st & 0xF8) | (d[TWSR] & 3));
}

static avr_cycle_count_t op_done(avr_t *avr, avr_cycle_count_t when, void *param);

/* Begin an operation that ends `delay` cycles from now (TWINT is clear meanwhile: TWSR reads 0xF8). */
static void begin(twi_t *t, int op, uint64_t delay)
{
	t->op = op;
	t->op_began = now(t);
	set_status(t, ST_NO_INFO);
	if (t->stuck)
		return; /* SCL held low by a slave: the operation never ends; disabling the TWI gives the bus back */
	avr_cycle_timer_register(t->avr, delay ? delay : 1, op_done, t);
}

static void begin_start(twi_t *t)
{
	uint64_t n = now(t), wait = t->bus_free_at > n ? t->bus_free_at - n : 0;
	if (t->phase == TWI_PHASE_IDLE) {
		t->trans_began = n;
		memset(&t->trans, 0, sizeof(t->trans));
	}
	begin(t, t->phase == TWI_PHASE_IDLE ? TWI_OP_START : TWI_OP_REP_START,
			t->phase == TWI_PHASE_IDLE ? wait + half(t) : 3 * half(t));
}

/* TWINT set at cycle `at`: the status is valid, SCL is held low until the program clears TWINT. */
static void finish(twi_t *t, uint8_t status, uint64_t at)
{
	set_status(t, status);
	t->held_since = at;
	avr_raise_interrupt(t->avr, &t->vector); /* sets TWINT; calls TWI_vect if TWIE and I */
}

static avr_cycle_count_t op_done(avr_t *avr, avr_cycle_count_t when, void *param)
{
	(void)avr;
	twi_t *t = (twi_t *)param;
	int op = t->op;
	t->op = TWI_OP_NONE;
	/* simavr runs the timer at the first instruction boundary at or after `when`: the operation ended at
	 * `when`; the program sees TWINT from the next instruction on. */
	uint64_t took = when - t->op_began;
	t->trans.bus_cycles += took;
	t->stats.bus_cycles += took;
	switch (op) {
	case TWI_OP_START:
	case TWI_OP_REP_START:
		t->phase = TWI_PHASE_ADDRESS;
		finish(t, op == TWI_OP_START ? ST_START : ST_REP_START, when);
		break;
	case TWI_OP_SLA: {
		/* Every slave sees the address; the one it names acknowledges. */
		t->peer = NULL;
		for (int i = 0; i < t->nslaves; i++)
			if (t->slaves[i]->start(t->slaves[i]->ctx, t->tx) && !t->peer)
				t->peer = t->slaves[i];
		t->reading = t->tx & 1;
		t->phase = t->reading ? TWI_PHASE_RECEIVE : TWI_PHASE_TRANSMIT;
		if (!t->peer)
			t->stats.nacks++;
		if (t->reading)
			finish(t, t->peer ? ST_MR_SLA_ACK : ST_MR_SLA_NACK, when);
		else
			finish(t, t->peer ? ST_MT_SLA_ACK : ST_MT_SLA_NACK, when);
		break;
	}
	case TWI_OP_SEND: {
		int ack = t->peer && t->peer->write(t->peer->ctx, t->tx);
		t->stats.bytes++;
		if (!ack)
			t->stats.nacks++;
		finish(t, ack ? ST_MT_DATA_ACK : ST_MT_DATA_NACK, when);
		break;
	}
	case TWI_OP_RECEIVE:
		/* Nobody addressed: SDA stays released and the byte reads 0xFF. */
		t->avr->data[TWDR] = t->peer ? t->peer->read(t->peer->ctx, t->master_ack) : 0xFF;
		t->stats.bytes++;
		finish(t, t->master_ack ? ST_MR_DATA_ACK : ST_MR_DATA_NACK, when);
		break;
	case TWI_OP_STOP:
		for (int i = 0; i < t->nslaves; i++)
			t->slaves[i]->stop(t->slaves[i]->ctx);
		t->avr->data[TWCR] &= (uint8_t)~TWSTO;
		t->phase = TWI_PHASE_IDLE;
		t->peer = NULL;
		t->bus_free_at = when + half(t);
		t->stats.transactions++;
		t->stats.last_bus = t->trans.bus_cycles;
		t->stats.last_held = t->trans.held_cycles;
		t->stats.last_cycles = when - t->trans_began;
		/* TWSTA with TWSTO, or a START asked for while the STOP ran: it follows once the bus is free. */
		if (t->start_after_stop || (t->avr->data[TWCR] & TWSTA)) {
			t->start_after_stop = 0;
			begin_start(t);
		}
		break; /* a STOP sets no TWINT */
	}
	return 0;
}

/* The program cleared TWINT (or asked for a START on an idle bus): do what TWCR says. */
static void act(twi_t *t, uint8_t cr)
{
	uint8_t *d = t->avr->data;
	if (cr & TWSTO) {
		if (t->phase != TWI_PHASE_IDLE) {
			t->start_after_stop = (cr & TWSTA) != 0;
			begin(t, TWI_OP_STOP, 2 * half(t));
			return;
		}
		d[TWCR] &= (uint8_t)~TWSTO; /* not the bus master: no STOP on the bus, the flag clears */
	}
	if (cr & TWSTA) {
		begin_start(t);
		return;
	}
	switch (t->phase) {
	case TWI_PHASE_ADDRESS:
		t->tx = d[TWDR];
		begin(t, TWI_OP_SLA, 18 * half(t));
		break;
	case TWI_PHASE_TRANSMIT:
		t->tx = d[TWDR];
		begin(t, TWI_OP_SEND, 18 * half(t));
		break;
	case TWI_PHASE_RECEIVE:
		t->master_ack = (cr & TWEA) != 0;
		begin(t, TWI_OP_RECEIVE, 18 * half(t));
		break;
	default:
		break;
	}
}

static void disable(twi_t *t)
{
	/* TWEN cleared: every transmission ends at once and the pins are released. */
	avr_cycle_timer_cancel(t->avr, op_done, t);
	t->op = TWI_OP_NONE;
	t->phase = TWI_PHASE_IDLE;
	t->peer = NULL;
	t->start_after_stop = 0;
	t->bus_free_at = now(t);
	set_status(t, ST_NO_INFO);
}

static void twcr_write(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)addr;
	twi_t *t = (twi_t *)param;
	uint8_t old = avr->data[TWCR];
	int flag_was_set = (old & TWINT) != 0;
	/* TWINT clears when written one, never sets by a write; TWWC is read-only; TWSTO stays set while the
	 * STOP it asked for runs. */
	uint8_t cr = (uint8_t)((v & ~(TWINT | TWWC)) | (old & TWWC));
	if (flag_was_set && !(v & TWINT))
		cr |= TWINT;
	if (t->op == TWI_OP_STOP)
		cr |= TWSTO;
	avr->data[TWCR] = cr;
	if (!(cr & TWEN)) {
		if (old & TWEN)
			disable(t);
		return;
	}
	if (flag_was_set && (v & TWINT)) {
		avr_clear_interrupt(avr, &t->vector);
		avr->data[TWCR] &= (uint8_t)~TWINT; /* the vector is sticky: clear the flag ourselves */
		uint64_t held = now(t) - t->held_since;
		t->trans.held_cycles += held;
		t->stats.held_cycles += held;
		act(t, cr);
	} else if (!flag_was_set && t->op == TWI_OP_NONE && t->phase == TWI_PHASE_IDLE && (cr & (TWSTA | TWSTO))) {
		act(t, cr); /* a START on an idle bus (or a STOP with nothing to stop) */
	}
	/* The TWI interrupt is a level: enabling it while TWINT is set calls it. */
	if ((cr & TWIE) && !(old & TWIE) && (avr->data[TWCR] & TWINT))
		avr_raise_interrupt(avr, &t->vector);
}

static void twdr_write(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)addr;
	twi_t *t = (twi_t *)param;
	if (!(avr->data[TWCR] & TWEN) || (avr->data[TWCR] & TWINT)) {
		avr->data[TWDR] = v;
		avr->data[TWCR] &= (uint8_t)~TWWC;
		return;
	}
	/* Written while TWINT is low: a write collision. TWDR only changes when no byte is being shifted. */
	avr->data[TWCR] |= TWWC;
	if (t->op == TWI_OP_NONE)
		avr->data[TWDR] = v;
}

static void twsr_write(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)addr; (void)param;
	/* Only the prescaler bits are writable; the status bits are the TWI's, bit 2 is reserved. */
	avr->data[TWSR] = (uint8_t)((avr->data[TWSR] & 0xF8) | (v & 3));
}

static void twi_reset(avr_io_t *io)
{
	twi_t *t = (twi_t *)((char *)io - offsetof(twi_t, io));
	/* avr_reset has zeroed the I/O registers and cancelled the cycle timers. */
	t->op = TWI_OP_NONE;
	t->phase = TWI_PHASE_IDLE;
	t->peer = NULL;
	t->start_after_stop = 0;
	t->bus_free_at = 0;
	t->avr->data[TWDR] = 0xFF;
	t->avr->data[TWSR] = ST_NO_INFO;
}

/* Take over a register's write (and optionally read) handler from simavr's TWI. */
static void take_register(avr_t *avr, uint16_t addr, avr_io_write_t w, int plain_read, void *param)
{
	avr_io_addr_t a = AVR_DATA_TO_IO(addr);
	avr->io[a].w.c = w;
	avr->io[a].w.param = param;
	if (plain_read) {
		avr->io[a].r.c = NULL;
		avr->io[a].r.param = NULL;
	}
}

void twi_init(twi_t *t, avr_t *avr)
{
	memset(t, 0, sizeof(*t));
	t->avr = avr;
	t->io.kind = "vuno-twi";
	t->io.reset = twi_reset;
	avr_register_io(avr, &t->io);
	t->vector.vector = TWI_VECTOR;
	t->vector.enable = (avr_regbit_t)AVR_IO_REGBIT(TWCR, 0);    /* TWIE */
	t->vector.raised = (avr_regbit_t)AVR_IO_REGBIT(TWCR, 7);    /* TWINT */
	t->vector.raise_sticky = 1; /* TWINT is not cleared by running the ISR */
	avr_register_vector(avr, &t->vector);
	take_register(avr, TWCR, twcr_write, 0, t);
	take_register(avr, TWDR, twdr_write, 1, t);
	take_register(avr, TWSR, twsr_write, 0, t);
	twi_reset(&t->io);
}

int twi_attach(twi_t *t, twi_slave_t *s)
{
	if (t->nslaves == TWI_MAX_SLAVES)
		return -1;
	t->slaves[t->nslaves++] = s;
	return 0;
}
