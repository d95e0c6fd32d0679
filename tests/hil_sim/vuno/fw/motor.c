/* Timer1 fast PWM, TOP = ICR1 = 799 (20 kHz), OC1A non-inverting; DIR on PB0. The duty and direction
 * come from the two bytes received over UART: duty = OCR1A = byte * 4, dir = second byte & 1. */
#include "uart.h"
int main(void)
{
	uart_init();
	DDRB |= _BV(PB1) | _BV(PB0);
	ICR1 = 799;
	OCR1A = 200;
	TCCR1A = _BV(COM1A1) | _BV(WGM11);
	TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
	PORTB |= _BV(PB0);
	uart_puts("pwm\n");
	for (;;) {
		uint8_t d = uart_get(), r = uart_get();
		OCR1A = (uint16_t)d * 4;
		if (r & 1) PORTB |= _BV(PB0); else PORTB &= ~_BV(PB0);
		uart_put('k');
	}
}
