#include "sensor.h"
#include <stddef.h>
#include <string.h>
#include "app.h"
#include "hal.h"
#include "link_tx.h"
#include "motor.h"
#include "pins.h"

namespace sensor {
namespace {
const uint16_t IMU_RETRY_TICKS = 250;  // re-probe an absent MPU6050 this often (while disarmed)

mpu6050::Mpu6050 imu(MPU6050_ADDR);
bool imu_init_ok, imu_ok;
mpu6050::Sample last_sample;   // in the bike's axes (what the stale check compares)
mpu6050::Sample raw_sample;    // as the chip gave it (SENSOR_RAW); the bike's bursts land here
uint16_t same_ticks, stale_ticks, retry_ticks;
int8_t probe_result;           // mpu6050::begin()'s last result (bike build)
#if !BIKE_HIL
bool in_flight;                // a burst started by start() and not yet taken by read()
bool probe_due;                // read() asks for a re-probe, probe() runs it
#endif

bool imu_faulted() { return (app::safety.faults & (PROTO_FAULT_IMU_STALE | PROTO_FAULT_IMU_ABSENT)) != 0; }

// The four axes the core reads (accelerometer Y and Z: the roll; gyro X and Z: roll and yaw rate) in the
// bike's frame, each a chip axis (bits 0-1) and a sign (bit 2), set by set_mount(). The registers saturate,
// so does the negation.
const uint8_t NEG = 4;
uint8_t sel_ay = 1, sel_az = 2, sel_gx = 0, sel_gz = 2;
bool as_chip = true;  // the selections above are the chip's own axes (the default): nothing to remap

__attribute__((noinline)) int16_t axis(const int16_t* v, uint8_t sel) {
    int16_t x = v[sel & 3];
    return !(sel & NEG) ? x : x == -32768 ? 32767 : (int16_t)-x;
}

// The sample the rest of the firmware sees: the bike's axes on the four the core reads (accel X and gyro Y
// stay the chip's: nothing reads them); the raw one is kept for SENSOR_RAW.
void mount(mpu6050::Sample* s) {
    raw_sample = *s;
    if (as_chip) return;  // (the four selections of every tick cost about 180 cycles)
    s->accel[1] = axis(raw_sample.accel, sel_ay);
    s->accel[2] = axis(raw_sample.accel, sel_az);
    s->gyro[0] = axis(raw_sample.gyro, sel_gx);
    s->gyro[2] = axis(raw_sample.gyro, sel_gz);
}
}  // namespace

bool ok() { return imu_ok; }

void set_stale_ticks(uint16_t ticks) { stale_ticks = ticks; }

void begin() {
#if BIKE_HIL
    imu_init_ok = imu_ok = true;  // the simulator's frames decide
#else
    hal::twi_init(400000UL);
    imu_init_ok = (probe_result = imu.begin((uint8_t)app::params.get_int(PROTO_PARAM_IMU_DLPF))) == mpu6050::OK;
    imu_ok = imu_init_ok;
    if (!imu_init_ok) app::safety.raise(PROTO_FAULT_IMU_ABSENT);
#endif
}

#if !BIKE_HIL
void start() {
    if (!imu_init_ok) return;
    imu.start_read(&raw_sample);  // TWI_vect fills it: no other buffer (RAM is the stack's)
    in_flight = true;
}

bool read(mpu6050::Sample* out, bool wait) {
    if (!imu_init_ok) {
        in_flight = false;  // a burst begun before the chip was dropped (imu_address) is not this chip's
        if (!app::safety.armed && ++retry_ticks >= IMU_RETRY_TICKS) {
            retry_ticks = 0;
            probe_due = true;  // probe() runs it between ticks
        }
    }
    *out = last_sample;   // nothing read: the last sample is held, the motor stays off
    bool read_ok = true;  // false only when a read was tried and failed
    if (imu_init_ok && in_flight) {
        in_flight = false;
        if (wait) MARK_OPEN(REGION_I2C_WAIT);
        read_ok = imu.finish_read(wait) == mpu6050::OK;
        if (wait) MARK_CLOSE(REGION_I2C_WAIT);
        if (!read_ok) {
            imu_init_ok = false;  // re-probed while disarmed
            probe_result = mpu6050::ERR_BUS;
            *out = last_sample;
        } else {
            *out = raw_sample;
            mount(out);
        }
    }
    if (!imu_init_ok) imu_ok = false;
    return read_ok;
}

// The re-probe of an absent MPU6050 (disarmed only) between ticks: WHO_AM_I and five verified register
// writes, a dozen polled bus transactions (about 1 ms at 400 kHz, on a chip and on the timing-true virtual
// UNO), more than a 1 kHz tick could carry beside its own work. It delays one step, while disarmed.
void probe() {
    if (!probe_due) return;
    probe_due = false;
    if (app::safety.armed) return;
    imu_init_ok = (probe_result = imu.begin((uint8_t)app::params.get_int(PROTO_PARAM_IMU_DLPF))) == mpu6050::OK;
    imu_ok = imu_init_ok && !imu_faulted();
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
    else if (!(in.fault_inject & PROTO_HIL_FAULT_IMU_FROZEN)) mount(out);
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
    if (imu_init_ok && hal::twi_write_reg(imu.address(), (uint8_t)mpu6050::Reg::CONFIG, dlpf)) {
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

void set_address(uint8_t addr7) {
#if !BIKE_HIL
    // the chip answering there already (PARAM_LOAD_DEFAULTS, a load of the same value): kept, not dropped
    // for a re-probe (a dozen polled transactions, ~1 ms between ticks, with frames arriving at line rate)
    if (imu_init_ok && addr7 == imu.address()) return;
#endif
    imu.set_address(addr7);
#if !BIKE_HIL
    imu_init_ok = imu_ok = false;   // probed there at the next tick (setup(): by begin())
    retry_ticks = IMU_RETRY_TICKS;
#endif
}

// bike = R(yaw) chip after the board is turned over about X (the chip's Y and Z negated): per quarter turn
// the bike's Y is the chip's Y, X, -Y, -X and its X the chip's X, -Y, -X, Y (90 deg: the chip's X on the
// bike's Y).
void set_mount(uint8_t quarter_turns, bool upside_down) {
    static const uint8_t BIKE_Y[4] FX_PROGMEM = {1, 0, 1 | NEG, 0 | NEG}, BIKE_X[4] FX_PROGMEM = {0, 1 | NEG, 0 | NEG, 1};
    uint8_t t = quarter_turns & 3, flip = upside_down ? NEG : 0;
    sel_ay = FX_READ_U8(&BIKE_Y[t]);
    sel_gx = FX_READ_U8(&BIKE_X[t]);
    if (sel_ay & 1) sel_ay ^= flip;   // the chip's Y (index 1) is negated when turned over, its X is not
    if (sel_gx & 1) sel_gx ^= flip;
    sel_az = sel_gz = 2 | flip;
    as_chip = t == 0 && !flip;
}

static_assert(PROTO_IMU_STATE_NO_ANSWER == -mpu6050::ERR_BUS && PROTO_IMU_STATE_UNKNOWN_CHIP == -mpu6050::ERR_WHO_AM_I &&
              PROTO_IMU_STATE_NOT_CONFIGURED == -mpu6050::ERR_VERIFY, "imu_state is the probe's result negated");
#if PROTO_WIRE_IS_STRUCT
static_assert(sizeof(mpu6050::Sample) == 14 && offsetof(ProtoSensorRaw, encoder) == 14, "SENSOR_RAW starts with the burst");
#endif

__attribute__((noinline)) void send_raw(int32_t encoder_raw) {  // its frame off on_msg's (the stack)
#if !BIKE_HIL
    if (in_flight) hal::twi_read_result(true);  // a burst filling raw_sample (1 kHz): let it end first
#endif
    ProtoSensorRaw r;
#if PROTO_WIRE_IS_STRUCT
    memcpy(&r, &raw_sample, sizeof raw_sample);  // accel[3], temp, gyro[3]: the burst's layout (no padding on AVR)
#else
    for (uint8_t i = 0; i < 3; i++) { r.accel[i] = raw_sample.accel[i]; r.gyro[i] = raw_sample.gyro[i]; }
    r.temp = raw_sample.temp;
#endif
    r.encoder = encoder_raw;
    r.imu_address = imu.address();
    r.who_am_i = imu.who_am_i();
    // the enum's values are the driver's results negated (OK 0, ERR_BUS -1, ERR_WHO_AM_I -2, ERR_VERIFY -3)
    r.imu_state = (uint8_t)-probe_result;
    link_tx::send(PROTO_ID_SENSOR_RAW, &r);
}

}  // namespace sensor
