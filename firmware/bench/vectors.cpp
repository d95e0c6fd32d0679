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

int main() {
    io_init();
    // primitives at and beyond the limits
    static const int32_t edge[] = {0, 1, -1, 32767, -32768, 65535, 65536, -65536, 2147483647L, -2147483647L - 1,
                                   1073741824L, -1073741824L, 123456789L, -987654321L};
    const uint8_t n = sizeof(edge) / sizeof(edge[0]);
    for (uint8_t i = 0; i < n; ++i)
        for (uint8_t j = 0; j < n; ++j) {
            line("mul", fx::mul(edge[i], edge[j], 16), fx::mul(edge[i], edge[j], 31));
            line("add", fx::add(edge[i], edge[j]), fx::sub(edge[i], edge[j]));
            line("atan", fx::atan2_deg(edge[i] >> 16, edge[j] >> 16), fx::mulw(edge[i], (uint16_t)edge[j]));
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
    io_puts("done\n");
    io_end();
    return 0;
}
