/* MPU6050 register-level model, a slave on the vuno's TWI bus (twi.h). */
#ifndef VUNO_MPU6050_H
#define VUNO_MPU6050_H
#include <stdint.h>
#include "twi.h"

enum { MPU_FAULT_NONE = 0, MPU_FAULT_ABSENT, MPU_FAULT_FROZEN, MPU_FAULT_STUCK };

/* Register addresses used by the model (datasheet register map, rev 4.2). */
enum {
	MPU_REG_SMPLRT_DIV = 0x19, MPU_REG_CONFIG = 0x1A, MPU_REG_GYRO_CONFIG = 0x1B,
	MPU_REG_ACCEL_CONFIG = 0x1C, MPU_REG_ACCEL_XOUT_H = 0x3B, MPU_REG_PWR_MGMT_1 = 0x6B,
	MPU_REG_WHO_AM_I = 0x75,
};

typedef struct mpu6050_t {
	twi_slave_t slave;       /* attach with twi_attach(bus, &m->slave) */
	uint8_t addr;            /* 7-bit bus address */
	uint8_t who_am_i;        /* 0x68 genuine; clones answer 0x98 or 0x70 */
	int fault;               /* MPU_FAULT_* */
	uint8_t regs[128];
	int16_t sample[7];       /* ax ay az temp gx gy gz, raw counts as the chip's registers hold them */
	int selected;            /* 1 while addressed in the current transaction */
	int wbytes;              /* bytes written since the last (repeated) start */
	uint8_t ptr;             /* register pointer, auto-incremented */
	uint32_t transactions;   /* addressed starts acknowledged */
	uint32_t bursts;         /* reads that started at ACCEL_XOUT_H */
} mpu6050_t;

void mpu6050_init(mpu6050_t *m, uint8_t addr);
void mpu6050_set_sample(mpu6050_t *m, const int16_t v[7]);
void mpu6050_power_on(mpu6050_t *m);   /* state as after mpu6050_init (a board power cycle), on its bus */
#endif
