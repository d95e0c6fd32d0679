/* A runaway recursion: the stack grows down through .bss into the I/O and register file; the virtual
 * UNO must stop it with a clear message instead of running garbage. */
#include <stdint.h>
__attribute__((noinline)) static uint16_t down(volatile uint8_t *p, uint16_t n)
{
	volatile uint8_t pad[16];
	pad[0] = (uint8_t)n;
	return down(pad, n + 1) + *p;
}
int main(void)
{
	volatile uint8_t x = 1;
	return down(&x, 0);
}
