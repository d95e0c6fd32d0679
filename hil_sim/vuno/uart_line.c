/* UART0 timed as on the ATmega328P (datasheet "USART0"; docs/vuno.md "Timing as on the chip").
 *
 * Frame ("Frame Formats"): 1 start bit, 5..9 data bits, a parity bit if UPM0 is set, 1 or 2 stop bits;
 * a bit is (UBRR0 + 1) x 16 CPU cycles, x 8 with U2X0. simavr 1.6 computes its byte time only when
 * UBRR0L is written and always counts a parity bit (8N1: 11 bits).
 *
 * Transmitter ("Data Transmission"): UDR0 is a buffer in front of the shift register. A byte written
 * while the shift register is idle moves into it at once (UDRE0 stays set: the next byte may follow);
 * one written while a frame is going out waits in UDR0 (UDRE0 clear) and starts when that frame's stop
 * bit ends, so a program that refills within a frame keeps the line busy without a gap. TXC0 is set when
 * a frame ends with nothing waiting. simavr 1.6 has one buffer: each byte waits for the previous to
 * finish, and the program's response time adds a gap per byte. We take UDR0's writes and do this
 * ourselves; each byte leaves on simavr's UART_IRQ_OUTPUT when its stop bit has been sent.
 *
 * Receiver ("Data Reception"): a byte is in UDR0's 2-level receive buffer when its frame has been
 * received; a third waits in the receive shift register; when yet another frame completes with the
 * buffer still full, a byte is lost and DOR0 is set. simavr 1.6 takes bytes into a 64-byte FIFO and lets
 * the program read them at two per byte time. We keep simavr's FIFO as the 2-level buffer and feed it one
 * byte per frame.
 */
#include <stdio.h>
#include <string.h>
#include "avr_uart.h"
#include "sim_io.h"
#include "sim_regbit.h"
#include "sim_cycle_timers.h"
#include "uart_line.h"

DEFINE_FIFO(uint16_t, uart_fifo); /* simavr's accessors for its receive FIFO (declared in avr_uart.h) */

/* ATmega328P UART0 data addresses and bits. */
#define UCSR0A 0xC0
#define UCSR0B 0xC1
#define UCSR0C 0xC2
#define UBRR0L 0xC4
#define UBRR0H 0xC5
#define UDR0 0xC6
#define U2X0 0x02
#define UCSZ02 0x04
#define TXEN0 0x08
#define RXEN0 0x10

#define RX_BUFFER 2          /* the receive buffer's levels */
#define LINE_QUEUE 256       /* bytes waiting to be put on the RX line (a power of two) */

static avr_t *avr;
static avr_uart_t *uart0;     /* simavr's UART0: its flags, interrupt vectors and receive FIFO */
static avr_io_t reset_io;
static struct {
	/* transmitter */
	int shifting, buffered;
	uint8_t shift, udr;
	/* receiver */
	uint8_t queue[LINE_QUEUE];
	size_t head, len;
	int receiving, waiting;   /* a frame on the line; a received byte in the shift register */
	uint8_t waiting_byte;
	uint64_t overruns;
} line;

static const uint16_t config_regs[] = { UCSR0A, UCSR0B, UCSR0C, UBRR0L, UBRR0H };
static struct { avr_io_write_t c; void *param; } config_original[sizeof(config_regs) / sizeof(config_regs[0])];
static avr_io_read_t udr_read_original;
static void *udr_read_param;

unsigned long uart_frame_cycles(const avr_t *a)
{
	const uint8_t *d = a->data;
	static const int data_bits[8] = { 5, 6, 7, 8, 8, 8, 8, 9 }; /* UCSZ0[2:0]; 4..6 are reserved */
	unsigned ucsz = ((d[UCSR0C] >> 1) & 3) | ((d[UCSR0B] & UCSZ02) ? 4 : 0);
	int parity = (d[UCSR0C] >> 4) & 3 ? 1 : 0;  /* UPM0[1:0]: 0 = none */
	int stop = (d[UCSR0C] & 0x08) ? 2 : 1;       /* USBS0 */
	unsigned long ubrr = d[UBRR0L] | (unsigned long)(d[UBRR0H] & 0x0f) << 8;
	unsigned long bit = (ubrr + 1) * ((d[UCSR0A] & U2X0) ? 8 : 16);
	return bit * (unsigned long)(1 + data_bits[ucsz] + parity + stop);
}

static int flag(avr_int_vector_t *v) { return avr_regbit_get(avr, v->raised) != 0; }

static void flag_clear(avr_int_vector_t *v)
{
	avr_clear_interrupt(avr, v);
	avr_regbit_clear(avr, v->raised); /* sticky vectors keep the bit otherwise */
}

/* ---- transmitter ---- */
static avr_cycle_count_t tx_frame_end(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a; (void)param;
	avr_raise_irq(uart0->io.irq + UART_IRQ_OUTPUT, line.shift);
	if (line.buffered) {
		line.shift = line.udr;
		line.buffered = 0;
		avr_raise_interrupt(avr, &uart0->udrc); /* UDR0 empty again */
		return when + uart_frame_cycles(avr);
	}
	line.shifting = 0;
	avr_raise_interrupt(avr, &uart0->txc);
	return 0;
}

static void udr_write(avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)addr; (void)param;
	if (!(a->data[UCSR0B] & TXEN0) || line.buffered)
		return; /* transmitter off, or UDR0 full (UDRE0 clear): the chip ignores the write */
	if (!line.shifting) {
		line.shift = v;
		line.shifting = 1;
		avr_cycle_timer_register(a, uart_frame_cycles(a), tx_frame_end, NULL);
		/* UDR0 is empty again at once: a level for UDRIE0, so raise it anew. */
		avr_raise_interrupt(a, &uart0->udrc);
	} else {
		line.udr = v;
		line.buffered = 1;
		flag_clear(&uart0->udrc);
	}
}

/* ---- receiver ---- */
/* A received byte into the receive buffer, RXC0 up at once (simavr's own pump would raise it a byte time
 * later, and its read throttle is restarted so that it never hides a byte that is there). */
static void rx_to_buffer(uint8_t b)
{
	avr_raise_irq(uart0->io.irq + UART_IRQ_INPUT, b); /* simavr drops it when RXEN0 is off */
	if (uart_fifo_isempty(&uart0->input))
		return;
	uart0->rxc_raise_time = avr->cycle;
	uart0->rx_cnt = 0;
	avr_raise_interrupt(avr, &uart0->rxc);
}

static avr_cycle_count_t rx_frame_end(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)param;
	uint8_t b = line.queue[line.head];
	line.head = (line.head + 1) & (LINE_QUEUE - 1);
	line.len--;
	if (a->data[UCSR0B] & RXEN0) {
		if (line.waiting) {
			/* The buffer is still full and a byte waits in the shift register: one is lost. */
			line.overruns++;
			avr_regbit_set(a, uart0->dor);
			line.waiting_byte = b;
		} else if (uart_fifo_get_read_size(&uart0->input) < RX_BUFFER) {
			rx_to_buffer(b);
		} else {
			line.waiting = 1;
			line.waiting_byte = b;
		}
	}
	if (line.len)
		return when + uart_frame_cycles(a);
	line.receiving = 0;
	return 0;
}

static uint8_t udr_read(avr_t *a, avr_io_addr_t addr, void *param)
{
	(void)param;
	uint8_t v = udr_read_original(a, addr, udr_read_param);
	if (line.waiting && uart_fifo_get_read_size(&uart0->input) < RX_BUFFER) {
		line.waiting = 0;
		rx_to_buffer(line.waiting_byte);
	}
	return v;
}

size_t uart_line_room(void) { return LINE_QUEUE - line.len; }

void uart_line_send(uint8_t byte)
{
	if (line.len == LINE_QUEUE)
		return;
	line.queue[(line.head + line.len) & (LINE_QUEUE - 1)] = byte;
	line.len++;
	if (!line.receiving) {
		line.receiving = 1;
		avr_cycle_timer_register(avr, uart_frame_cycles(avr), rx_frame_end, NULL);
	}
}

void uart_line_flush(void)
{
	avr_cycle_timer_cancel(avr, rx_frame_end, NULL);
	line.head = line.len = 0;
	line.receiving = line.waiting = 0;
}

uint64_t uart_line_overruns(void) { return line.overruns; }

/* ---- configuration registers: simavr's handlers, then the chip's frame time and UDRE0 ---- */
static void config_write(avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
	int i = (int)(intptr_t)param;
	if (config_original[i].c)
		config_original[i].c(a, addr, v, config_original[i].param);
	else
		a->data[addr] = v;
	uart0->cycles_per_byte = uart_frame_cycles(a); /* simavr's receive pump re-raises RXC0 at this rate */
	if (addr == UCSR0B) {
		/* simavr raises UDRE0 when UDRIE0 is enabled and clears it when TXEN0 goes off; on the chip it
		 * says whether UDR0 is empty, whatever the enables. */
		if (line.buffered && flag(&uart0->udrc))
			flag_clear(&uart0->udrc);
		else if (!line.buffered && !flag(&uart0->udrc))
			avr_raise_interrupt(a, &uart0->udrc);
	}
}

static void line_reset(avr_io_t *io)
{
	(void)io;
	/* avr_reset cancelled the timers; the AVR's receiver is off now, so bytes on the line are lost. */
	uint64_t overruns = line.overruns;
	memset(&line, 0, sizeof(line));
	line.overruns = overruns;
}

int uart_line_init(avr_t *a)
{
	avr = a;
	/* simavr's UART0: the I/O module answering UART '0' (its avr_io_t is the first member). */
	uart0 = NULL;
	for (avr_io_t *port = a->io_port; port; port = port->next)
		if (port->irq_ioctl_get == AVR_IOCTL_UART_GETIRQ('0'))
			uart0 = (avr_uart_t *)port;
	avr_io_addr_t udr = AVR_DATA_TO_IO(UDR0);
	if (!uart0 || uart0->r_udr != UDR0 || !a->io[udr].r.c) {
		fprintf(stderr, "vuno: simavr's UART0 is not where this simavr version keeps it\n");
		return -1;
	}
	for (size_t i = 0; i < sizeof(config_regs) / sizeof(config_regs[0]); i++) {
		avr_io_addr_t r = AVR_DATA_TO_IO(config_regs[i]);
		config_original[i].c = a->io[r].w.c;
		config_original[i].param = a->io[r].w.param;
		a->io[r].w.c = config_write;
		a->io[r].w.param = (void *)(intptr_t)i;
	}
	a->io[udr].w.c = udr_write;
	a->io[udr].w.param = NULL;
	udr_read_original = a->io[udr].r.c;
	udr_read_param = a->io[udr].r.param;
	a->io[udr].r.c = udr_read;
	a->io[udr].r.param = NULL;
	reset_io.kind = "vuno-uart-line";
	reset_io.reset = line_reset;
	avr_register_io(a, &reset_io);
	return 0;
}
