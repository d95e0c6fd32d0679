// The MPU6050 as the tick sees it: present (probed, re-probed every IMU_RETRY_TICKS while disarmed),
// healthy (no IMU_ABSENT or IMU_STALE latched) and the last sample. In the HIL build the HIL_SENSOR
// frame stands in for the bus read. A fault found here stops the motor before the core step.
#ifndef BIKE_SENSOR_H
#define BIKE_SENSOR_H
#include <stdint.h>
#include "mpu6050.h"
#include "proto/protocol_gen.h"

namespace sensor {
void begin();             // setup(): bus and chip (bike), or the simulator's frames decide (HIL)
bool ok();                // a live sample this tick and no IMU fault latched: the motor may run, ARM may
// Bike: start() begins a burst (interrupt-driven: the bus works while the CPU computes); read() takes the
// burst started last (wait: until it has ended, bounded; else as it is now: one still running is a bus
// timeout); an absent chip: probe() re-probes it while disarmed. False only when a read was tried and
// failed; *s then holds the last sample (also when no burst was started).
void start();
bool read(mpu6050::Sample* s, bool wait);
void probe();             // between ticks: the re-probe of an absent MPU6050 that read() asked for
// HIL: the frame's words, or its fault injection (IMU_NACK: a failed read, IMU_FROZEN: the last sample).
bool from_hil(const ProtoHilSensor& in, mpu6050::Sample* s);
// The health checks on this tick's sample: a failed read latches IMU_ABSENT, identical bursts for the
// stale limit IMU_STALE (each stops the motor at once).
void check(const mpu6050::Sample& s, bool read_ok);
void set_stale_ticks(uint16_t ticks);  // imu_timeout_ms in ticks of the loop
void set_dlpf(uint8_t dlpf);           // imu_dlpf now (bike: a failed write is IMU_ABSENT)
void clear_faults();                   // CLEAR_FAULTS: stale count restarts, re-probe (bike) at the next tick
// Bring-up (docs/bringup.md): the chip's address (re-probed at the next tick), how the board is mounted
// (imu_upside_down, then imu_yaw_deg in quarter turns: the samples are turned into the bike's axes), and
// SENSOR_RAW (the last burst as the chip gave it, the encoder as counted, what the probe found).
void set_address(uint8_t addr7);
void set_mount(uint8_t quarter_turns, bool upside_down);
void send_raw(int32_t encoder_raw);
}

#endif
