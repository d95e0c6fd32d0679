#include "mpu6050.h"
#include "hal.h"

namespace mpu6050 {

int8_t Mpu6050::write_verify(Reg r, uint8_t v) {
    int8_t e = hal::twi_write_reg(addr, (uint8_t)r, v);
    if (e) { bus_err = e; return ERR_BUS; }
    uint8_t back = 0;
    e = hal::twi_read_regs(addr, (uint8_t)r, &back, 1);
    if (e) { bus_err = e; return ERR_BUS; }
    return back == v ? OK : ERR_VERIFY;
}

int8_t Mpu6050::begin(uint8_t dlpf) {
    if (dlpf > DLPF_MAX) dlpf = 0;
    uint8_t w = 0;
    int8_t e = hal::twi_read_regs(addr, (uint8_t)Reg::WHO_AM_I, &w, 1);
    if (e) { bus_err = e; who = 0; return ERR_BUS; }
    who = w;
    if (w != WHO_GENUINE && w != WHO_CLONE_98 && w != WHO_CLONE_70) return ERR_WHO_AM_I;
    clone = (w != WHO_GENUINE);
    // Wake: clear SLEEP, PLL with the X gyro as clock (more stable than the internal 8 MHz oscillator).
    if ((e = write_verify(Reg::PWR_MGMT_1, PWR_CLKSEL_PLL_XGYRO))) return e;
    if ((e = write_verify(Reg::SMPLRT_DIV, 0))) return e;
    if ((e = write_verify(Reg::CONFIG, dlpf))) return e;
    if ((e = write_verify(Reg::GYRO_CONFIG, GYRO_FS_250DPS))) return e;
    if ((e = write_verify(Reg::ACCEL_CONFIG, ACCEL_FS_2G))) return e;
    return OK;
}

// The Sample is seven int16s in the chip's register order (accel X Y Z, temperature, gyro X Y Z).
void Mpu6050::start_read(Sample* into) {
    hal::twi_read_words_start(addr, (uint8_t)Reg::ACCEL_XOUT_H, &into->accel[0], BURST_LEN / 2);
}

int8_t Mpu6050::finish_read(bool wait) {
    int8_t e = hal::twi_read_result(wait);
    if (e) { bus_err = e; return ERR_BUS; }
    return OK;
}

}  // namespace mpu6050
