/* Says "boot" after each reset, then echoes every byte it receives. */
#include "uart.h"
int main(void)
{
	uart_init();
	uart_puts("boot\n");
	for (;;)
		uart_put(uart_get());
}
