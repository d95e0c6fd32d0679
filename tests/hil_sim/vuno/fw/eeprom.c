/* Boot counter in EEPROM byte 0: prints "ee N" after incrementing it, then echoes like echo.c. */
#include <avr/eeprom.h>
#include "uart.h"
int main(void)
{
	uart_init();
	uint8_t n = eeprom_read_byte((uint8_t *)0) + 1;
	eeprom_write_byte((uint8_t *)0, n);
	eeprom_busy_wait();
	uart_puts("ee "); uart_hex8(n); uart_put('\n');
	for (;;) uart_put(uart_get());
}
