#include "sensor.h"
#include <string.h>
#include "app.h"
#include "hal.h"
#include "motor.h"
#include "pins.h"

namespace sensor {
namespace {
const uint16_t IMU_RETRY_TICKS = 250;  // re-probe an absent MPU6050 this often (while disarmed)

mpu6050::Mpu6050 imu(MPU6050_ADDR);
bool imu_init_ok, imu_ok;
mpu6050::Sample last_sample;
uint16_t same_ticks, stale_ticks, retry_ticks;

bool imu_faulted() { return (app::safety.faults & (PROTO_FAULT_IMU_STALE | PROTO_FAULT_IMU_ABSENT)) != 0; }
}  // namespace

bool ok() { return imu_ok; }

void set_stale_ticks(uint16_t ticks) { stale_ticks = ticks; }

void begin() {
#if BIKE_HIL
    imu_init_ok = imu_ok = true;  // the simulator's frames decide
#else
    hal::twi_init(400000UL);
    imu_init_ok = imu.begin((uint8_t)app::params.get_int(PROTO_PARAM_IMU_DLPF)) == mpu6050::OK;
    imu_ok = imu_init_ok;
    if (!imu_init_ok) app::safety.raise(PROTO_FAULT_IMU_ABSENT);
#endif
}

#if !BIKE_HIL
bool read(mpu6050::Sample* out) {
    if (!imu_init_ok && !app::safety.armed && ++retry_ticks >= IMU_RETRY_TICKS) {
        retry_ticks = 0;
        imu_init_ok = imu.begin((uint8_t)app::params.get_int(PROTO_PARAM_IMU_DLPF)) == mpu6050::OK;
        imu_ok = imu_init_ok && !imu_faulted();
    }
    *out = last_sample;   // nothing read: the last sample is held, the motor stays off
    bool read_ok = true;  // false only when a read was tried and failed
    if (imu_init_ok) {
        MARK_OPEN(REGION_I2C);
        read_ok = imu.read(out) == mpu6050::OK;
        MARK_CLOSE(REGION_I2C);
        if (!read_ok) {
            imu_init_ok = false;  // re-probed while disarmed
            *out = last_sample;
        }
    }
    if (!imu_init_ok) imu_ok = false;
    return read_ok;
}
#else
bool from_hil(const ProtoHilSensor& in, mpu6050::Sample* out) {
    mpu6050::Sample& s = *out;
    bool read_ok = !(in.fault_inject & PROTO_HIL_FAULT_IMU_NACK);
    if (in.fault_inject & PROTO_HIL_FAULT_IMU_FROZEN) {
        s = last_sample;
    } else {
        for (uint8_t i = 0; i < 3; i++) { s.accel[i] = in.accel[i]; s.gyro[i] = in.gyro[i]; }
        s.temp = in.temp;
    }
    if (!read_ok) s = last_sample;
    return read_ok;
}
#endif

void check(const mpu6050::Sample& s, bool read_ok) {
    if (!read_ok) {
        imu_ok = false;
        if (app::safety.raise(PROTO_FAULT_IMU_ABSENT)) motor::stop();  // off now, not after the core step
    } else if (imu_init_ok) {
        if (memcmp(&s, &last_sample, sizeof s) == 0) {
            // A live MPU6050 never gives two identical 14-byte bursts (noise on every axis and the
            // temperature): identical data for imu_timeout_ms means the chip stopped sampling.
            if (same_ticks < 0xFFFF) same_ticks++;
            if (same_ticks >= stale_ticks) {
                imu_ok = false;
                if (app::safety.raise(PROTO_FAULT_IMU_STALE)) motor::stop();  // off now, not after the core step
            }
        } else {
            same_ticks = 0;
            imu_ok = !imu_faulted();
        }
        last_sample = s;
    }
}

void set_dlpf(uint8_t dlpf) {
#if !BIKE_HIL
    if (imu_init_ok && hal::twi_write_reg(MPU6050_ADDR, (uint8_t)mpu6050::Reg::CONFIG, dlpf)) {
        imu_ok = false;
        app::safety.raise(PROTO_FAULT_IMU_ABSENT);
    }
#else
    (void)dlpf;
#endif
}

void clear_faults() {
    same_ticks = 0;
    if (BIKE_HIL) imu_ok = imu_init_ok = true;  // the next HIL_SENSOR decides
    else retry_ticks = IMU_RETRY_TICKS;          // re-probe at the next tick
}

}  // namespace sensor
