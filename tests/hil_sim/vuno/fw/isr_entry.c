/* Interrupt entry time: a Timer1 compare interrupt made pending with interrupts off, then region 3 opens,
 * SEI, and the (naked) ISR closes it:
 *   sei 1 + the instructions run before a pending interrupt is taken + the response 4 (datasheet "Interrupt Response Time")
 *   + jmp from the vector 3 + push 2 + ldi 1. */
#include <avr/io.h>
#include <avr/interrupt.h>

ISR(TIMER1_COMPA_vect, ISR_NAKED)
{
	__asm__ volatile("push r24\n\t" "ldi r24, 3\n\t" "out %[g], r24\n\t" "pop r24\n\t" "reti\n\t"
			:: [g] "I"(_SFR_IO_ADDR(GPIOR0)));
}

int main(void)
{
	TCCR1A = 0;
	OCR1A = 50;
	TIMSK1 = _BV(OCIE1A);
	TCNT1 = 0;
	TCCR1B = _BV(WGM12) | _BV(CS10);
	while (!(TIFR1 & _BV(OCF1A))) {}
	TCCR1B = 0;                  /* the flag stays set: the interrupt is pending */
	__asm__ volatile("out %[g], %[open]\n\t" "sei\n\t" "nop\n\t" "nop\n\t" "nop\n\t"
			:: [g] "I"(_SFR_IO_ADDR(GPIOR0)), [open] "r"((uint8_t)0x83));
	cli();
	for (;;) {}
}
