/* Marked regions of known length (GPIOR0 markers, docs/architecture.md), a known stack depth, then a
 * graceful stop (sleep with interrupts disabled). */
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/interrupt.h>
#include <string.h>
__attribute__((noinline)) static uint8_t deep(volatile uint8_t *p, uint8_t n)
{
	volatile uint8_t buf[300];
	memset((void *)buf, n, sizeof(buf));
	return buf[n] + (p ? *p : 0);
}
int main(void)
{
	for (uint8_t k = 0; k < 3; k++) {
		/* region 3: 10 nops + (ldi; 100 x (dec, brne)) = 10 + 1 + 100*3 - 1 = 310 cycles */
		__asm__ volatile(
			"out %[g], %[open]\n\t"
			"nop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\tnop\n\t"
			"ldi r24, 100\n"
			"1: dec r24\n\t"
			"brne 1b\n\t"
			"out %[g], %[close]\n\t"
			:: [g] "I"(_SFR_IO_ADDR(GPIOR0)), [open] "r"((uint8_t)0x83), [close] "r"((uint8_t)0x03) : "r24");
		/* region 4: empty pair = 0 cycles */
		__asm__ volatile("out %[g], %[o]\n\tout %[g], %[c]\n\t"
			:: [g] "I"(_SFR_IO_ADDR(GPIOR0)), [o] "r"((uint8_t)0x84), [c] "r"((uint8_t)0x04));
	}
	deep(0, 7);
	cli();
	sleep_enable();
	sleep_cpu();
	return 0;
}
