// The paper's 9-rule TSK fuzzy controller in fixed point: fixed consequents ("Fuzzy FIS") or tuned
// online by the critic (eq 15, 20-24). Contract: hil_sim/control/fuzzy.py (the double reference).
#ifndef FX_FUZZY_Q_H
#define FX_FUZZY_Q_H
#include "fixed.h"

#define FX_INPUT_E 0
#define FX_INPUT_DE 1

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
#define FX_FUZZY_SLICES 10
#define FX_FUZZY_HALF_SLICES ((FX_FUZZY_SLICES + 1) / 2)  // per step when an outer period is shorter (control_step.cpp)

class FuzzyQ {
public:
    explicit FuzzyQ(bool critic = true);
    void reset();  // initial consequents back, error history cleared; parameters kept

    // Setters validate (finite, range) before storing anything; they return FX_OK or FX_ERR_*.
    int8_t set_membership(uint8_t input, double slope, double centre, double sigma);
    int8_t set_critic(double k1, double k2, double eta);  // each finite, in [0, 100]
    int8_t set_delta_max(double delta_max_rad);           // (0, 4]
    int8_t set_a_max(double a_max);                       // (0, 500], or 0 for no clamp
    // Initial consequent (also applied to the current table): rule j 0..8, coefficient m 0..2
    int8_t set_consequent(uint8_t j, uint8_t m, double value);  // |value| <= 500
    void set_critic_enabled(bool on) { critic = on; }

    // One outer tick: phi_ref, phi in FXQ_RAD; returns delta_ref (FXQ_RAD), clamped.
    // = begin() and run_slice() until it returns true.
    int32_t step(int32_t phi_ref, int32_t phi);
    // The same tick in slices: begin() takes the inputs (finishing a tick still in progress first);
    // each run_slice() does the next part and returns true with the tick's delta_ref and consequents
    // final. Slices (balanced by their worst cost, all 9 rules firing; the critic reads the previous
    // tick's wn, so it ends before the normalization writes the new ones): 0 de memberships, 1 critic r
    // and g, 2..4 consequents of rules 0..2, 3..5, 6..8, 5 e memberships and finish() (e_prev, de_prev,
    // ticks), 6 the weights and their normalization (wn), 7 A_m of rules 0..2, 8 rules 3..6,
    // 9 rules 7..8, u and delta_ref.
    void begin(int32_t phi_ref, int32_t phi);
    bool run_slice();
    bool busy() const { return slice < FX_FUZZY_SLICES; }
    // The stages of step(), callable one by one (the cycle benchmark times them):
    void errors(int32_t phi_ref, int32_t phi);  // e, de
    void adapt();                               // critic update (needs errors())
    int32_t infer();                            // memberships, weights, u, delta_ref
    void finish();                              // keep e, de, wn for the next tick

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
    uint8_t slice;                  // next slice of the tick in progress; FX_FUZZY_SLICES: idle
    uint16_t mu_e[3], mu_de[3], w[9];  // this tick's memberships, weights (normalized in place)
    int32_t gm[3];                  // critic increments per unit weight, FXQ_A
    int32_t A[3];                   // sum_j wn_j a_mj, FXQ_A
    bool adapt_on;                  // this tick updates the consequents
    uint32_t weights();  // w from mu_e, mu_de; returns their sum
    void normalize();    // weights(), then wn
    void critic_r();
    void critic_g();
    void adapt_rules(uint8_t j0, uint8_t j1);
    void accumulate(uint8_t j0, uint8_t j1);
    int32_t output();
};

#endif
