// What the cycle benchmarks share (bench.cpp, bench_lowspeed.cpp): Timer1 at prescaler 1 as the cycle counter
// on the AVR, and the deterministic synthetic sensor words of a tilted bike falling back.
#ifndef BENCH_INPUTS_H
#define BENCH_INPUTS_H
#include <math.h>
#include <stdint.h>
#ifdef __AVR__
#include <avr/io.h>
#endif

#ifdef __AVR__
#define T_START() (TCNT1 = 0)
#define T_READ() (TCNT1)
static void timer_init() { TCCR1A = 0; TCCR1B = (1 << CS10); }
#else
#define T_START() ((void)0)
#define T_READ() (0)
static void timer_init() {}
#endif

// a tilted bike falling back: deterministic synthetic sensor words around phi0 = -15 deg
struct Inputs {
    int16_t ay, az, gx, noise;
    int32_t enc;
};
static volatile int16_t in_ay, in_az, in_gx;
static volatile int32_t in_enc;
static void make_inputs(uint16_t i, uint32_t* lcg, Inputs* in) {
    *lcg = *lcg * 1103515245UL + 12345UL;
    int16_t noise = (int16_t)((*lcg >> 16) & 0x1FF) - 256;
    // roll sweeps between -15 and +5 deg: ay = g sin(phi), az = g cos(phi) in 16384 LSB/g
    int32_t phi_centi = -1500 + (int32_t)(i % 200) * 10;
    float ph = phi_centi * 0.01f * 0.0174533f;
    in_ay = (int16_t)(16384.0f * sinf(ph)) + noise;
    in_az = (int16_t)(16384.0f * cosf(ph)) - noise / 2;
    in_gx = (int16_t)(1310 + noise);
    in_enc = (int32_t)(i % 50) - 25;
    in->ay = in_ay; in->az = in_az; in->gx = in_gx; in->enc = in_enc; in->noise = noise;
}

#endif
