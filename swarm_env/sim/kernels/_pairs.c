/* The fused all-pairs kernel of swarm_env (forward and backward), float32 and float64.
 *
 * Built at first use by swarm_env/native.py with the system C compiler into the user's cache and
 * loaded with ctypes; without a compiler the torch kernel of swarm_env/physics.py runs instead.
 * Plain C99 and pthreads, no Python or torch headers (so it builds in about a second). The
 * kernel body is _pairs_impl.h, included once per type.
 *
 * float32 transcendentals are written out so the compiler can vectorise the pair loops:
 *   exp(y) for y <= 0: Cody-Waite range reduction and Cephes' degree-5 polynomial (about 1 ulp);
 *   erfc(z) for z in [0, 8] (the caller caps z there: no denormals): exp(-z^2) t Q(t) (below).
 * float64 uses libm's erfc, exp and log1p. */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static inline float exp_neg_f32(float y) {
    y = y < -87.0f ? -87.0f : y;
    const float nf = floorf(y * 1.44269504088896341f + 0.5f);
    const float f = (y - nf * 0.693359375f) - nf * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * f + 1.3981999507e-3f;
    p = p * f + 8.3334519073e-3f;
    p = p * f + 4.1665795894e-2f;
    p = p * f + 1.6666665459e-1f;
    p = p * f + 5.0000001201e-1f;
    const float e = p * f * f + f + 1.0f;
    const int32_t bits = ((int32_t)nf + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return e * scale;
}

/* erfc(z) = exp(-z^2) t Q(t), t = 1 / (1 + z/2), z in [0, 8]: Q a degree-8 polynomial fitted to
 * erfcx(z) / t (relative error 3.9e-8 in exact arithmetic; 2.2e-6 at most in float32 over [0, 8],
 * the rounding of z^2 in exp(-z^2) at large z); the exp(-z^2) is returned too, for Phi' */
static inline float erfc_exp_f32(float z, float *e) {
    const float t = 1.0f / (1.0f + 0.5f * z);
    float q = -5.7839361027e-02f;
    q = q * t + 2.7850623816e-01f;
    q = q * t + -4.7446583808e-01f;
    q = q * t + 2.6327196120e-01f;
    q = q * t + -1.6247087758e-02f;
    q = q * t + 1.9820045893e-01f;
    q = q * t + 2.4426696591e-01f;
    q = q * t + 2.8221045549e-01f;
    q = q * t + 2.8209616846e-01f;
    *e = exp_neg_f32(-z * z);
    return *e * t * q;
}

static inline float erfc_f32(float z) {
    float e;
    return erfc_exp_f32(z, &e);
}

static inline double erfc_exp_f64(double z, double *e) {
    *e = exp(-z * z);
    return erfc(z);
}

int swarm_pairs_abi(void) { return 1; }

#define REAL float
#define UINT uint32_t
#define EXP_MASK 0x7f800000u
#define QUIET_BIT 0x00400000u
#define SUF _f32
#define SQRT sqrtf
#define ERFC erfc_f32
#define ERFC_EXP erfc_exp_f32
#define LOG1P log1pf
#include "_pairs_impl.h"
#undef REAL
#undef UINT
#undef EXP_MASK
#undef QUIET_BIT
#undef SUF
#undef SQRT
#undef ERFC
#undef ERFC_EXP
#undef LOG1P

#define REAL double
#define UINT uint64_t
#define EXP_MASK 0x7ff0000000000000ull
#define QUIET_BIT 0x0008000000000000ull
#define SUF _f64
#define SQRT sqrt
#define ERFC erfc
#define ERFC_EXP erfc_exp_f64
#define LOG1P log1p
#include "_pairs_impl.h"
