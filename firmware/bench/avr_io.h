// Minimal polled UART0 output for the AVR test programs (no Arduino core), and a host fallback.
#ifndef AVR_IO_H
#define AVR_IO_H
#include <stdint.h>
#ifdef __AVR__
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/sleep.h>
static inline void io_init() {
    UBRR0H = 0; UBRR0L = 0;  // 1 Mbaud at 16 MHz (U2X0 = 0); simavr ignores the rate anyway
    UCSR0B = (1 << TXEN0);
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
}
static inline void io_putc(char c) {
    while (!(UCSR0A & (1 << UDRE0))) {}
    UDR0 = (uint8_t)c;
}
static inline void io_end() {
    while (!(UCSR0A & (1 << TXC0)) && !(UCSR0A & (1 << UDRE0))) {}
    cli();
    sleep_enable();
    sleep_cpu();  // simavr stops on sleep with interrupts off
}
#else
#include <stdio.h>
static inline void io_init() {}
static inline void io_putc(char c) { putchar(c); }
static inline void io_end() { fflush(stdout); }
#endif
static inline void io_puts(const char* s) { while (*s) io_putc(*s++); }
static inline void io_putl(int32_t v) {  // decimal, no printf (keeps the AVR image small)
    char b[12];
    uint8_t n = 0;
    uint32_t u = v < 0 ? (uint32_t)0 - (uint32_t)v : (uint32_t)v;
    do { b[n++] = (char)('0' + u % 10); u /= 10; } while (u);
    if (v < 0) io_putc('-');
    while (n) io_putc(b[--n]);
}
#endif
