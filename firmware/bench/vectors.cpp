// Test vectors: the same deterministic input sequence through the whole control step and the
// primitives, printed as integers. Built for the AVR (run on simavr) and for the host; pytest
// compares both outputs line by line, which catches 16-bit int and other target-dependent bugs.
#include "avr_io.h"
#include "../core/control_step.h"

static ControlStep cs;
static uint32_t rng = 0x2545F491UL;
static uint32_t next() {  // xorshift32
    rng ^= rng << 13; rng ^= rng >> 17; rng ^= rng << 5;
    return rng;
}

static void line(const char* tag, int32_t a, int32_t b) {
    io_puts(tag); io_putc(' '); io_putl(a); io_putc(' '); io_putl(b); io_putc('\n');
}

// fx::mulq at every shift the core uses and at the byte-window edge cases (S = 8B + j, j = -3..4)
static void mul_lines(int32_t a, int32_t b) {
    using fx::mulq;
    line("mul", mulq<1>(a, b), mulq<4>(a, b));
    line("mul", mulq<5>(a, b), mulq<8>(a, b));
    line("mul", mulq<12>(a, b), mulq<13>(a, b));
    line("mul", mulq<16>(a, b), mulq<22>(a, b));
    line("mul", mulq<24>(a, b), mulq<28>(a, b));
    line("mul", mulq<29>(a, b), mulq<30>(a, b));
    line("mul", mulq<31>(a, b), mulq<32>(a, b));
    line("mul", mulq<33>(a, b), mulq<36>(a, b));
    line("mul", mulq<40>(a, b), mulq<45>(a, b));
    line("mul", mulq<53>(a, b), mulq<62>(a, b));
    line("mul", fx::mul(a, b, 16), fx::mul(a, b, 31));
    line("mul", fx::mulq28(a, b), fx::mulq22(a, b));  // the asm bodies against the host's mulq<S>  // the run-time-shift form agrees (host check)
}

int main() {
    io_init();
    // primitives at and beyond the limits
    static const int32_t edge[] = {0, 1, -1, 32767, -32768, 65535, 65536, -65536, 2147483647L, -2147483647L - 1,
                                   1073741824L, -1073741824L, 123456789L, -987654321L};
    const uint8_t n = sizeof(edge) / sizeof(edge[0]);
    for (uint8_t i = 0; i < n; ++i)
        for (uint8_t j = 0; j < n; ++j) {
            mul_lines(edge[i], edge[j]);
            line("add", fx::add(edge[i], edge[j]), fx::sub(edge[i], edge[j]));
            line("atan", fx::atan2_deg(edge[i] >> 16, edge[j] >> 16), fx::mulw(edge[i], (uint16_t)edge[j]));
            line("mul", fx::smul16x16((int16_t)edge[i], (int16_t)edge[j]), fx::atan2_deg(edge[i], edge[j]));
        }
    for (uint16_t k = 0; k < 300; ++k) {  // random magnitudes: every byte window of the product
        int32_t x = (int32_t)next(), y = (int32_t)next();
        mul_lines(x >> (k % 31), y >> ((k / 31) % 31));
    }
    for (uint16_t k = 0; k < 300; ++k) {
        int32_t z = (int32_t)next();
        line("mf", fx::sigmoid(z >> 10), fx::gauss(z >> 12));
    }
    // whole control steps: random sensor words, every 50th step extreme values
    cs.set_decimation(5);
    for (uint16_t k = 0; k < 1500; ++k) {
        uint32_t r1 = next(), r2 = next();
        int16_t ay = (int16_t)((int32_t)(r1 & 0x1FFF) - 4096 - 1000);
        int16_t az = (int16_t)(16000 - (int32_t)((r1 >> 13) & 0x3FF));
        int16_t gx = (int16_t)((int32_t)((r2 & 0x7FF)) - 1024);
        int32_t enc = (int32_t)((r2 >> 11) & 0x7F) - 64;
        if (k % 50 == 49) { ay = -32768; az = 32767; gx = 32767; enc = 2000000L; }
        int32_t out = cs.step(ay, az, gx, enc, 1000);
        line("step", out, cs.phi);
        if (k % 25 == 0) {
            line("state", cs.kalman.bias, cs.kalman.P[1][1]);
            line("a", cs.fuzzy.a[4][1], cs.fuzzy.a[2][2]);
        }
    }
    // the compensated accelerometer roll (16x16 products, Q14 factors) through whole steps
    cs.set_speed(5.0);  // switches it on; the gains then as integers (the AVR's double is a float)
    cs.set_imu_height(0.4);
    cs.accel.k_yaw = -152878548L;  // the host's 5 m/s, 0.4 m
    cs.accel.k_h = 195684541L;
    for (uint16_t k = 0; k < 300; ++k) {
        uint32_t r1 = next(), r2 = next();
        int16_t ay = (int16_t)((int32_t)(r1 & 0x3FFF) - 8192);
        int16_t az = (int16_t)(16000 - (int32_t)((r1 >> 14) & 0x7FF));
        int16_t gx = (int16_t)((int32_t)((r2 & 0xFFF)) - 2048), gz = (int16_t)((int32_t)((r2 >> 12) & 0x1FFF) - 4096);
        if (k % 50 == 49) { ay = 32767; az = -32768; gx = -32768; gz = 32767; }
        line("step", cs.step(ay, az, gx, gz, 0, 2000), cs.phi_acc);
    }
    // the loop period prepared ahead (set_loop_period), then steps at it, at another dt and back
    cs.set_loop_period(4000);
    for (uint16_t k = 0; k < 60; ++k) {
        uint32_t r1 = next(), r2 = next();
        int16_t ay = (int16_t)((int32_t)(r1 & 0x3FFF) - 8192), az = (int16_t)(16000 - (int32_t)((r1 >> 14) & 0x7FF));
        int16_t gx = (int16_t)((int32_t)((r2 & 0xFFF)) - 2048), gz = (int16_t)((int32_t)((r2 >> 12) & 0x1FFF) - 4096);
        line("step", cs.step(ay, az, gx, gz, (int32_t)(r2 >> 26) - 32, (k >= 30 && k < 35) ? 1000 : 4000), cs.out);
    }
    io_puts("done\n");
    io_end();
    return 0;
}
