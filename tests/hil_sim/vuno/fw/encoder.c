/* x4 quadrature decoding on INT0 (PD2 = A) and INT1 (PD3 = B), any-change interrupts. */
#include <avr/interrupt.h>
#include <avr/io.h>
volatile int32_t enc_count;
volatile uint32_t enc_edges;
static uint8_t last;
static void step(void)
{
	/* state = A<<1 | B in Gray order 00,10,11,01 -> index 0,1,2,3 */
	static const int8_t table[16] = { 0, -1, 1, 0, 1, 0, 0, -1, -1, 0, 0, 1, 0, 1, -1, 0 };
	uint8_t now = (uint8_t)(((PIND >> 2) & 1) << 1 | ((PIND >> 3) & 1));
	enc_count += table[last << 2 | now];
	enc_edges++;
	last = now;
}
ISR(INT0_vect) { step(); }
ISR(INT1_vect, ISR_ALIASOF(INT0_vect)); /* one body: identical ISRs merged by gcc would nest via reti */
int main(void)
{
	DDRD &= ~(_BV(2) | _BV(3));
	last = (uint8_t)(((PIND >> 2) & 1) << 1 | ((PIND >> 3) & 1));
	EICRA = _BV(ISC00) | _BV(ISC10);
	EIMSK = _BV(INT0) | _BV(INT1);
	sei();
	for (;;) {}
}
