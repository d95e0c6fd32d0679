/* Runs forever (for the time limits and the benchmark) like the bike firmware: a Timer2 1 kHz control
 * tick marked as region 1 doing float work, and x4 encoder decoding on INT0/INT1 (any change). */
#include <avr/interrupt.h>
#include <avr/io.h>
volatile float x = 0.5f, y;
volatile int32_t enc_count;
ISR(TIMER2_COMPA_vect)
{
	GPIOR0 = 0x81;
	float a = x;
	for (uint8_t i = 0; i < 20; i++) a = a * 0.999f + 0.001f;
	y = a;
	GPIOR0 = 0x01;
}
ISR(INT0_vect)
{
	static uint8_t last;
	static const int8_t table[16] = { 0, -1, 1, 0, 1, 0, 0, -1, -1, 0, 0, 1, 0, 1, -1, 0 };
	uint8_t now = (uint8_t)(((PIND >> 2) & 1) << 1 | ((PIND >> 3) & 1));
	enc_count += table[last << 2 | now];
	last = now;
}
ISR(INT1_vect, ISR_ALIASOF(INT0_vect));
int main(void)
{
	EICRA = _BV(ISC00) | _BV(ISC10); /* any change: also keeps simavr from polling low levels */
	EIMSK = _BV(INT0) | _BV(INT1);
	TCCR2A = _BV(WGM21);          /* CTC */
	OCR2A = 249;                  /* 16 MHz / 64 / 250 = 1 kHz */
	TCCR2B = _BV(CS22);           /* /64 */
	TIMSK2 = _BV(OCIE2A);
	sei();
	for (;;) {}
}
