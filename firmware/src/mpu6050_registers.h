// MPU6050 register map (InvenSense RM-MPU-6000A-00 rev 4.2): only what the driver uses, typed.
#ifndef BIKE_MPU6050_REGISTERS_H
#define BIKE_MPU6050_REGISTERS_H
#include <stdint.h>

namespace mpu6050 {

enum class Reg : uint8_t {
    SMPLRT_DIV = 0x19,     // sample rate = gyro rate / (1 + SMPLRT_DIV)
    CONFIG = 0x1A,         // bits 2:0 DLPF_CFG
    GYRO_CONFIG = 0x1B,    // bits 4:3 FS_SEL
    ACCEL_CONFIG = 0x1C,   // bits 4:3 AFS_SEL
    ACCEL_XOUT_H = 0x3B,   // first of the 14-byte burst: accel X,Y,Z, TEMP, gyro X,Y,Z (big-endian int16)
    PWR_MGMT_1 = 0x6B,
    WHO_AM_I = 0x75,
};

// PWR_MGMT_1
static const uint8_t PWR_DEVICE_RESET = 0x80;
static const uint8_t PWR_SLEEP = 0x40;
static const uint8_t PWR_CLKSEL_PLL_XGYRO = 0x01;  // PLL on the X gyro: the datasheet's recommended clock

// GYRO_CONFIG FS_SEL / ACCEL_CONFIG AFS_SEL (bits 4:3)
static const uint8_t GYRO_FS_250DPS = 0 << 3;   // 131 LSB/(deg/s)
static const uint8_t ACCEL_FS_2G = 0 << 3;      // 16384 LSB/g

static const uint8_t DLPF_MAX = 6;              // 0: 260 Hz accel / 256 Hz gyro (the paper's), 6: 5 Hz

// WHO_AM_I: genuine parts read 0x68; common clones read 0x98 or 0x70 (and work with this driver).
static const uint8_t WHO_GENUINE = 0x68;
static const uint8_t WHO_CLONE_98 = 0x98;
static const uint8_t WHO_CLONE_70 = 0x70;

static const uint8_t BURST_LEN = 14;

static const int16_t ACCEL_LSB_PER_G = 16384;
static const int16_t GYRO_LSB_PER_DPS = 131;

}  // namespace mpu6050

#endif
