/* A known stack low-water mark, recorded by the program itself: deep() reserves a 200-byte buffer but
 * writes only its top byte (a painted scan from RAMEND down stops there), and a timer interrupt arrives
 * while main() waits. The test compares the profiler's figures with the SP values stored here. */
#include <avr/io.h>
#include <avr/interrupt.h>

volatile uint16_t deep_sp, isr_sp, wait_sp;
volatile uint8_t ticks;

__attribute__((noinline)) static uint8_t deep(uint8_t n)
{
	volatile uint8_t buf[200];
	buf[199] = n;
	deep_sp = SP;   /* the deepest point of the run: nothing is called from here */
	return buf[199];
}

ISR(TIMER0_COMPA_vect)
{
	isr_sp = SP;    /* after the handler's prologue pushes; it calls nothing */
	ticks++;
}

int main(void)
{
	deep(3);
	TCCR0A = 1 << WGM01;   /* CTC, an interrupt every 100 cycles */
	OCR0A = 99;
	TIMSK0 = 1 << OCIE0A;
	TCCR0B = 1 << CS00;
	wait_sp = SP;
	sei();
	while (ticks < 5)
		;
	cli();
	for (;;)   /* stays alive (no sleep: the vuno would exit) so that the test can read the RAM */
		;
}
