/* The TWI as the datasheet drives it, polled, with no simulator workaround: one command byte from the
 * UART and its arguments, then one bus transaction, its status codes printed as hex over the UART.
 *   'b' TWBR TWPS   14-byte burst from the MPU6050 (pointer write, repeated START, read), in region 1;
 *                   also TWSR and TWINT right after two TWCR writes (the TWI is busy then)
 *   'w'             SLA+W to 0x69 (nobody there), a data byte anyway, STOP
 *   'r'             SLA+R to 0x69, STOP */
#include <util/twi.h>
#include "uart.h"

#define START (_BV(TWINT) | _BV(TWSTA) | _BV(TWEN))
#define NEXT (_BV(TWINT) | _BV(TWEN))
#define NEXT_ACK (_BV(TWINT) | _BV(TWEN) | _BV(TWEA))

static uint8_t st[24], nst, busy[4];

static uint8_t go(uint8_t cr)
{
	TWCR = cr;
	while (!(TWCR & _BV(TWINT))) {}
	return st[nst++] = TW_STATUS;
}

static void stop(void)
{
	TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
	while (TWCR & _BV(TWSTO)) {}
}

static void burst(uint8_t *b)
{
	GPIOR0 = 0x81;
	TWCR = START;
	busy[0] = TWSR; busy[1] = TWCR & _BV(TWINT);   /* START under way: no status yet */
	while (!(TWCR & _BV(TWINT))) {}
	st[nst++] = TW_STATUS;
	TWDR = 0x68 << 1;
	TWCR = NEXT;
	busy[2] = TWSR; busy[3] = TWCR & _BV(TWINT);   /* SLA+W being sent */
	while (!(TWCR & _BV(TWINT))) {}
	st[nst++] = TW_STATUS;
	TWDR = 0x3B;
	go(NEXT);
	go(START);
	TWDR = (0x68 << 1) | 1;
	go(NEXT);
	for (uint8_t i = 0; i < 14; i++) {
		go(i < 13 ? NEXT_ACK : NEXT);
		b[i] = TWDR;
	}
	stop();
	GPIOR0 = 0x01;
}

static void print_statuses(void)
{
	uart_puts("st");
	for (uint8_t i = 0; i < nst; i++) { uart_put(' '); uart_hex8(st[i]); }
	uart_put('\n');
}

int main(void)
{
	uint8_t b[14];
	uart_init();
	TWCR = _BV(TWEN);
	go(START);                 /* wake the MPU6050 (PWR_MGMT_1 = 0) so that its data registers follow */
	TWDR = 0x68 << 1; go(NEXT);
	TWDR = 0x6B; go(NEXT);
	TWDR = 0x00; go(NEXT);
	stop();
	for (;;) {
		uint8_t c = uart_get();
		nst = 0;
		if (c == 'b') {
			TWBR = uart_get();
			TWSR = uart_get() & 3;
			burst(b);
			print_statuses();
			uart_puts("data ");
			for (uint8_t i = 0; i < 14; i++) uart_hex8(b[i]);
			uart_puts("\nbusy ");
			for (uint8_t i = 0; i < 4; i++) uart_hex8(busy[i]);
			uart_put('\n');
		} else if (c == 'w') {
			go(START);
			TWDR = 0x69 << 1;
			go(NEXT);
			TWDR = 0x55;
			go(NEXT);
			stop();
			print_statuses();
		} else if (c == 'r') {
			go(START);
			TWDR = (0x69 << 1) | 1;
			go(NEXT);
			stop();
			print_statuses();
		}
	}
}
