/* UART0 as the ATmega328P times it (datasheet "USART0"), around simavr 1.6's UART: frames of 1 start +
 * data + parity + stop bits (simavr counts 11 bits for 8N1), a double-buffered transmitter (UDR0 and the
 * shift register), and a receive line that delivers one byte per frame into the 2-byte receive buffer,
 * with a data overrun when the program does not keep up (simavr's 64-byte FIFO took bytes at twice the
 * line rate and never overran). */
#ifndef VUNO_UART_LINE_H
#define VUNO_UART_LINE_H
#include <stddef.h>
#include <stdint.h>
#include "sim_avr.h"

/* Take over UART0's transmitter and pace its receiver. 0, or -1 (message printed) when simavr's UART0
 * is not where expected. The AVR's bytes still come out on simavr's UART_IRQ_OUTPUT, each when its
 * stop bit has been sent. */
int uart_line_init(avr_t *avr);
/* CPU cycles per frame from UBRR0, U2X0 and the frame format as they are now. */
unsigned long uart_frame_cycles(const avr_t *avr);
/* Bytes toward the AVR's RX pin: the line takes them one frame each, back to back. */
size_t uart_line_room(void);
void uart_line_send(uint8_t byte);       /* only when uart_line_room() > 0 */
void uart_line_flush(void);              /* drop what has not been received yet (the AVR held in reset) */
uint64_t uart_line_overruns(void);       /* bytes lost because the receive buffer was full (DOR0) */
#endif
