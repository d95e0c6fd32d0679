// The thin hardware layer: register bus (TWI with bounded waits), motor PWM + DIR, quadrature encoder,
// control tick, watchdog and reset cause, EEPROM. One implementation per target: hal_avr.cpp (ATmega328P).
// Drivers (mpu6050.cpp) and the application (app.cpp) reach the chip only through this interface.
#ifndef BIKE_HAL_H
#define BIKE_HAL_H
#include <stdint.h>

namespace hal {

// ---- TWI (I2C) master, interrupt-driven (TWI_vect). Every wait is bounded: no call ever hangs on a stuck bus.
enum : int8_t {
    TWI_BUSY = 1,         // twi_read_start's transfer is still running
    TWI_OK = 0,
    TWI_TIMEOUT = -1,     // the transfer did not end within its bounded wait: bus reset
    TWI_NACK_ADDR = -2,   // no device answered its address
    TWI_NACK_DATA = -3,   // the device refused a data byte
    TWI_BUS_ERROR = -4,   // START not taken, arbitration lost or an illegal bus state
};
void twi_init(uint32_t scl_hz);
int8_t twi_write_reg(uint8_t addr7, uint8_t reg, uint8_t value);
// Register-pointer write, repeated START, n bytes read (the MPU6050 burst). Both wait for their transfer
// (and for one still running before it).
int8_t twi_read_regs(uint8_t addr7, uint8_t reg, uint8_t* out, uint8_t n);
// A read of `words` 16-bit registers (big-endian on the bus, as the MPU6050's) into native int16s, returning
// at once: TWI_vect runs it while the CPU computes (region 2 marks it on the bus). `out` is written until
// the result is in.
void twi_read_words_start(uint8_t addr7, uint8_t reg, int16_t* out, uint8_t words);
// Its result: wait (bounded) for it, or now (a transfer still running then is a timeout: bus reset).
int8_t twi_read_result(bool wait);
uint16_t twi_timeouts();          // bus resets after a timeout since boot (wraps)

// ---- Motor: PWM duty 0..MOTOR_PWM_TOP on OC1A at 20 kHz, DIR pin. duty 0 disconnects OC1A and drives the
// pin low (fast PWM at OCR1A = 0 would still give one-clock pulses).
void motor_init();
void motor_write(uint16_t duty, uint8_t dir);
inline void motor_off() { motor_write(0, 0); }

// ---- Quadrature encoder, x4 decoding in INT0/INT1 (any change). Count read atomically.
void encoder_init();
int32_t encoder_count();
uint16_t encoder_errors();        // impossible transitions (both channels changed): lost edges (wraps)

// ---- Control tick: Timer2 CTC at 250, 500 or 1000 Hz (exact at 16 MHz: 250 timer counts per period).
bool tick_init(uint16_t rate_hz); // false for any other rate (nothing changed)
uint16_t tick_rate();
uint16_t tick_period_us();
uint32_t tick_count();            // ticks since tick_init
uint8_t tick_count_low8();        // its low byte in one read (no interrupt masking): "has it moved?"
// Time since the last tick in timer counts (0..249) plus 250 per tick, modulo 2^16: differences of two
// stamps less than 262 ticks apart (a tick's length, its deadline) are exact. 16 bits: no 32-bit product.
uint16_t tick_stamp();
uint16_t tick_counts_per_period(); // 250
uint16_t tick_cycles_per_count();  // CPU cycles per timer count (prescaler)

// ---- Idle: sleep until the next interrupt (idle mode: Timer1's PWM, Timer2, the UART, the TWI and the
// encoder's INT0/INT1 keep running and wake it) unless work() says the loop has something to do now.
// work() is called with interrupts off and the sleep begins before any interrupt can run: an interrupt
// that makes work after the check wakes the sleep at once instead of waiting for the next one.
void idle(bool (*work)());

// ---- Watchdog and reset cause.
void watchdog_on();               // reset after 128 ms without a feed (interrupt at 64 ms marks the cause)
void watchdog_feed();
void reboot() __attribute__((noreturn));  // motor off, then a watchdog reset (cause: WATCHDOG | REQUESTED)
// MCUSR as saved before anything else ran (.init3), with optiboot's r2 hand-over, plus the watchdog's own
// marker (see hal_avr.cpp). Bits: 1 power-on, 2 external, 4 brown-out, 8 watchdog, 16 requested (REBOOT).
uint8_t reset_cause();

// ---- EEPROM (1 KiB). write feeds the watchdog between bytes (3.4 ms each) and verifies; false on mismatch.
void eeprom_read(uint16_t addr, void* out, uint16_t n);
bool eeprom_write(uint16_t addr, const void* data, uint16_t n);

}  // namespace hal

#endif

namespace hal {
// ---- Serial link (UART0) and wall time. The AVR implementation is its own interrupt-driven UART (RX and TX
// rings of 128 bytes); wall time counts control ticks (Timer2), so it starts with tick_init.
void serial_begin(uint32_t baud);
int16_t serial_read();                          // -1 when nothing is waiting
uint8_t serial_room();                          // bytes that can be written without blocking
bool serial_tx_idle();                          // nothing queued: the last frame has left the TX ring
void serial_write(const uint8_t* data, uint8_t n);  // blocks only while the TX ring is full (20 us per byte)
// A frame written straight into the TX ring: n contiguous free bytes at its head (the ring restarts at
// its start whenever it is empty), or 0 when it has no such run; fill them, then serial_commit(n) queues
// them. No copy of the frame (link_tx encodes into it).
uint8_t* serial_space(uint8_t n);
void serial_commit(uint8_t n);
uint16_t serial_rx_overflows();                 // bytes lost to a full RX ring (wraps)
bool serial_available();                        // a received byte is waiting (serial_read would not give -1)
uint32_t millis_now();                          // ms since the first tick_init, in steps of the tick period
}  // namespace hal
