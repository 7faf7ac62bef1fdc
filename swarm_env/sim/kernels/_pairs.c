/* The fused all-pairs kernel of swarm_env (forward and backward), float32 and float64.
 *
 * Built at first use by swarm_env/native.py with the system C compiler into the user's cache and
 * loaded with ctypes; without a compiler the torch kernel of swarm_env/physics.py runs instead.
 * Plain C99 and pthreads, no Python or torch headers (it builds in a few seconds). The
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
static inline float erfcx_q_f32(float t) {  /* Q(t): erfcx(z) = t Q(t) */
    float q = -5.7839361027e-02f;
    q = q * t + 2.7850623816e-01f;
    q = q * t + -4.7446583808e-01f;
    q = q * t + 2.6327196120e-01f;
    q = q * t + -1.6247087758e-02f;
    q = q * t + 1.9820045893e-01f;
    q = q * t + 2.4426696591e-01f;
    q = q * t + 2.8221045549e-01f;
    q = q * t + 2.8209616846e-01f;
    return q;
}

static inline float erfc_exp_f32(float z, float *e) {
    const float t = 1.0f / (1.0f + 0.5f * z);
    const float q = erfcx_q_f32(t);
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

/* Run fn on the n jobs of the array jobs (each size bytes; n <= 64): one job in this thread (small
 * batches, the environments' steps: no thread machinery at all); else on torch's own OpenMP pool
 * (the one libgomp.so.1 of the process, where the build links it: no second set of threads competing
 * with torch's, which spin for a while after each of torch's parallel regions), or on POSIX threads
 * (a thread that cannot be started has its job run here). Returns the last nonzero status of a job
 * (0: every job succeeded). Shared by the pair kernel and the fused step. */
typedef int (*job_fn)(void *);
typedef struct {
    job_fn fn;
    void *arg;
    int status;
} Task;

#ifndef _OPENMP
static void *task_thread(void *p) {
    Task *k = (Task *)p;
    k->status = k->fn(k->arg);
    return NULL;
}
#endif

/* the threads for a batch: at least 1, at most one per engagement and 64 */
static int thread_count(int nthreads, int64_t batch) {
    if (nthreads < 1) nthreads = 1;
    if (nthreads > batch) nthreads = (int)(batch > 0 ? batch : 1);
    return nthreads > 64 ? 64 : nthreads;
}

static int run_parallel(void *jobs, size_t size, int n, job_fn fn) {
    if (n <= 1) return fn(jobs);
    int status = 0;
#ifdef _OPENMP
    int st[64] = {0};
#pragma omp parallel for num_threads(n) schedule(static)
    for (int t = 0; t < n; t++) st[t] = fn((char *)jobs + (size_t)t * size);
    for (int t = 0; t < n; t++)
        if (st[t]) status = st[t];
#else
    pthread_t tid[64];
    Task task[64];
    int started[64] = {0};
    for (int t = 0; t < n; t++) {
        task[t].fn = fn;
        task[t].arg = (char *)jobs + (size_t)t * size;
        task[t].status = 0;
    }
    for (int t = 1; t < n; t++) started[t] = pthread_create(&tid[t], NULL, task_thread, &task[t]) == 0;
    for (int t = 1; t < n; t++)
        if (!started[t]) task_thread(&task[t]);
    task_thread(&task[0]);
    for (int t = 1; t < n; t++)
        if (started[t]) pthread_join(tid[t], NULL);
    for (int t = 0; t < n; t++)
        if (task[t].status) status = task[t].status;
#endif
    return status;
}

#define REAL float
#define UINT uint32_t
#define EXP_MASK 0x7f800000u
#define QUIET_BIT 0x00400000u
#define SUF _f32
#define SQRT sqrtf
#define ERFC erfc_f32
#define ERFC_EXP erfc_exp_f32
#define LOG1P log1pf
#include "_pairs_impl.h"  /* undefines its parameters at its end */

#define REAL double
#define UINT uint64_t
#define EXP_MASK 0x7ff0000000000000ull
#define QUIET_BIT 0x0008000000000000ull
#define SUF _f64
#define SQRT sqrt
#define ERFC erfc
#define ERFC_EXP erfc_exp_f64
#define LOG1P log1p
#include "_pairs_impl.h"  /* undefines its parameters at its end */
