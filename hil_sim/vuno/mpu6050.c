/* MPU6050 on the TWI bus (twi.h): WHO_AM_I, PWR_MGMT_1 sleep and reset bits, stored config registers, the
 * 14-byte burst from ACCEL_XOUT_H, repeated start, and fault switches (absent: NACK; frozen: data held). */
#include <string.h>
#include "mpu6050.h"

static void mpu_power_on_reset(mpu6050_t *m)
{
	memset(m->regs, 0, sizeof(m->regs));
	m->regs[MPU_REG_PWR_MGMT_1] = 0x40; /* the chip wakes up asleep */
	m->ptr = 0;
}

/* Copy the simulator's sample into the data registers. Done at the start of each addressed
 * transaction so that a burst read sees one consistent sample, as the chip's shadow registers do.
 * A sleeping chip does not update its data registers, nor does a frozen one. */
static void mpu_latch(mpu6050_t *m)
{
	if (m->fault == MPU_FAULT_FROZEN || (m->regs[MPU_REG_PWR_MGMT_1] & 0x40))
		return;
	for (int i = 0; i < 7; i++) {
		m->regs[MPU_REG_ACCEL_XOUT_H + 2 * i] = (uint8_t)((uint16_t)m->sample[i] >> 8);
		m->regs[MPU_REG_ACCEL_XOUT_H + 2 * i + 1] = (uint8_t)((uint16_t)m->sample[i] & 0xff);
	}
}

static uint8_t mpu_read(mpu6050_t *m, uint8_t reg)
{
	if (reg == MPU_REG_WHO_AM_I)
		return m->who_am_i;
	return m->regs[reg & 0x7f];
}

static void mpu_write(mpu6050_t *m, uint8_t reg, uint8_t v)
{
	reg &= 0x7f;
	if (reg == MPU_REG_WHO_AM_I || (reg >= MPU_REG_ACCEL_XOUT_H && reg < MPU_REG_ACCEL_XOUT_H + 14))
		return; /* read-only */
	if (reg == MPU_REG_PWR_MGMT_1 && (v & 0x80)) {
		mpu_power_on_reset(m); /* DEVICE_RESET self-clears and restores defaults */
		return;
	}
	m->regs[reg] = v;
}

/* Bus callbacks (twi.h): each is called when the phase it answers ends. */
static int mpu_bus_start(void *ctx, uint8_t sla)
{
	mpu6050_t *m = (mpu6050_t *)ctx;
	/* A (repeated) start: the register pointer survives, the write count restarts. */
	m->selected = 0;
	m->wbytes = 0;
	if ((sla >> 1) != m->addr || m->fault == MPU_FAULT_ABSENT)
		return 0;
	m->selected = 1;
	m->transactions++;
	mpu_latch(m);
	if ((sla & 1) && m->ptr == MPU_REG_ACCEL_XOUT_H)
		m->bursts++;
	return 1;
}

static int mpu_bus_write(void *ctx, uint8_t byte)
{
	mpu6050_t *m = (mpu6050_t *)ctx;
	if (!m->selected)
		return 0;
	if (m->wbytes++ == 0)
		m->ptr = byte & 0x7f;
	else {
		mpu_write(m, m->ptr, byte);
		m->ptr = (m->ptr + 1) & 0x7f;
	}
	return 1;
}

static uint8_t mpu_bus_read(void *ctx, int master_ack)
{
	(void)master_ack; /* the chip sends the next register either way; a NACK just ends the burst */
	mpu6050_t *m = (mpu6050_t *)ctx;
	if (!m->selected)
		return 0xFF;
	uint8_t d = mpu_read(m, m->ptr);
	m->ptr = (m->ptr + 1) & 0x7f;
	return d;
}

static void mpu_bus_stop(void *ctx)
{
	((mpu6050_t *)ctx)->selected = 0;
}

void mpu6050_init(mpu6050_t *m, uint8_t addr)
{
	memset(m, 0, sizeof(*m));
	m->addr = addr;
	m->who_am_i = 0x68;
	mpu_power_on_reset(m);
	m->slave.addr7 = addr;
	m->slave.ctx = m;
	m->slave.start = mpu_bus_start;
	m->slave.write = mpu_bus_write;
	m->slave.read = mpu_bus_read;
	m->slave.stop = mpu_bus_stop;
}

void mpu6050_set_sample(mpu6050_t *m, const int16_t v[7])
{
	memcpy(m->sample, v, sizeof(m->sample));
}

void mpu6050_power_on(mpu6050_t *m)
{
	/* As mpu6050_init leaves it, on the bus it is attached to: a power cycle of the board. */
	uint8_t addr = m->addr;
	twi_slave_t slave = m->slave;
	memset(m, 0, sizeof(*m));
	m->addr = addr;
	m->slave = slave;
	m->who_am_i = 0x68;
	mpu_power_on_reset(m);
}
