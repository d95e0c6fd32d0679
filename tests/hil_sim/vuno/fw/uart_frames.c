/* UART frame timing: a command in the default format (115200 baud, U2X, 8N1), then frames in another.
 *   't' UBRR0L UCSR0A UCSZ02 UCSR0C N   switch format, send N bytes 0x00 back to back (polled UDRE), back
 *                                       to the default format, "t\n"
 *   'r' UBRR0L UCSR0A UCSZ02 UCSR0C N   switch format, "r\n" (in the new format), receive N bytes, region
 *                                       2 from the first to the last, back, "r <sum of the bytes>\n"
 *   'o'                                 read nothing for 8 ms, then "o <count> <bytes> dor|ok\n": what the
 *                                       receiver kept meanwhile and DOR0 */
#include <util/delay.h>
#include "uart.h"

/* Wait until the last frame has left the shift register (TXC), so that a format change cuts none. */
static void wait_sent(void)
{
	while (!(UCSR0A & _BV(TXC0))) {}
	UCSR0A |= _BV(TXC0);       /* cleared by writing one */
}

static void format(uint8_t ubrr, uint8_t a, uint8_t ucsz2, uint8_t c)
{
	UCSR0B = 0;
	UCSR0A = a & _BV(U2X0);
	UBRR0H = 0;
	UBRR0L = ubrr;
	UCSR0C = c;
	UCSR0B = _BV(RXEN0) | _BV(TXEN0) | (ucsz2 ? _BV(UCSZ02) : 0);
}

int main(void)
{
	uart_init();
	UCSR0A |= _BV(TXC0);
	for (;;) {
		uint8_t c = uart_get();
		if (c == 'o') {
			uint8_t got[8], k = 0;
			_delay_ms(8);
			uint8_t a = UCSR0A;  /* DOR0 is valid until UDR0 is read */
			while (uart_ready() && k < sizeof(got)) got[k++] = UDR0;
			uart_puts("o ");
			uart_hex8(k);
			uart_put(' ');
			for (uint8_t i = 0; i < k; i++) uart_hex8(got[i]);
			uart_puts(a & _BV(DOR0) ? " dor\n" : " ok\n");
			continue;
		}
		uint8_t ubrr = uart_get(), a = uart_get(), z = uart_get(), fc = uart_get(), n = uart_get();
		format(ubrr, a, z, fc);
		if (c == 't') {
			for (uint8_t i = 0; i < n; i++) uart_put(0);
			wait_sent();
			uart_init();
			uart_puts("t\n");
		} else if (c == 'r') {
			uint8_t sum = 0;
			uart_puts("r\n");
			wait_sent();
			for (uint8_t i = 0; i < n; i++) {
				sum += uart_get();
				if (i == 0) GPIOR0 = 0x82;
			}
			GPIOR0 = 0x02;
			uart_init();
			uart_puts("r ");
			uart_hex8(sum);
			uart_put('\n');
		}
		wait_sent();
	}
}
