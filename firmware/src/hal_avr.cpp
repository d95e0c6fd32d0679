// hal.h on the ATmega328P (Arduino UNO, 16 MHz). Register-level, no Arduino library; Timer0 is unused
// (main.cpp skips the core's init(), millis_now() counts control ticks).
#include "hal.h"
#include "pins.h"
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/wdt.h>
#include <util/atomic.h>
#include <string.h>

namespace hal {

// ============================================================ reset cause, watchdog
// MCUSR must be read (and cleared, and the watchdog stopped: after a watchdog reset it stays on with a
// 16 ms timeout) before the C runtime's init and constructors, so this runs in .init3. Optiboot clears
// MCUSR before it starts the sketch; versions 6.2 and later hand the value over in r2. Debian's optiboot
// (4.4: `ch = MCUSR; MCUSR = 0; if (!(ch & _BV(EXTRF))) appStart();`) hands nothing over, so behind it
// MCUSR reads 0. r2 is only trusted when MCUSR reads 0 and the bootloader says it is optiboot 6.2 or
// later: its version word (minor, major) sits in the last flash word, 0x7FFE (Debian's: 4.4; erased flash,
// no bootloader: 0xFFFF). Behind 4.4, r2 holds whatever optiboot left in it (seen: 1, a false POWER_ON).
//
// Our own watchdog resets are known even then: the watchdog runs in interrupt-and-reset mode, so its first
// time-out runs WDT_vect, which leaves a 32-bit marker in .noinit RAM (kept across a reset, random after a
// power-up: a false match is a 2^-32 chance); the second time-out resets. A REBOOT command leaves its own
// marker before it lets the watchdog bite.
static uint8_t saved_mcusr __attribute__((section(".noinit")));
static volatile uint32_t wdt_marker __attribute__((section(".noinit")));
static const uint32_t WDT_MARK_BITE = 0x57445442UL;      // "BTDW": the watchdog interrupt ran
static const uint32_t WDT_MARK_REQUESTED = 0x52515342UL; // "BSQR": REBOOT asked for it
static const uint8_t CAUSE_WATCHDOG = _BV(WDRF), CAUSE_REQUESTED = 0x10;
#define OPTIBOOT_VERSION_ADDR 0x7FFE

extern "C" void bike_save_mcusr(void) __attribute__((naked, used, section(".init3")));
extern "C" void bike_save_mcusr(void) {
    uint8_t r2v;
    asm volatile("mov %0, r2" : "=r"(r2v));
    uint8_t m = MCUSR;
    if (m == 0) {
        uint16_t boot_version = pgm_read_word(OPTIBOOT_VERSION_ADDR);  // major << 8 | minor
        if (boot_version != 0xFFFFu && boot_version >= 0x0602u) m = r2v;
    }
    m &= 0x0F;
    uint32_t mark = wdt_marker;
    if (mark == WDT_MARK_BITE) m |= CAUSE_WATCHDOG;
    else if (mark == WDT_MARK_REQUESTED) m |= CAUSE_WATCHDOG | CAUSE_REQUESTED;
    wdt_marker = 0;
    saved_mcusr = m;
    MCUSR = 0;
    wdt_disable();
}

uint8_t reset_cause() { return saved_mcusr; }

ISR(WDT_vect) {
    // First time-out: the loop has not fed the watchdog for 64 ms. The hardware cleared WDIE; the next
    // time-out resets (unless watchdog_feed re-arms in time).
    if (wdt_marker != WDT_MARK_REQUESTED) wdt_marker = WDT_MARK_BITE;
}

void watchdog_on() {
    // Interrupt and reset mode, 64 ms per time-out: interrupt after 64 ms without a feed, reset after 128.
    uint8_t cfg = _BV(WDIE) | _BV(WDE) | _BV(WDP1);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        wdt_reset();
        WDTCSR = _BV(WDCE) | _BV(WDE);  // timed sequence: the new value within 4 cycles
        WDTCSR = cfg;
    }
}

void watchdog_feed() {
    wdt_reset();
    if (!(WDTCSR & _BV(WDIE))) {  // the interrupt ran (a stall of 64 to 128 ms) and the loop came back:
        wdt_marker = 0;           // no reset happened after all
        WDTCSR |= _BV(WDIE);      // WDIE needs no timed sequence
    }
}

void reboot() {
    wdt_marker = WDT_MARK_REQUESTED;
    motor_off();
    for (;;) {  // no more feeding: the watchdog resets the chip within 128 ms (the UART ISRs still drain)
    }
}

// ============================================================ TWI
// Each poll of TWINT is about 6 cycles; a byte at 400 kHz takes 9 SCL periods = 360 cycles. 2000 polls
// (about 750 us) is twice the slowest legal byte at 100 kHz: a timeout means a stuck bus, never a slow one.
static const uint16_t TWI_SPIN_LIMIT = 2000;
static uint16_t twi_timeout_count;

static uint8_t twi_scl_twbr = 12;

void twi_init(uint32_t scl_hz) {
    uint32_t twbr = (F_CPU / scl_hz - 16) / 2;  // prescaler 1: SCL = F_CPU / (16 + 2 TWBR)
    if (twbr > 255) twbr = 255;
    twi_scl_twbr = (uint8_t)twbr;
    PIN_TWI_PORT |= _BV(PIN_TWI_SDA_BIT) | _BV(PIN_TWI_SCL_BIT);  // internal pull-ups (the GY-521 has its own)
    TWSR = 0;
    TWBR = twi_scl_twbr;
    TWCR = _BV(TWEN);
}

uint16_t twi_timeouts() { return twi_timeout_count; }

// Gives the bus back after a timeout: disabling the TWI releases SDA/SCL, then it starts afresh.
static int8_t twi_recover() {
    twi_timeout_count++;
    TWCR = 0;
    TWBR = twi_scl_twbr;
    TWCR = _BV(TWEN);
    return TWI_TIMEOUT;
}

static bool twi_wait() {
    uint16_t n = TWI_SPIN_LIMIT;
    while (!(TWCR & _BV(TWINT))) {
        if (--n == 0) return false;
    }
    return true;
}

static void twi_stop() {
    TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
    uint16_t n = TWI_SPIN_LIMIT;
    while ((TWCR & _BV(TWSTO)) && --n) {
    }
}

// One bus step: write TWCR, wait for TWINT, return the status. simavr 1.6 (the virtual UNO) raises TWINT
// before it updates TWSR (docs/vuno.md), so a step whose status can never equal the one before it (START,
// SLA+R/W, the first byte read) also waits, bounded, for TWSR to change. On a chip this costs one test.
// Returns 0xFF on a timeout (the bus has then been reset).
static uint8_t twi_step(uint8_t twcr, bool may_repeat) {
    uint8_t prev = TWSR & 0xF8;
    TWCR = twcr;
    if (!twi_wait()) { twi_recover(); return 0xFF; }
    uint8_t st = TWSR & 0xF8;
    if (!may_repeat) {
        uint16_t n = TWI_SPIN_LIMIT;
        while (st == prev && --n) st = TWSR & 0xF8;
        if (!n) { twi_recover(); return 0xFF; }
    }
    return st;
}

// START (or repeated START) and SLA+R/W; returns TWI_OK or an error (after a STOP where one is due).
static int8_t twi_start(uint8_t sla, uint8_t ack_status) {
    uint8_t st = twi_step(_BV(TWINT) | _BV(TWSTA) | _BV(TWEN), false);
    if (st == 0xFF) return TWI_TIMEOUT;
    if (st != 0x08 && st != 0x10) { twi_stop(); return TWI_BUS_ERROR; }
    TWDR = sla;
    st = twi_step(_BV(TWINT) | _BV(TWEN), false);
    if (st == 0xFF) return TWI_TIMEOUT;
    // An acknowledged SLA+W reads 0x18 on the chip and 0x28 on simavr 1.6. A NACK is 0x20 / 0x48 on the
    // chip; simavr reports an absent device as 0x30: anything but the ACK status is "nobody answered".
    bool ack = st == ack_status || (ack_status == 0x18 && st == 0x28);
    if (!ack) { twi_stop(); return TWI_NACK_ADDR; }
    return TWI_OK;
}

static int8_t twi_send(uint8_t b) {
    TWDR = b;
    uint8_t st = twi_step(_BV(TWINT) | _BV(TWEN), true);
    if (st == 0xFF) return TWI_TIMEOUT;
    if (st != 0x28) { twi_stop(); return TWI_NACK_DATA; }
    return TWI_OK;
}

int8_t twi_write_reg(uint8_t addr7, uint8_t reg, uint8_t value) {
    int8_t r = twi_start((uint8_t)(addr7 << 1), 0x18);
    if (r) return r;
    if ((r = twi_send(reg))) return r;
    if ((r = twi_send(value))) return r;
    twi_stop();
    return TWI_OK;
}

int8_t twi_read_regs(uint8_t addr7, uint8_t reg, uint8_t* out, uint8_t n) {
    int8_t r = twi_start((uint8_t)(addr7 << 1), 0x18);
    if (r) return r;
    if ((r = twi_send(reg))) return r;
    if ((r = twi_start((uint8_t)((addr7 << 1) | 1), 0x40))) return r;
    for (uint8_t i = 0; i < n; i++) {
        bool last = (i + 1 == n);
        uint8_t st = twi_step(last ? (uint8_t)(_BV(TWINT) | _BV(TWEN)) : (uint8_t)(_BV(TWINT) | _BV(TWEN) | _BV(TWEA)),
                              i != 0 && !last);  // only 0x50 -> 0x50 repeats
        if (st == 0xFF) return TWI_TIMEOUT;
        if (st != (last ? 0x58 : 0x50)) { twi_stop(); return TWI_BUS_ERROR; }
        out[i] = TWDR;
    }
    twi_stop();
    return TWI_OK;
}

// ============================================================ motor
void motor_init() {
    PIN_MOTOR_PORT &= (uint8_t)~(_BV(PIN_MOTOR_PWM_BIT) | _BV(PIN_MOTOR_DIR_BIT));
    PIN_MOTOR_DDR |= _BV(PIN_MOTOR_PWM_BIT) | _BV(PIN_MOTOR_DIR_BIT);
    // Timer1 mode 14 (fast PWM, TOP = ICR1), no prescaler: 16 MHz / 800 = 20 kHz. OC1A connected on demand.
    TCCR1A = _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    ICR1 = MOTOR_PWM_TOP;
    OCR1A = 0;
}

void motor_write(uint16_t duty, uint8_t dir) {
    if (duty > MOTOR_PWM_TOP) duty = MOTOR_PWM_TOP;
    if (duty == 0) {
        TCCR1A &= (uint8_t)~(_BV(COM1A1) | _BV(COM1A0));  // pin back to PORTB: low
        OCR1A = 0;
    } else {
        OCR1A = duty;
        TCCR1A |= _BV(COM1A1);
    }
    if (dir) PIN_MOTOR_PORT |= _BV(PIN_MOTOR_DIR_BIT);
    else PIN_MOTOR_PORT &= (uint8_t)~_BV(PIN_MOTOR_DIR_BIT);
}

// ============================================================ encoder
// State s = A | B << 1 read from PD2/PD3. Counting up the channels go 00 -> A -> AB -> B -> 00 (A leads B),
// i.e. s = 0 -> 1 -> 3 -> 2 -> 0. Index (old << 2) | new: +1 / -1 for a legal step, 0 for no change, and the
// four double changes (0<->3, 1<->2) are impossible at one edge per interrupt: counted as errors.
static const int8_t ENC_STEP[16] PROGMEM = {  // flash: 16 B of RAM (lpm: 1 cycle more per edge)
    0, +1, -1, 2,   // from 0: to 0, 1, 2, 3(error)
    -1, 0, 2, +1,   // from 1
    +1, 2, 0, -1,   // from 2
    2, -1, +1, 0,   // from 3
};
static volatile int32_t enc_count;
static volatile uint16_t enc_err;
static volatile uint8_t enc_state;

ISR(INT0_vect) {
    uint8_t s = (uint8_t)((PIN_ENC_PIN >> PIN_ENC_A_BIT) & 3);  // A = bit 0, B = bit 1 (PD2, PD3 adjacent)
    int8_t d = (int8_t)pgm_read_byte(&ENC_STEP[(uint8_t)(enc_state << 2) | s]);
    enc_state = s;
    if (d == 2) enc_err++;
    else enc_count += d;
}
ISR(INT1_vect, ISR_ALIASOF(INT0_vect));

void encoder_init() {
    PIN_ENC_DDR &= (uint8_t)~(_BV(PIN_ENC_A_BIT) | _BV(PIN_ENC_B_BIT));
#if ENC_PULLUPS
    PIN_ENC_PORT |= _BV(PIN_ENC_A_BIT) | _BV(PIN_ENC_B_BIT);
#else
    PIN_ENC_PORT &= (uint8_t)~(_BV(PIN_ENC_A_BIT) | _BV(PIN_ENC_B_BIT));
#endif
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        enc_state = (uint8_t)((PIN_ENC_PIN >> PIN_ENC_A_BIT) & 3);
        enc_count = 0;
        EICRA = _BV(ISC00) | _BV(ISC10);  // any logical change on INT0 and INT1
        EIFR = _BV(INTF0) | _BV(INTF1);
        EIMSK = _BV(INT0) | _BV(INT1);
    }
}

int32_t encoder_count() {
    int32_t c;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { c = enc_count; }
    return c;
}

uint16_t encoder_errors() {
    uint16_t e;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { e = enc_err; }
    return e;
}

// ============================================================ control tick
static const uint8_t TICK_COUNTS = 250;  // OCR2A + 1
static volatile uint32_t ticks;
static volatile uint32_t ms;  // wall time: the tick period (1, 2 or 4 ms) added per tick, never reset
static uint8_t period_ms;
static uint16_t rate_hz, period_us, cycles_per_count;

ISR(TIMER2_COMPA_vect) {
    ticks++;
    ms += period_ms;
}

bool tick_init(uint16_t hz) {
    uint8_t cs;
    switch (hz) {  // 16 MHz / prescaler / 250 counts
    case 1000: cs = _BV(CS22); cycles_per_count = 64; break;               // /64
    case 500: cs = _BV(CS22) | _BV(CS20); cycles_per_count = 128; break;   // /128
    case 250: cs = _BV(CS22) | _BV(CS21); cycles_per_count = 256; break;   // /256
    default: return false;
    }
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        TCCR2B = 0;
        TCCR2A = _BV(WGM21);  // CTC, TOP = OCR2A
        TCNT2 = 0;
        OCR2A = TICK_COUNTS - 1;
        TIFR2 = _BV(OCF2A);
        TIMSK2 = _BV(OCIE2A);
        ticks = 0;
        TCCR2B = cs;
    }
    rate_hz = hz;
    period_us = (uint16_t)(1000000UL / hz);
    period_ms = (uint8_t)(1000u / hz);
    return true;
}

uint16_t tick_rate() { return rate_hz; }
uint16_t tick_period_us() { return period_us; }
uint16_t tick_counts_per_period() { return TICK_COUNTS; }
uint16_t tick_cycles_per_count() { return cycles_per_count; }

uint32_t tick_count() {
    uint32_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { n = ticks; }
    return n;
}

uint16_t tick_stamp() {
    uint16_t n;
    uint8_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        n = (uint16_t)ticks;
        t = TCNT2;
        if (TIFR2 & _BV(OCF2A)) {  // compare match pending (its interrupt held off by us): count it
            n++;
            t = TCNT2;
        }
    }
    return (uint16_t)(n * TICK_COUNTS + t);
}

// ============================================================ EEPROM
void eeprom_read(uint16_t addr, void* out, uint16_t n) {
    eeprom_read_block(out, (const void*)addr, n);
}

bool eeprom_write(uint16_t addr, const void* data, uint16_t n) {
    const uint8_t* p = (const uint8_t*)data;
    for (uint16_t i = 0; i < n; i++) {
        wdt_reset();
        eeprom_update_byte((uint8_t*)(addr + i), p[i]);  // writes only bytes that differ (wear, time)
    }
    eeprom_busy_wait();
    for (uint16_t i = 0; i < n; i++) {
        if (eeprom_read_byte((const uint8_t*)(addr + i)) != p[i]) return false;
    }
    return true;
}

}  // namespace hal

// ============================================================ serial (UART0), wall time
// Own interrupt-driven UART instead of the Arduino core's HardwareSerial: no virtual Print::write per
// byte, no vtable, 128-byte rings. TX: one tick's frames never wait for the line. RX: the loop reads
// between ticks, and at 500 kbaud up to 115 bytes arrive during an outer tick (2.3 ms); HardwareSerial's
// 64 bytes would drop a fast sender's bytes there.
namespace hal {
namespace {
const uint8_t RX_SIZE = 128, TX_SIZE = 128;  // powers of two: the indices wrap with a mask
uint8_t rx_buf[RX_SIZE], tx_buf[TX_SIZE];
volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;  // head: next write, tail: next read
volatile uint16_t rx_overflows;
}  // namespace

void serial_begin(uint32_t baud) {
    // U2X: UBRR = F_CPU / (8 baud) - 1; 500000 -> 3, exact at 16 MHz
    uint16_t ubrr = (uint16_t)((F_CPU / 8 + baud / 2) / baud - 1);
    UCSR0A = _BV(U2X0);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  // 8N1
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

int16_t serial_read() {
    uint8_t t = rx_tail;
    if (t == rx_head) return -1;
    uint8_t c = rx_buf[t];
    rx_tail = (uint8_t)((t + 1) & (RX_SIZE - 1));
    return c;
}

uint8_t serial_room() {
    return (uint8_t)((tx_tail - tx_head - 1) & (TX_SIZE - 1));
}

void serial_write(const uint8_t* data, uint8_t n) {
    uint8_t h = tx_head;
    // Room is taken once for the whole frame (the ISR only ever adds room): then one or two block copies
    // (the ring's end), no wait and no volatile read per byte (a 33-byte TELEMETRY frame: about 300
    // cycles instead of 800).
    if ((uint8_t)((tx_tail - h - 1) & (TX_SIZE - 1)) >= n) {
        uint8_t first = (uint8_t)(TX_SIZE - h);
        if (n < first) {
            memcpy(&tx_buf[h], data, n);
        } else {
            memcpy(&tx_buf[h], data, first);
            memcpy(tx_buf, data + first, (uint8_t)(n - first));
        }
        tx_head = (uint8_t)((h + n) & (TX_SIZE - 1));
    } else {
        for (uint8_t i = 0; i < n; i++) {
            uint8_t next = (uint8_t)((h + 1) & (TX_SIZE - 1));
            while (next == tx_tail) {  // full: wait for the ISR to drain a byte (20 us at 500 kbaud)
                if (!(SREG & _BV(SREG_I)) && (UCSR0A & _BV(UDRE0))) {  // called with interrupts off: drain by hand
                    UDR0 = tx_buf[tx_tail];
                    tx_tail = (uint8_t)((tx_tail + 1) & (TX_SIZE - 1));
                }
            }
            tx_buf[h] = data[i];
            tx_head = h = next;
        }
    }
    UCSR0B |= _BV(UDRIE0);  // the data-register-empty interrupt sends what is queued
}

uint8_t* serial_space(uint8_t n) {
    if (tx_head == tx_tail) {  // empty: both indices back to 0, together (the ISR compares them)
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            if (tx_head == tx_tail) tx_head = tx_tail = 0;
        }
    }
    uint8_t h = tx_head, t = tx_tail;
    // the free run from the head: up to the tail (one slot kept empty), else up to the ring's end (one
    // slot less when the tail is at 0)
    uint8_t run = t > h ? (uint8_t)(t - h - 1) : (uint8_t)(TX_SIZE - h - (t == 0 ? 1 : 0));
    return run >= n ? &tx_buf[h] : 0;
}

void serial_commit(uint8_t n) {
    tx_head = (uint8_t)((tx_head + n) & (TX_SIZE - 1));
    UCSR0B |= _BV(UDRIE0);
}

uint16_t serial_rx_overflows() { return rx_overflows; }

// Milliseconds since boot from the control tick (Timer2), not the Arduino core's Timer0: no second timer
// interrupt (80 cycles every 1.024 ms) jittering the loop, and a tick's time is a whole number of periods.
uint32_t millis_now() {
    uint32_t m;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { m = ms; }
    return m;
}
}  // namespace hal

ISR(USART_RX_vect) {
    using namespace hal;
    uint8_t c = UDR0;
    uint8_t h = rx_head, next = (uint8_t)((h + 1) & (RX_SIZE - 1));
    if (next == rx_tail) { rx_overflows++; return; }  // full: the byte is lost (the frame's CRC will say so)
    rx_buf[h] = c;
    rx_head = next;
}

ISR(USART_UDRE_vect) {
    using namespace hal;
    uint8_t t = tx_tail;
    if (t == tx_head) { UCSR0B &= (uint8_t)~_BV(UDRIE0); return; }
    UDR0 = tx_buf[t];
    tx_tail = (uint8_t)((t + 1) & (TX_SIZE - 1));
}
