/* The fused physics step of swarm_env (n velocity-Verlet steps of B engagements per call, forward
 * and backward), float32 and float64.
 *
 * Built at first use by swarm_env/sim/kernels/native_step.py exactly as the pair kernel (native.py:
 * the same compiler, flags, cache and fallback rules) and loaded with ctypes; without it the torch
 * step of swarm_env/sim/physics.py runs. It includes the pair kernel (_pairs.c) for its pairwise
 * evaluation (the same code; built without -ffinite-math-only, see native._DROP_FLAGS, so the same
 * results to float rounding), and adds the
 * mode rules, the integrator, the P0 removals and the log-space hazards (_step_impl.h, once per
 * type). Plain C99, no Python or torch headers. */
#include "_pairs.c"

int swarm_step_abi(void) { return 1; }

/* dims: B, N, M, n, ctrl kind (0: u held (B, M, 3), 1: u per step (n, B, M, 3), 2: prescribed
 * positions (n, B, M, 3)), has w_seq, log_hazard, record, tape_every (0: no tape), nthreads */
enum { D_B, D_N, D_M, D_STEPS, D_KIND, D_WSEQ, D_HAZ, D_REC, D_TAPE, D_THREADS };
/* forward pointers: inputs, then outputs */
enum { I_X, I_V, I_QA, I_S, I_W, I_QD, I_Q0, I_LQ0, I_H, I_F, I_LA, I_LD, I_LH, I_AA, I_AD, I_AH, I_CTRL, I_WSEQ,
       I_DRAWS, O_X, O_V, O_QA, O_S, O_W, O_QD, O_Q0, O_LQ0, O_AA, O_AD, O_AH, O_F, O_LA, O_LD, O_LH, O_HQ0,
       O_HQA, O_HQD, O_HLQ0, O_RX, O_RS, O_ZH, O_ZA, O_TAPE, P_COUNT };
/* backward pointers */
enum { B_TAPE, B_H, B_CTRL, G_X, G_V, G_QA, G_S, G_W, G_QD, G_Q0, G_LQ0, G_F, G_LA, G_LD, G_LH, G_HQ0, G_HQA,
       G_HQD, G_HLQ0, G_RX, G_RS, G_ZH, G_ZA, R_X, R_V, R_QA, R_S, R_W, R_QD, R_Q0, R_LQ0, R_F, R_LA, R_LD, R_LH,
       R_CTRL, R_WSEQ, BP_COUNT };


/* log(x) for x > 0 (Cephes' logf: the mantissa in [sqrt(1/2), sqrt 2), a degree-9 polynomial, about
 * 1 ulp), written with bit operations so that the hazard loops vectorise. A subnormal x (a survival
 * weight that has underflowed, e.g. a destroyed defender's in P2) is scaled by 2^23 first: read as a
 * normal number its log would be up to 16 too large, and the adjoint of log w (gl / w, with gl taken
 * from the too-large log) overflowed to inf and made a whole float32 gradient NaN. */
static inline float log_f32(float x) {
    const int sub = x < 1.17549435e-38f; /* FLT_MIN */
    x = sub ? x * 8388608.0f : x;
    int32_t bits;
    memcpy(&bits, &x, sizeof bits);
    int32_t e = ((bits >> 23) & 0xff) - 126 - (sub ? 23 : 0);
    bits = (bits & 0x007fffff) | 0x3f000000; /* mantissa in [0.5, 1) */
    float f;
    memcpy(&f, &bits, sizeof f);
    const int small = f < 0.707106781186547524f;
    e -= small;
    f = small ? f + f - 1.0f : f - 1.0f;
    const float z = f * f;
    float y = 7.0376836292e-2f;
    y = y * f - 1.1514610310e-1f;
    y = y * f + 1.1676998740e-1f;
    y = y * f - 1.2420140846e-1f;
    y = y * f + 1.4249322787e-1f;
    y = y * f - 1.6668057665e-1f;
    y = y * f + 2.0000714765e-1f;
    y = y * f - 2.4999993993e-1f;
    y = y * f + 3.3333331174e-1f;
    y = y * f * z;
    const float ef = (float)e;
    y += -2.12194440e-4f * ef;
    y += -0.5f * z;
    return f + y + 0.693359375f * ef;
}

/* erfcx(z) = exp(z^2) erfc(z) for z >= 0. float32: below 8, t Q(t) with the pair kernel's fit
 * (erfc_exp_f32: relative error 3.9e-8); above, the asymptotic series to u^5 (u = 1 / z^2; its
 * error at z = 8 is 2.4e-9). float64: below 26, erfc(z) exp(z^2) (libm; the rounding of z^2 gives
 * at most 6e-14 relative at z = 26, which moves log erfc(z) by 1e-16 of its size); above, the
 * series to u^7 (error below 2e-17). */
static inline float erfcx_f32(float z) {
    const float t = 1.0f / (1.0f + 0.5f * z);
    const float q = erfcx_q_f32(t);
    const float zb = z > 8.0f ? z : 8.0f;
    const float u = 1.0f / (zb * zb);
    const float a = (0.56418958354775628f / zb) *
                    (1.0f + u * (-0.5f + u * (0.75f + u * (-1.875f + u * (6.5625f + u * -29.53125f)))));
    return z < 8.0f ? t * q : a;
}

static inline double erfcx_f64(double z) {
    if (z < 26.0) return erfc(z) * exp(z * z);
    const double u = 1.0 / (z * z);
    return (0.56418958354775628 / z) *
           (1.0 + u * (-0.5 + u * (0.75 + u * (-1.875 + u * (6.5625 + u * (-29.53125 + u * (162.421875 +
                                                                                       u * -1055.7421875)))))));
}

#define REAL float
#define UINT uint32_t
#define EXP_MASK 0x7f800000u
#define SIGN_BIT 0x80000000u
#define QUIET_BIT 0x00400000u
#define SUF _f32
#define SQRT sqrtf
#define EXPN exp_neg_f32
#define EXPL expf
#define LOG log_f32
#define LOG1P log1pf
#define ERFCX erfcx_f32
#include "_step_impl.h"
#undef REAL
#undef UINT
#undef EXP_MASK
#undef SIGN_BIT
#undef QUIET_BIT
#undef SUF
#undef SQRT
#undef EXPN
#undef EXPL
#undef LOG
#undef LOG1P
#undef ERFCX

#define REAL double
#define UINT uint64_t
#define EXP_MASK 0x7ff0000000000000ull
#define SIGN_BIT 0x8000000000000000ull
#define QUIET_BIT 0x0008000000000000ull
#define SUF _f64
#define SQRT sqrt
#define EXPN exp
#define EXPL exp
#define LOG log
#define LOG1P log1p
#define ERFCX erfcx_f64
#include "_step_impl.h"
