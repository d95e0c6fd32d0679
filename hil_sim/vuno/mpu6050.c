/* MPU6050 on TWI: WHO_AM_I, PWR_MGMT_1 sleep and reset bits, stored config registers, the 14-byte
 * burst from ACCEL_XOUT_H, repeated start, and fault switches (absent: NACK; frozen: data held). */
#include <string.h>
#include "avr_twi.h"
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

static void mpu_twi_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	mpu6050_t *m = (mpu6050_t *)param;
	avr_twi_msg_irq_t v;
	v.u.v = value;

	if (v.u.twi.msg & TWI_COND_STOP)
		m->selected = 0;
	if (v.u.twi.msg & TWI_COND_START) {
		/* A (repeated) start: the register pointer survives, the write count restarts. */
		m->selected = 0;
		m->wbytes = 0;
		if ((v.u.twi.addr >> 1) == m->addr && m->fault != MPU_FAULT_ABSENT) {
			m->selected = 1;
			m->transactions++;
			mpu_latch(m);
			if ((v.u.twi.addr & 1) && m->ptr == MPU_REG_ACCEL_XOUT_H)
				m->bursts++;
			avr_raise_irq(m->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
		}
	}
	if (!m->selected)
		return;
	if (v.u.twi.msg & TWI_COND_WRITE) {
		avr_raise_irq(m->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
		if (m->wbytes++ == 0)
			m->ptr = v.u.twi.data & 0x7f;
		else
			mpu_write(m, m->ptr++, v.u.twi.data), m->ptr &= 0x7f;
	}
	if (v.u.twi.msg & TWI_COND_READ) {
		uint8_t d = mpu_read(m, m->ptr);
		m->ptr = (m->ptr + 1) & 0x7f;
		avr_raise_irq(m->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(TWI_COND_READ, v.u.twi.addr, d));
	}
}

static const char *mpu_irq_names[2] = {
	[TWI_IRQ_INPUT] = "8>mpu6050.out",
	[TWI_IRQ_OUTPUT] = "32<mpu6050.in",
};

void mpu6050_init(avr_t *avr, mpu6050_t *m, uint8_t addr)
{
	memset(m, 0, sizeof(*m));
	m->addr = addr;
	m->who_am_i = 0x68;
	mpu_power_on_reset(m);
	m->irq = avr_alloc_irq(&avr->irq_pool, 0, 2, mpu_irq_names);
	avr_irq_register_notify(m->irq + TWI_IRQ_OUTPUT, mpu_twi_hook, m);
}

void mpu6050_attach(avr_t *avr, mpu6050_t *m)
{
	avr_connect_irq(m->irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
	avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), m->irq + TWI_IRQ_OUTPUT);
}

void mpu6050_set_sample(mpu6050_t *m, const int16_t v[7])
{
	memcpy(m->sample, v, sizeof(m->sample));
}

void mpu6050_power_on(mpu6050_t *m)
{
	/* As mpu6050_init leaves it, on the bus it is attached to: a power cycle of the board. */
	uint8_t addr = m->addr;
	avr_irq_t *irq = m->irq;
	memset(m, 0, sizeof(*m));
	m->addr = addr;
	m->irq = irq;
	m->who_am_i = 0x68;
	mpu_power_on_reset(m);
}
