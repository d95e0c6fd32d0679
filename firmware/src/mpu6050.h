// MPU6050 driver over hal.h's TWI: presence (WHO_AM_I), wake, ranges, DLPF, one 14-byte burst per sample.
// Every call returns in bounded time (hal's TWI waits are bounded).
#ifndef BIKE_MPU6050_H
#define BIKE_MPU6050_H
#include <stdint.h>
#include "mpu6050_registers.h"

namespace mpu6050 {

struct Sample {
    int16_t accel[3];   // X, Y, Z counts
    int16_t temp;
    int16_t gyro[3];
};
static_assert(sizeof(Sample) == 14, "a Sample is the 14-byte burst, word for word");

enum : int8_t {
    OK = 0,
    ERR_BUS = -1,        // NACK, timeout or bus error (hal TWI code in last_bus_error())
    ERR_WHO_AM_I = -2,   // a device answered with an unknown WHO_AM_I
    ERR_VERIFY = -3,     // a configuration register did not read back
};

class Mpu6050 {
public:
    constexpr explicit Mpu6050(uint8_t addr7 = 0x68) : addr(addr7), who(0), clone(false), bus_err(0) {}
    // Probe, wake (PLL clock), +-2 g, +-250 deg/s, DLPF_CFG dlpf (0..6), sample divider 0; read back.
    int8_t begin(uint8_t dlpf);
    // One burst from ACCEL_XOUT_H into *into, interrupt-driven (hal's TWI): start_read() returns at once,
    // finish_read() says whether *into now holds the sample, waiting (bounded) for it or (wait false) as it
    // is now: a burst still running then is a bus timeout.
    void start_read(Sample* into);
    int8_t finish_read(bool wait);
    uint8_t who_am_i() const { return who; }
    bool is_clone() const { return clone; }  // 0x98 / 0x70 accepted and noted
    int8_t last_bus_error() const { return bus_err; }
    uint8_t address() const { return addr; }
    void set_address(uint8_t addr7) { addr = addr7; }  // imu_address: probe there from the next begin()
private:
    int8_t write_verify(Reg r, uint8_t v);
    uint8_t addr, who;
    bool clone;
    int8_t bus_err;
};

}  // namespace mpu6050

#endif
