// The paper's 9-rule TSK fuzzy controller in fixed point: fixed consequents ("Fuzzy FIS") or tuned
// online by the critic (eq 15, 20-24). Contract: hil_sim/control/fuzzy.py (the double reference).
#ifndef FX_FUZZY_Q_H
#define FX_FUZZY_Q_H
#include "fixed.h"

#define FX_INPUT_E 0
#define FX_INPUT_DE 1

// The controller's two forms (hil_sim/control/fuzzy.py CONTROLLER_FORMS): the paper's, exactly, and our
// low-speed extension (docs/controllers.md, section 9): below the schedule's last knot (10 km/h) delta_ref =
// k_delta delta + u, the consequents see (g_e e, g_de de), de comes from the gyro and a0 is not tuned.
#define FX_FORM_PAPER 0
#define FX_FORM_LOWSPEED 1
#define FX_SCHEDULE_KNOTS 8
#define FX_ONE_K 16777216L        // 1.0 in FXQ_K
#define FX_KT_PER_US 1228166L     // pi/180 2^30 1e-6 in Q16: T pi/180 2^30 = t_us FX_KT_PER_US / 2^16

// Membership slopes and 1/sigma (1/rad, <= 1000): Q12, so that slope * x (FXQ_RAD) is FXQ_Z after a
// shift by 24, the one product shift the fuzzy tick's fast mulq24 has (fuzzy_q.cpp).
#define FXQ_MF 12

struct MembershipQ {
    int32_t slope;      // FXQ_MF (1/rad)
    int32_t centre;     // FXQ_RAD
    int32_t inv_sigma;  // FXQ_MF (1/rad)
    int32_t zc;         // slope * centre, FXQ_Z: N = sigmoid(-(slope x + zc)), P = sigmoid(slope x - zc)
};

// One outer tick of the controller runs as FX_FUZZY_SLICES slices (see FuzzyQ::run_slice), so that
// ControlStep can spread it over the inner ticks that follow (docs/fixed_point.md).
// Defaults (hil_sim/control/fuzzy.py): Table I memberships, PD-like consequents, delta_max 0.6 rad.
// Integer literals (not double expressions) so that the AVR build, whose double is a 32-bit float,
// starts from exactly the same bits as the host build.
// Retuned reference table (hil_sim/control/fuzzy.py): kp 10 / 13.5, a2 = +3.0 (kd = -0.03 s at 10 ms).
#define FX_KP_SMALL 41943040L   // 10.0 in FXQ_A
#define FX_KP_LARGE 56623104L   // 13.5
#define FX_A2 12582912L         // +3.0
#define FX_DEFAULT_A_ROWS                                                                                   \
    {0, -FX_KP_LARGE, FX_A2}, {0, -FX_KP_LARGE, FX_A2}, {0, -FX_KP_LARGE, FX_A2},                           \
    {0, -FX_KP_SMALL, FX_A2}, {0, -FX_KP_SMALL, FX_A2}, {0, -FX_KP_SMALL, FX_A2},                           \
    {0, -FX_KP_LARGE, FX_A2}, {0, -FX_KP_LARGE, FX_A2}, {0, -FX_KP_LARGE, FX_A2}
#define FX_UNIFORM_W 7282u      // round(65536 / 9): the weights before the first tick

#define FX_FUZZY_SLICES 10
#define FX_FUZZY_HALF_SLICES ((FX_FUZZY_SLICES + 1) / 2)  // per step when an outer period is shorter (control_step.cpp)

class FuzzyQ {
public:
    // The defaults above, the state reset()'s (FX_CTOR: fixed.h). Memberships (Table I): slope 35 (FXQ_MF), centres 0.2 rad and
    // 0.35 rad per tick (FXQ_RAD), 1/sigma = 1/0.05 and 1/0.15 (FXQ_MF), zc = slope * centre as
    // set_membership computes it (tested); k1 0.05, k2 0.01, eta 0.5 (the paper's simulation, FXQ_K).
    // The low-speed extension off (form paper) at the default 10 km/h, its gyro de's T = 10 ms (the
    // factor as set_outer_period(1000, 10) computes it: kt_of).
    FX_CTOR explicit FuzzyQ(bool crit = true)
        : form(FX_FORM_PAPER), ext(false), k_delta(0), g_e(FX_ONE_K), g_de(FX_ONE_K), kT(kt_of(10000u)),
          phi_ref_prev(0), steer_in(0), a{FX_DEFAULT_A_ROWS}, a_init{FX_DEFAULT_A_ROWS},
          mf{{143360L, 53687091L, 81920L, zc_of(143360L, 53687091L)}, {143360L, 93952410L, 27307L, zc_of(143360L, 93952410L)}},
          k1(838861L), k2(167772L), eta(8388608L), delta_max(161061274L), a_max(0), s(-1), critic(crit), e(0), de(0),
          e_prev(0), de_prev(0), r(0), u(0), delta_ref(0),
          wn{FX_UNIFORM_W, FX_UNIFORM_W, FX_UNIFORM_W, FX_UNIFORM_W, FX_UNIFORM_W, FX_UNIFORM_W, FX_UNIFORM_W,
             FX_UNIFORM_W, FX_UNIFORM_W},
          ticks(0), slice(FX_FUZZY_SLICES), mu_e{}, mu_de{}, rate_in(0), c{}, adapt_on(false), speed_cmh(1000) {}
    void reset();  // initial consequents back, error history cleared; parameters kept

    // Setters validate (finite, range) before storing anything; they return FX_OK or FX_ERR_*.
    int8_t set_membership(uint8_t input, double slope, double centre, double sigma);
    int8_t set_critic(double k1, double k2, double eta);  // each finite, in [0, 100]
    int8_t set_delta_max(double delta_max_rad);           // (0, 4]
    int8_t set_a_max(double a_max);                       // (0, 500], or 0 for no clamp
    // Initial consequent (also applied to the current table): rule j 0..8, coefficient m 0..2
    int8_t set_consequent(uint8_t j, uint8_t m, double value);  // |value| <= 500
    void set_critic_enabled(bool on) { critic = on; }
    // The low-speed extension (ours, not the paper's): the form, the speed its schedule is read at, and the
    // outer period T of its gyro de (ControlStep sets T from the loop period and the decimation).
    int8_t set_form(uint8_t form);             // FX_FORM_PAPER (the default) or FX_FORM_LOWSPEED
    int8_t set_speed(double v_mps);            // [0, 20] m/s, as ControlStep::set_speed
    void set_outer_period(uint16_t dt_us, uint8_t decimation);

    // One outer tick: phi_ref, phi in FXQ_RAD; returns delta_ref (FXQ_RAD), clamped.
    // = begin() and run_slice() until it returns true.
    int32_t step(int32_t phi_ref, int32_t phi) { return step(phi_ref, phi, 0, 0); }
    // The same with the tick's roll rate (FXQ_DEG, the filter's: bias removed) and steering angle (FXQ_RAD),
    // which the low-speed form uses (the paper's ignores them).
    int32_t step(int32_t phi_ref, int32_t phi, int32_t rate, int32_t steer) {
        begin(phi_ref, phi, rate, steer);
        while (!run_slice()) {}
        return delta_ref;
    }
    // The same tick in slices: begin() takes the inputs (finishing a tick still in progress first);
    // each run_slice() does the next part and returns true with the tick's delta_ref and consequents
    // final. Slices (balanced by their worst cost, all 9 rules firing; the critic reads the previous
    // tick's wn, so it ends before the normalization writes the new ones): 0 de memberships, 1 critic r
    // and g, 2..4 consequents of rules 0..2, 3..5, 6..8, 5 e memberships and finish() (e_prev, de_prev,
    // ticks), 6 the weights and their normalization (wn), 7 A_m of rules 0..2, 8 rules 3..6,
    // 9 rules 7..8, u and delta_ref.
    // rate (FXQ_DEG, the filter's: bias removed) and steer (FXQ_RAD): the low-speed form's inputs of this tick
    // (the paper's form ignores them)
    void begin(int32_t phi_ref, int32_t phi, int32_t rate = 0, int32_t steer = 0);
    bool run_slice();
    bool busy() const { return slice < FX_FUZZY_SLICES; }
    // The stages of step() in the paper's form, callable one by one (the cycle benchmark times them; the
    // low-speed extension's parts run in run_slice only):
    void errors(int32_t phi_ref, int32_t phi);  // e, de (de from the gyro in the extension: ext_de())
    void adapt();                               // critic update (needs errors())
    int32_t infer();                            // memberships, weights, u, delta_ref
    void finish();                              // keep e, de, wn for the next tick

    // the low-speed extension (first: offsets below 64 are one AVR instruction away from `this`)
    uint8_t form;                   // FX_FORM_*
    bool ext;                       // its schedule is in force: form lowspeed below the last knot
    int32_t k_delta, g_e, g_de;     // the schedule at the set speed, FXQ_K
    int32_t kT;                     // the gyro de's factor T pi/180 2^30 (set_outer_period)
    int32_t phi_ref_prev;           // FXQ_RAD
    int32_t steer_in;               // this tick's steering angle, k_delta times it from slice 7 (FXQ_RAD)
    int32_t a[9][3], a_init[9][3];  // FXQ_A
    MembershipQ mf[2];
    int32_t k1, k2, eta;            // FXQ_K
    int32_t delta_max, a_max;       // FXQ_RAD, FXQ_A (0: no clamp)
    int8_t s;                       // plant-gradient sign (-1 for Meijaard's convention)
    bool critic;
    // state of the last tick
    int32_t e, de, e_prev, de_prev, r, u, delta_ref;  // FXQ_RAD
    uint16_t wn[9];                 // FXQ_W
    uint16_t ticks;                 // saturates at 65535 (only "first tick or not" matters)
private:
    // slope * centre in FXQ_Z, rounded as fx::mul (ties toward +infinity), for the constant defaults
    static constexpr int32_t zc_of(int32_t slope, int32_t centre) {
        return (int32_t)(((int64_t)slope * centre + (1LL << (FXQ_MF + FXQ_RAD - FXQ_Z - 1))) >> (FXQ_MF + FXQ_RAD - FXQ_Z));
    }
    // T pi/180 2^30 for an outer period of t_us, rounded as set_outer_period's fx::mul (16), for the default
    static constexpr int32_t kt_of(uint32_t t_us) {
        return (int32_t)(((int64_t)t_us * FX_KT_PER_US + (1LL << 15)) >> 16);
    }
    uint8_t slice;                  // next slice of the tick in progress; FX_FUZZY_SLICES: idle
    uint16_t mu_e[3], mu_de[3];     // this tick's memberships
    // A tick's values share bytes where their slices do not overlap (RAM: the uno_hil stack floor):
    // begin() .. slice 0 rate_in, then xde from slice 1; slices 0 .. 4 gm, t_de, then w in slice 6, then A, xe.
    union {
        int32_t rate_in;            // this tick's roll rate (FXQ_DEG), read by ext_de() in slice 0
        int32_t xde;                // the consequents' input g_de de (FXQ_RAD), slice 1 .. 9
    };
    union {
        struct {
            int32_t gm[3];          // critic increments per unit weight, FXQ_A (slices 1 .. 4)
            int32_t t_de;           // de / sigma (FXQ_Z): the de Gaussian's argument, slice 3 to its lookup in 4
        } c;
        uint16_t w[9];              // the weights before normalization (slice 6, normalize())
        struct {
            int32_t A[3];           // sum_j wn_j a_mj, FXQ_A (slices 7 .. 9)
            int32_t xe;             // the consequents' input g_e e (FXQ_RAD), slices 7 .. 9
        } o;
    };
    bool adapt_on;                  // this tick updates the consequents
    uint32_t weights();  // w from mu_e, mu_de; returns their sum
    void normalize();    // weights(), then wn
    void critic_r();
    void critic_g();
    void adapt_rules(uint8_t j0, uint8_t j1);
    void accumulate(uint8_t j0, uint8_t j1);
    int32_t output();
    void ext_de();       // de = (phi_ref - phi_ref_prev) - T rate (the extension's, slice 0)
    void schedule_at(uint16_t v_cmh);
    uint16_t speed_cmh;  // the schedule's speed, km/h x 100
};

#endif
