/* Runs forever (for the time limits) with a Timer2 1 kHz control tick marked as region 1 doing some
 * float work, like the bike firmware's control step. */
#include <avr/interrupt.h>
#include <avr/io.h>
volatile float x = 0.5f, y;
ISR(TIMER2_COMPA_vect)
{
	GPIOR0 = 0x81;
	float a = x;
	for (uint8_t i = 0; i < 20; i++) a = a * 0.999f + 0.001f;
	y = a;
	GPIOR0 = 0x01;
}
int main(void)
{
	TCCR2A = _BV(WGM21);          /* CTC */
	OCR2A = 249;                  /* 16 MHz / 64 / 250 = 1 kHz */
	TCCR2B = _BV(CS22);           /* /64 */
	TIMSK2 = _BV(OCIE2A);
	sei();
	for (;;) {}
}
