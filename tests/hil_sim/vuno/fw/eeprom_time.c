/* Ten EEPROM byte writes inside marked region 6 (each waits for the previous one, as avr-libc does), then a
 * graceful stop: the region lasts ten programming times (3.4 ms each on the chip). */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
int main(void)
{
	GPIOR0 = 0x86;
	for (uint8_t i = 0; i < 10; i++)
		eeprom_write_byte((uint8_t *)(uintptr_t)i, (uint8_t)(0x40 + i));
	eeprom_busy_wait();
	GPIOR0 = 0x06;
	cli();
	sleep_enable();
	sleep_cpu();
	return 0;
}
