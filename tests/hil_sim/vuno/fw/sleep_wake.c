/* SLEEP in idle mode (datasheet "Power Management and Sleep Modes", "Interrupt Response Time"): Timer1
 * counts CPU cycles through the sleep and its compare interrupt wakes the core; the ISR records TCNT1 as
 * its first act, i.e. the cycles from the compare match to there. Awake (phase 1: a loop of one-cycle
 * nops) the latency is the response and the ISR's prologue; asleep (phase 2) 4 cycles more. Phase 3:
 * SLEEP with SE clear is a no-op (the loop keeps running, never asleep). Then it spins with interrupts off. */
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/sleep.h>

volatile uint8_t lat[24];
volatile uint8_t n;
volatile uint16_t passes_se_clear;

ISR(TIMER1_COMPA_vect)
{
	uint8_t t = TCNT1L;
	if (n < sizeof(lat))
		lat[n++] = t;
}

#define NOP8 "nop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\t"

int main(void)
{
	TCCR1A = 0;
	OCR1A = 999;                          /* a compare match every 1000 cycles (CTC, no prescaler) */
	TIMSK1 = _BV(OCIE1A);
	TCNT1 = 0;
	TCCR1B = _BV(WGM12) | _BV(CS10);
	sei();
	while (n < 8)
		__asm__ volatile(NOP8 NOP8 NOP8 NOP8);
	set_sleep_mode(SLEEP_MODE_IDLE);
	sleep_enable();
	while (n < 16)
		sleep_cpu();
	sleep_disable();                      /* SE clear: SLEEP does nothing */
	while (n < 24) {
		sleep_cpu();
		passes_se_clear++;
	}
	cli();
	for (;;) {}
}
