/* Reads the MPU6050 over TWI at register level: WHO_AM_I, wake-up, config writes read back, then the
 * 14-byte burst from 0x3B (write pointer, repeated start, read), printed as hex over UART. */
#include <util/twi.h>
#include "uart.h"
/* The datasheet's polled driver: TWSR is valid once TWINT is set. */
static uint8_t twi_wait(void) { while (!(TWCR & _BV(TWINT))) {} return TW_STATUS; }
static uint8_t twi_start(void) { TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN); return twi_wait(); }
static void twi_stop(void) { TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN); }
static uint8_t twi_tx(uint8_t b) { TWDR = b; TWCR = _BV(TWINT) | _BV(TWEN); return twi_wait(); }
static uint8_t twi_rx(int ack) { TWCR = _BV(TWINT) | _BV(TWEN) | (ack ? _BV(TWEA) : 0); twi_wait(); return TWDR; }
/* Returns the status of the address phase; fills buf on success. */
static uint8_t mpu_read(uint8_t reg, uint8_t *buf, uint8_t n)
{
	twi_start();
	uint8_t st = twi_tx(0x68 << 1);
	if (st != TW_MT_SLA_ACK) { twi_stop(); return st; }
	twi_tx(reg);
	twi_start(); /* repeated start */
	st = twi_tx((0x68 << 1) | 1);
	if (st != TW_MR_SLA_ACK) { twi_stop(); return st; }
	for (uint8_t i = 0; i < n; i++)
		buf[i] = twi_rx(i + 1 < n);
	twi_stop();
	return st;
}
static void mpu_write(uint8_t reg, uint8_t v)
{
	twi_start(); twi_tx(0x68 << 1); twi_tx(reg); twi_tx(v); twi_stop();
}
int main(void)
{
	uint8_t b[14];
	uart_init();
	TWSR = 0; TWBR = 12; /* 400 kHz */
	uint8_t st = mpu_read(0x75, b, 1);
	uart_puts("who "); uart_hex8(st); uart_put(' '); uart_hex8(st == TW_MR_SLA_ACK ? b[0] : 0); uart_put('\n');
	if (st == TW_MR_SLA_ACK) {
		mpu_read(0x6B, b, 1);
		uart_puts("pwr "); uart_hex8(b[0]); uart_put('\n');
		mpu_write(0x6B, 0x01);
		mpu_write(0x1A, 0x03);
		mpu_write(0x1B, 0x08);
		mpu_write(0x1C, 0x10);
		mpu_read(0x1A, b, 3);
		uart_puts("cfg "); uart_hex8(b[0]); uart_hex8(b[1]); uart_hex8(b[2]); uart_put('\n');
	}
	for (;;) {
		uart_get(); /* one burst per byte received */
		st = mpu_read(0x3B, b, 14);
		uart_puts("burst "); uart_hex8(st); uart_put(' ');
		for (uint8_t i = 0; i < 14; i++) uart_hex8(b[i]);
		uart_put('\n');
	}
}
