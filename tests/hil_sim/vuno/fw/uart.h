/* Polled UART0 helpers for the test fixtures: 115200 baud with U2X (UBRR 16), as the Arduino core does. */
#include <avr/io.h>
#include <stdint.h>
static inline void uart_init(void)
{
	UCSR0A = _BV(U2X0);
	UBRR0 = 16;
	UCSR0B = _BV(RXEN0) | _BV(TXEN0);
	UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
}
static inline void uart_put(uint8_t c) { while (!(UCSR0A & _BV(UDRE0))) {} UDR0 = c; }
static inline void uart_puts(const char *s) { while (*s) uart_put((uint8_t)*s++); }
static inline int uart_ready(void) { return UCSR0A & _BV(RXC0); }
static inline uint8_t uart_get(void) { while (!uart_ready()) {} return UDR0; }
static inline void uart_hex8(uint8_t v) { static const char h[] = "0123456789abcdef"; uart_put(h[v >> 4]); uart_put(h[v & 15]); }
