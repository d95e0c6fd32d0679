// hal.h on the ATmega328P (Arduino UNO, 16 MHz). Register-level, no Arduino library; Timer0 is unused
// (main.cpp skips the core's init(), millis_now() counts control ticks).
#include "hal.h"
#include "pins.h"
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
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

// ============================================================ idle
// The standard idiom (avr-libc <avr/sleep.h>): the check with interrupts off, then SEI and SLEEP back to
// back, since the instruction after SEI runs before any pending interrupt: an interrupt that came during
// the check wakes the SLEEP at once. Idle mode (SM = 0) stops only the CPU's clock; waking takes 4 cycles
// more than an interrupt's response when awake (datasheet "Interrupt Response Time").
void idle(bool (*work)()) {
    cli();
    if (!work()) {
        SMCR = _BV(SE);  // idle mode (SM = 0); SE stays set: this is the firmware's only SLEEP (4 B less)
        sei();
        sleep_cpu();
    }
    sei();
}

// ============================================================ TWI
// Interrupt-driven master: a transfer (START, SLA+W, register, then the value for a write, or repeated
// START, SLA+R and n bytes for a read, STOP) is set up here and TWI_vect takes it one bus event at a time,
// from the status the datasheet gives with TWINT. twi_read_start() returns at once, so the CPU computes
// while the bus works; twi_write_reg() and twi_read_regs() wait for their own transfer. Every wait is
// bounded: a transfer not ended within TWI_WAIT_POLLS polls (about 1.5 ms, 3.8 bursts at 400 kHz) is a
// timeout: the TWI is disabled and enabled again (bus released), counted in twi_timeouts(). The waits need
// interrupts on (main() enables them before setup()); with them off a transfer times out, it never hangs.
static const uint16_t TWI_WAIT_POLLS = 4000;
static uint16_t twi_timeout_count;

namespace {
const uint8_t TWCR_NEXT = _BV(TWINT) | _BV(TWEN) | _BV(TWIE);
struct TwiXfer {
    uint8_t* p;          // where the next byte received goes (first: TWI_vect's asm reads p and left)
    uint8_t left;        // bytes still to receive
    uint8_t sla;         // addr7 << 1
    uint8_t reg, value;  // register pointer; the byte a write sends after it
    uint8_t* out;        // a read's bytes
    uint8_t n;           // a read's count (0: a write)
    bool value_sent;
    bool async;          // twi_read_words_start's (its result in async_result, region 2 marked)
    bool swap;           // 16-bit words, big-endian on the bus, swapped to native int16 when the last lands
};
TwiXfer xf;
volatile bool twi_running;             // from the START to the STOP
volatile int8_t sync_result;           // the last waited-for transfer's result
volatile int8_t async_result = TWI_OK; // twi_read_start's: TWI_BUSY until it ends
}  // namespace

void twi_init(uint32_t scl_hz) {
    uint32_t twbr = (F_CPU / scl_hz - 16) / 2;  // prescaler 1: SCL = F_CPU / (16 + 2 TWBR)
    PIN_TWI_PORT |= _BV(PIN_TWI_SDA_BIT) | _BV(PIN_TWI_SCL_BIT);  // internal pull-ups (the GY-521 has its own)
    TWSR = 0;
    TWBR = twbr > 255 ? 255 : (uint8_t)twbr;
    TWCR = _BV(TWEN);
}

uint16_t twi_timeouts() { return twi_timeout_count; }

// The transfer is over (its STOP sent, or the TWI reset): the result where its caller looks. Inlined, so
// that TWI_vect calls nothing and saves only the registers it uses.
static inline __attribute__((always_inline)) void twi_done(int8_t r) {
    if (xf.async) {
        async_result = r;
        MARK_CLOSE(REGION_I2C);
    } else {
        sync_result = r;
    }
    twi_running = false;
}

// One bus event (TWINT set) but a byte received with more to come (0x50, TWI_vect's asm below): the
// transfer's next step, from the status; at its end the STOP (the bus released, the interrupt off) and its
// result.
static inline __attribute__((always_inline)) void twi_event() {
    int8_t r = TWI_BUSY;
    switch (TWSR & 0xF8) {
    case 0x08: TWDR = xf.sla; break;                     // START: SLA+W
    case 0x10: TWDR = (uint8_t)(xf.sla | 1); break;      // repeated START: SLA+R
    case 0x18: TWDR = xf.reg; break;                     // SLA+W acknowledged: the register
    case 0x28:                                           // a byte sent and acknowledged
        if (xf.n) { TWCR = TWCR_NEXT | _BV(TWSTA); return; }  // a read: repeated START
        if (xf.value_sent) { r = TWI_OK; break; }
        TWDR = xf.value;
        xf.value_sent = true;
        break;
    case 0x40:                                           // SLA+R acknowledged: ACK unless one byte only
        TWCR = (uint8_t)(xf.left > 1 ? TWCR_NEXT | _BV(TWEA) : TWCR_NEXT);
        return;
    case 0x58:                                           // the last byte received (NACKed)
        *xf.p = TWDR;
        r = TWI_OK;
        if (xf.swap) {
            for (uint8_t* w = xf.out; w < xf.p; w += 2) { uint8_t hi = w[0]; w[0] = w[1]; w[1] = hi; }
        }
        break;
    case 0x20: case 0x48: r = TWI_NACK_ADDR; break;      // nobody answered its address
    case 0x30: r = TWI_NACK_DATA; break;
    default: r = TWI_BUS_ERROR; break;                   // arbitration lost, bus error
    }
    if (r == TWI_BUSY) {
        TWCR = TWCR_NEXT;
    } else {
        TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
        twi_done(r);
    }
}

#if !BIKE_HIL  // the HIL build reads no bus: no vector keeps the TWI code in it
// The events but 0x50, as an interrupt handler of its own (registers saved as an ISR's, reti), entered
// by TWI_vect's jump.
extern "C" void __vector_twi_other() __attribute__((signal, used, externally_visible));
void __vector_twi_other() { twi_event(); }

// 13 of a burst's 20 events are 0x50 (a byte received and ACKed, more to come): stored, and the next one
// asked for (ACK, or NACK for the last) with 3 registers saved, about 50 cycles instead of 90 through the
// C handler (9 registers saved, the switch); at 1 kHz that is 2.8 % of the CPU less. The rest goes on to
// __vector_twi_other with the registers as they were.
ISR(TWI_vect, ISR_NAKED) {
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "lds r24, %[twsr]\n\t"
        "andi r24, 0xF8\n\t"
        "cpi r24, 0x50\n\t"
        "brne 1f\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r30, %[p]\n\t"
        "lds r31, %[p]+1\n\t"
        "lds r24, %[twdr]\n\t"
        "st Z+, r24\n\t"
        "sts %[p], r30\n\t"
        "sts %[p]+1, r31\n\t"
        "lds r24, %[left]\n\t"
        "dec r24\n\t"
        "sts %[left], r24\n\t"
        "cpi r24, 2\n\t"               // more than one still to come: ACK the next, else NACK it (the last)
        "ldi r24, %[ack]\n\t"
        "brsh 2f\n\t"
        "ldi r24, %[nack]\n"
        "2:\n\t"
        "sts %[twcr], r24\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti\n"
        "1:\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "jmp %x[other]\n\t"
        :
        : [twsr] "n"(_SFR_MEM_ADDR(TWSR)), [twdr] "n"(_SFR_MEM_ADDR(TWDR)), [twcr] "n"(_SFR_MEM_ADDR(TWCR)),
          [p] "i"(&xf.p), [left] "i"(&xf.left), [ack] "n"(TWCR_NEXT | _BV(TWEA)), [nack] "n"(TWCR_NEXT),
          [other] "i"(__vector_twi_other));
}
#endif

// Gives the bus back after a timeout: disabling the TWI releases SDA/SCL, then it starts afresh.
static void twi_recover() {
    twi_timeout_count++;
    TWCR = 0;
    TWCR = _BV(TWEN);
    twi_done(TWI_TIMEOUT);
}

// Waits (bounded) for the transfer in progress, if any, to end.
static void twi_wait_end() {
    uint16_t n = TWI_WAIT_POLLS;
    while (twi_running) {
        if (--n == 0) { twi_recover(); return; }
    }
}

static void twi_begin(uint8_t addr7, uint8_t reg, uint8_t value, uint8_t* out, uint8_t n, bool async) {
    // async: the burst of 16-bit registers (twi_read_words_start); the others read bytes
    twi_wait_end();  // one transfer at a time: the one before ends first
    uint16_t k = TWI_WAIT_POLLS;
    while ((TWCR & _BV(TWSTO)) && --k) {}  // its STOP is still on the bus
    xf.sla = (uint8_t)(addr7 << 1);
    xf.reg = reg;
    xf.value = value;
    xf.out = xf.p = out;
    xf.n = xf.left = n;
    xf.value_sent = false;
    xf.async = xf.swap = async;
    twi_running = true;
    TWCR = TWCR_NEXT | _BV(TWSTA);
}

int8_t twi_write_reg(uint8_t addr7, uint8_t reg, uint8_t value) {
    twi_begin(addr7, reg, value, 0, 0, false);
    twi_wait_end();
    return sync_result;
}

int8_t twi_read_regs(uint8_t addr7, uint8_t reg, uint8_t* out, uint8_t n) {
    twi_begin(addr7, reg, 0, out, n, false);
    twi_wait_end();
    return sync_result;
}

void twi_read_words_start(uint8_t addr7, uint8_t reg, int16_t* out, uint8_t words) {
    async_result = TWI_BUSY;
    MARK_OPEN(REGION_I2C);  // closed when the STOP goes out (twi_done) or at a timeout
    twi_begin(addr7, reg, 0, (uint8_t*)out, (uint8_t)(2 * words), true);
}

int8_t twi_read_result(bool wait) {
    if (twi_running && xf.async) {
        if (wait) twi_wait_end();
        else twi_recover();  // still running when its result is due: a stuck bus
    }
    return async_result;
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
    uint8_t cs, ms_per_tick;
    switch (hz) {  // 16 MHz / prescaler / 250 counts
    case 1000: cs = _BV(CS22); ms_per_tick = 1; break;               // /64
    case 500: cs = _BV(CS22) | _BV(CS20); ms_per_tick = 2; break;    // /128
    case 250: cs = _BV(CS22) | _BV(CS21); ms_per_tick = 4; break;    // /256
    default: return false;
    }
    cycles_per_count = (uint16_t)(64u * ms_per_tick);  // the prescaler: 64 cycles a count per ms of period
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
    period_us = (uint16_t)(1000u * ms_per_tick);  // exact: no division
    period_ms = ms_per_tick;
    return true;
}

uint16_t tick_rate() { return rate_hz; }
uint16_t tick_period_us() { return period_us; }
uint16_t tick_counts_per_period() { return TICK_COUNTS; }
uint16_t tick_cycles_per_count() { return cycles_per_count; }

// noinline: LTO otherwise inlines it into both calls in tick.cpp once due() stops calling it (+24 B flash)
__attribute__((noinline)) uint32_t tick_count() {
    uint32_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { n = ticks; }
    return n;
}

uint8_t tick_count_low8() { return *reinterpret_cast<volatile uint8_t*>(&ticks); }  // little-endian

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

bool serial_tx_idle() { return tx_head == tx_tail; }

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

bool serial_available() { return rx_head != rx_tail; }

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

// The next queued byte into UDR0, or the interrupt off when the ring is empty:
//     t = tx_tail; if (t == tx_head) UCSR0B &= ~UDRIE0; else { UDR0 = tx_buf[t]; tx_tail = (t + 1) & (TX_SIZE - 1); }
// in asm with 3 registers saved: about 48 cycles a byte instead of 63 (500 Hz TELEMETRY sends ~20 bytes
// every millisecond).
ISR(USART_UDRE_vect, ISR_NAKED) {
    using namespace hal;
    __asm__ __volatile__(
        "push r30\n\t"
        "in r30, __SREG__\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r30, %[tail]\n\t"
        "lds r31, %[head]\n\t"
        "cp r30, r31\n\t"
        "breq 1f\n\t"
        "push r24\n\t"
        "mov r24, r30\n\t"
        "inc r24\n\t"
        "andi r24, %[mask]\n\t"
        "sts %[tail], r24\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(%[buf]))\n\t"
        "sbci r31, hi8(-(%[buf]))\n\t"
        "ld r24, Z\n\t"
        "sts %[udr], r24\n\t"
        "pop r24\n\t"
        "rjmp 2f\n"
        "1:\n\t"
        "lds r30, %[ucsrb]\n\t"
        "andi r30, %[no_udrie]\n\t"
        "sts %[ucsrb], r30\n"
        "2:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "out __SREG__, r30\n\t"
        "pop r30\n\t"
        "reti\n\t"
        :
        : [tail] "i"(&tx_tail), [head] "i"(&tx_head), [buf] "i"(tx_buf), [udr] "n"(_SFR_MEM_ADDR(UDR0)),
          [ucsrb] "n"(_SFR_MEM_ADDR(UCSR0B)), [mask] "n"(TX_SIZE - 1), [no_udrie] "n"((uint8_t)~_BV(UDRIE0)));
}
