/* Writes beyond RAMEND (0x08FF): the virtual UNO must stop with its invalid-access exit code. */
#include <avr/io.h>
int main(void)
{
	volatile uint8_t *p = (volatile uint8_t *)0x0a00;
	for (;;) { *p = 1; p++; }
}
