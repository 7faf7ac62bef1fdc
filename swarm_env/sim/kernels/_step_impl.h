/* The fused physics step for one floating type: n velocity-Verlet steps of B engagements in one
 * call, forward and backward. Included by _step.c once per type, after the pair kernel
 * (_pairs_impl.h) of the same type, with REAL, UINT, SUF, EXP_MASK, QUIET_BIT and the functions
 * SQRT, EXPN (exp of y <= ~0, vectorisable), EXPL (libm's exp: attrition and the P0 draws),
 * LOG (vectorisable log of x > 0), LOG1P, ERFCX defined.
 *
 * The model is swarm_env/sim/physics.py's advance (the reference, whose comments number
 * the stages 1-5 as here) and, for the optimisers' log-space hazards, kernels/hazards.py's
 * log_hazards / log_pair_hazard; the pairwise evaluation is the pair kernel's forward_one /
 * backward_one, so the forces and log-factors are those of native.py to the last bit.
 *
 * Per engagement and step k (state at t_k, E_k = the cached evaluation F_k, la_k, ld_k, lh_k):
 *   [hazards H_k of the configuration at t_k, if asked]
 *   1-2. v_half = v + dt/2 sat(F_k - b v); x' = x + dt v_half        (P0/P3: only the alive move)
 *   3.   defenders: s' = s + dt w + dt^2/2 u, w' = w + dt u (u clipped to the box; with v_max:
 *        w' = sat(w + dt u), s' = s + dt/2 (w + w')), or s' prescribed (w' given or (s' - s)/dt)
 *   4.   attrition with E_k (P1-P3: Q' = Q exp(log factor), P3's threshold; P0: the draws)
 *   5.   E_{k+1} = pair evaluation of the new configuration; v' = v_half + dt/2 sat(F_{k+1} - b v_half)
 * Engagements are independent over all n steps: each runs in one thread from start to end.
 *
 * The backward is the exact reverse sweep (the adjoint of every stage above, in reverse order),
 * recomputing inside each step from a tape of the states at t_0 .. t_n (positions, velocities, Q,
 * alive flags and E: 12 N + 9 M + 4 numbers per step and engagement). The pair evaluation's adjoint
 * is the pair kernel's backward_one. */

#define SFN(name) CAT(name, SUF)
#define LOG_ZERO_R ((REAL)-1e30)

typedef struct {
    FN(Prm) pp; /* the pair kernel's constants */
    REAL dt, hdt, hdt2, damping, a_max, a_max2, u_max, v_max, v_max2, thr, lwa, lwd, kern_a, kern_d;
    int has_vmax, ser_a, ser_d, mode; /* mode: 0..3 = P0..P3 */
} SFN(SPrm);

/* prm: the pair kernel's 14 values, then dt, damping, a_max, u_max, v_max (<= 0: none),
 * threshold, log(lambda_a dt), log(lambda_d dt), hazard series flags (a, d), mode */
static SFN(SPrm) SFN(load_sprm)(const double *v) {
    SFN(SPrm) q;
    q.pp = FN(load_prm)(v);
    const double dt = v[14];
    q.dt = (REAL)dt; q.hdt = (REAL)(0.5 * dt); q.hdt2 = (REAL)(0.5 * dt * dt);
    q.damping = (REAL)v[15]; q.a_max = (REAL)v[16]; q.a_max2 = (REAL)(v[16] * v[16]);
    q.u_max = (REAL)v[17]; q.has_vmax = v[18] > 0.0; q.v_max = (REAL)v[18]; q.v_max2 = (REAL)(v[18] * v[18]);
    q.thr = (REAL)v[19]; q.lwa = (REAL)v[20]; q.lwd = (REAL)v[21];
    q.ser_a = v[22] != 0.0; q.ser_d = v[23] != 0.0; q.mode = (int)v[24];
    q.kern_a = (REAL)v[10]; q.kern_d = (REAL)v[11];
    return q;
}

/* ---- saturation: sat(a) = a * a_max / sqrt(max(|a|^2, a_max^2)), as model.saturate --------- */
static inline REAL SFN(sat_scale)(REAL n2, REAL amax, REAL amax2) {
    return amax * ((REAL)1 / SQRT(n2 > amax2 ? n2 : amax2));
}

/* g <- J_sat(a)^T g: s g where |a|^2 < a_max^2, s (g - a (a . g) / |a|^2) where saturated (torch's
 * clamp passes the gradient at equality) */
static inline void SFN(sat_vjp)(const REAL *a, REAL amax, REAL amax2, REAL *g) {
    const REAL n2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
    const REAL s = SFN(sat_scale)(n2, amax, amax2);
    if (n2 >= amax2) {
        const REAL c = (a[0] * g[0] + a[1] * g[1] + a[2] * g[2]) / n2;
        g[0] = s * (g[0] - c * a[0]); g[1] = s * (g[1] - c * a[1]); g[2] = s * (g[2] - c * a[2]);
    } else {
        g[0] *= s; g[1] *= s; g[2] *= s;
    }
}

/* ---- log-space hazards (hazards.log_pair_hazard, log_hazards) -------------------------------- */
/* log t = lw + log erfcx(z) - z^2 and the hazard log(-log(1 - t)) by its series, or the closed form
 * above t = 0.01 (series = 0 only); the LOG_ZERO clamp is the caller's */
static inline REAL SFN(haz_of)(REAL log_t, int series) {
    const REAL tt = EXPN(log_t > (REAL)-80 ? log_t : (REAL)-80);
    const REAL ser = log_t + tt * ((REAL)0.5 + tt * ((REAL)(5.0 / 24.0) + tt * (REAL)0.125));
    if (series || tt < (REAL)0.01) return ser;
    const REAL tc = tt < (REAL)(1.0 - 1e-12) ? tt : (REAL)(1.0 - 1e-12);
    return LOG(-LOG1P(-tc));
}

/* d hazard / d log t */
static inline REAL SFN(haz_d)(REAL log_t, int series) {
    const REAL tt = EXPN(log_t > (REAL)-80 ? log_t : (REAL)-80);
    const REAL dtt = log_t >= (REAL)-80 ? tt : (REAL)0;
    if (series || tt < (REAL)0.01) return (REAL)1 + dtt * ((REAL)0.5 + tt * ((REAL)(5.0 / 12.0) + (REAL)0.375 * tt));
    const REAL pass = tt <= (REAL)(1.0 - 1e-12) ? (REAL)1 : (REAL)0;
    return dtt * pass / (((REAL)1 - tt) * -LOG1P(-tt));
}

/* log(rate_dt e), LOG_ZERO where e <= 0 */
static inline REAL SFN(log_w)(REAL e, REAL lrate) { return e > 0 ? LOG(e > 0 ? e : (REAL)1) + lrate : LOG_ZERO_R; }

/* The hazards are laid out for vectorisation over the attackers: a tile of up to HT attackers as
 * structure of arrays, the pair values of every defender over the tile in rows of HT, the log-sum-exp
 * per attacker as running maxima and sums over the rows. ``series`` is a constant at each call (one
 * loop per variant; the closed form calls log1p, which does not vectorise). */
#ifndef HT
#define HT 256
#endif

static inline size_t SFN(haz_work)(int64_t m) { return (size_t)(3 * m + 10) * HT + (size_t)m; }

/* the attackers' hazards of one tile of cnt attackers (xs, ys, zs) against the m defenders: out[i] */
static inline void SFN(haz_tile_fwd)(int64_t cnt, int64_t m, const REAL *restrict xs, const REAL *restrict ys,
                                     const REAL *restrict zs, const REAL *s, const REAL *lwd, REAL kd, int series,
                                     REAL *restrict l, REAL *restrict mx, REAL *restrict out) {
    for (int64_t i = 0; i < cnt; i++) mx[i] = LOG_ZERO_R;
    for (int64_t k = 0; k < m; k++) {
        const REAL sx = s[3 * k], sy = s[3 * k + 1], sz = s[3 * k + 2], lw = lwd[k];
        REAL *restrict lk = l + k * HT;
        for (int64_t i = 0; i < cnt; i++) {
            const REAL dx = xs[i] - sx, dy = ys[i] - sy, dz = zs[i] - sz;
            const REAL z = (dx * dx + dy * dy + dz * dz) * kd;
            const REAL v = SFN(haz_of)(lw + LOG(ERFCX(z)) - z * z, series);
            const REAL lc = v > LOG_ZERO_R ? v : LOG_ZERO_R;
            lk[i] = lc;
            mx[i] = lc > mx[i] ? lc : mx[i];
        }
    }
    for (int64_t i = 0; i < cnt; i++) out[i] = 0;
    for (int64_t k = 0; k < m; k++) {
        const REAL *restrict lk = l + k * HT;
        for (int64_t i = 0; i < cnt; i++) out[i] += EXPN(lk[i] - mx[i]);
    }
    for (int64_t i = 0; i < cnt; i++) {
        const REAL r = LOG(out[i]) + mx[i];
        out[i] = r > LOG_ZERO_R ? r : LOG_ZERO_R;
    }
}

/* the HVU's hazard: log-sum-exp over the attackers of their pair values (into l, n entries) */
static inline REAL SFN(haz_hvu_fwd)(int64_t n, const REAL *restrict x, const REAL *h, const REAL *restrict ea,
                                    REAL lrate, REAL ka, int series, REAL *restrict l) {
    const REAL h0 = h[0], h1 = h[1], h2 = h[2];
    REAL mx = LOG_ZERO_R;
    for (int64_t i = 0; i < n; i++) {
        const REAL dx = x[3 * i] - h0, dy = x[3 * i + 1] - h1, dz = x[3 * i + 2] - h2;
        const REAL z = (dx * dx + dy * dy + dz * dz) * ka;
        const REAL v = SFN(haz_of)(SFN(log_w)(ea[i], lrate) + LOG(ERFCX(z)) - z * z, series);
        const REAL lc = v > LOG_ZERO_R ? v : LOG_ZERO_R;
        l[i] = lc;
        mx = lc > mx ? lc : mx;
    }
    if (n == 0) return LOG_ZERO_R;
    REAL sum = 0;
    for (int64_t i = 0; i < n; i++) sum += EXPN(l[i] - mx);
    const REAL r = LOG(sum) + mx;
    return r > LOG_ZERO_R ? r : LOG_ZERO_R;
}

/* the hazards of one configuration: *lh = log of the HVU's increment, la[i] of attacker i's
 * (LOG_ZERO where zero; P3: where attacker i is dropped); la NULL: the HVU's only. work: haz_work(m). */
static void SFN(haz_fwd)(const SFN(SPrm) *q, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                         const REAL *ea, const REAL *ed, const REAL *aa, REAL *lh, REAL *la, REAL *work) {
    REAL *l = work, *mx = l + m * HT + HT, *xs = mx + HT, *ys = xs + HT, *zs = ys + HT, *lwd = zs + HT;
    REAL *lh_row = work; /* the HVU's pair values: n entries, in tiles of HT */
    if (n <= (int64_t)(m * HT + HT))
        *lh = q->ser_a ? SFN(haz_hvu_fwd)(n, x, h, ea, q->lwa, q->kern_a, 1, lh_row)
                       : SFN(haz_hvu_fwd)(n, x, h, ea, q->lwa, q->kern_a, 0, lh_row);
    else { /* many attackers, few defenders: the HVU's log-sum-exp over tiles */
        REAL acc = LOG_ZERO_R;
        for (int64_t i0 = 0; i0 < n; i0 += HT) {
            const int64_t cnt = n - i0 < HT ? n - i0 : HT;
            const REAL r = q->ser_a ? SFN(haz_hvu_fwd)(cnt, x + 3 * i0, h, ea + i0, q->lwa, q->kern_a, 1, lh_row)
                                    : SFN(haz_hvu_fwd)(cnt, x + 3 * i0, h, ea + i0, q->lwa, q->kern_a, 0, lh_row);
            const REAL hi = r > acc ? r : acc, lo = r > acc ? acc : r;
            acc = hi + LOG1P(EXPN(lo - hi));
        }
        *lh = acc > LOG_ZERO_R ? acc : LOG_ZERO_R;
    }
    if (!la) return;
    if (m == 0) {
        for (int64_t i = 0; i < n; i++) la[i] = LOG_ZERO_R;
        return;
    }
    for (int64_t k = 0; k < m; k++) lwd[k] = SFN(log_w)(ed[k], q->lwd);
    for (int64_t i0 = 0; i0 < n; i0 += HT) {
        const int64_t cnt = n - i0 < HT ? n - i0 : HT;
        for (int64_t i = 0; i < cnt; i++) {
            xs[i] = x[3 * (i0 + i)]; ys[i] = x[3 * (i0 + i) + 1]; zs[i] = x[3 * (i0 + i) + 2];
        }
        if (q->ser_d)
            SFN(haz_tile_fwd)(cnt, m, xs, ys, zs, s, lwd, q->kern_d, 1, l, mx, la + i0);
        else
            SFN(haz_tile_fwd)(cnt, m, xs, ys, zs, s, lwd, q->kern_d, 0, l, mx, la + i0);
    }
    if (q->mode == 3)
        for (int64_t i = 0; i < n; i++)
            if (aa[i] == 0) la[i] = LOG_ZERO_R;
}

/* the adjoint of one tile: gi[i] the gradients of the tile's la (masked); adds into the tile's
 * position gradients gxs, gys, gzs, the defenders' gs and the defenders' weights' ged */
static inline void SFN(haz_tile_bwd)(int64_t cnt, int64_t m, const REAL *restrict xs, const REAL *restrict ys,
                                     const REAL *restrict zs, const REAL *s, const REAL *lwd, const REAL *ed, REAL kd,
                                     int series, const REAL *restrict gi, REAL *restrict l, REAL *restrict dl,
                                     REAL *restrict gf, REAL *restrict mx, REAL *restrict r, REAL *restrict gxs,
                                     REAL *restrict gys, REAL *restrict gzs, REAL *gs, REAL *ged) {
    const REAL c2 = (REAL)(2.0 * -1.1283791670955126) * kd; /* 2 kd d log erfc(z) / dz = 2 kd c2 / erfcx(z) */
    for (int64_t i = 0; i < cnt; i++) mx[i] = LOG_ZERO_R;
    for (int64_t k = 0; k < m; k++) {
        const REAL sx = s[3 * k], sy = s[3 * k + 1], sz = s[3 * k + 2], lw = lwd[k];
        REAL *restrict lk = l + k * HT, *restrict dk = dl + k * HT, *restrict fk = gf + k * HT;
        for (int64_t i = 0; i < cnt; i++) {
            const REAL dx = xs[i] - sx, dy = ys[i] - sy, dz = zs[i] - sz;
            const REAL z = (dx * dx + dy * dy + dz * dz) * kd;
            const REAL ex = ERFCX(z);
            const REAL log_t = lw + LOG(ex) - z * z;
            const REAL v = SFN(haz_of)(log_t, series);
            const REAL lc = v > LOG_ZERO_R ? v : LOG_ZERO_R;
            const REAL d = v >= LOG_ZERO_R ? SFN(haz_d)(log_t, series) : (REAL)0;
            lk[i] = lc;
            dk[i] = d;
            fk[i] = d * c2 / ex;
            mx[i] = lc > mx[i] ? lc : mx[i];
        }
    }
    for (int64_t i = 0; i < cnt; i++) r[i] = 0;
    for (int64_t k = 0; k < m; k++) {
        const REAL *restrict lk = l + k * HT;
        for (int64_t i = 0; i < cnt; i++) r[i] += EXPN(lk[i] - mx[i]);
    }
    REAL *restrict g = mx; /* the gradient of each attacker's log-sum-exp, 0 where clamped */
    for (int64_t i = 0; i < cnt; i++) {
        const REAL lse = LOG(r[i]) + mx[i];
        g[i] = lse >= LOG_ZERO_R ? gi[i] : (REAL)0;
        r[i] = lse;
    }
    for (int64_t k = 0; k < m; k++) {
        const REAL sx = s[3 * k], sy = s[3 * k + 1], sz = s[3 * k + 2];
        const REAL *restrict lk = l + k * HT, *restrict dk = dl + k * HT, *restrict fk = gf + k * HT;
        REAL ax = 0, ay = 0, az = 0, ge = 0;
        for (int64_t i = 0; i < cnt; i++) {
            const REAL wgt = g[i] * EXPN(lk[i] - r[i]);
            ge += wgt * dk[i];
            const REAL g2 = wgt * fk[i];
            const REAL dx = xs[i] - sx, dy = ys[i] - sy, dz = zs[i] - sz;
            gxs[i] += g2 * dx; gys[i] += g2 * dy; gzs[i] += g2 * dz;
            ax += g2 * dx; ay += g2 * dy; az += g2 * dz;
        }
        gs[3 * k] -= ax; gs[3 * k + 1] -= ay; gs[3 * k + 2] -= az;
        if (ed[k] > 0) ged[k] += ge / ed[k];
    }
}

/* the HVU's adjoint (n attackers at x): g_lh the gradient of its (clamped) log-sum-exp */
static inline void SFN(haz_hvu_bwd)(int64_t n, const REAL *restrict x, const REAL *h, const REAL *restrict ea,
                                    REAL lrate, REAL ka, int series, REAL g_lh, REAL *restrict l, REAL *restrict dl,
                                    REAL *restrict gx, REAL *restrict gea) {
    const REAL h0 = h[0], h1 = h[1], h2 = h[2], c2 = (REAL)(2.0 * -1.1283791670955126) * ka;
    REAL mx = LOG_ZERO_R;
    for (int64_t i = 0; i < n; i++) {
        const REAL dx = x[3 * i] - h0, dy = x[3 * i + 1] - h1, dz = x[3 * i + 2] - h2;
        const REAL z = (dx * dx + dy * dy + dz * dz) * ka;
        const REAL log_t = SFN(log_w)(ea[i], lrate) + LOG(ERFCX(z)) - z * z;
        const REAL v = SFN(haz_of)(log_t, series);
        l[i] = v > LOG_ZERO_R ? v : LOG_ZERO_R;
        dl[i] = v >= LOG_ZERO_R ? SFN(haz_d)(log_t, series) : (REAL)0;
        mx = l[i] > mx ? l[i] : mx;
    }
    REAL sum = 0;
    for (int64_t i = 0; i < n; i++) sum += EXPN(l[i] - mx);
    const REAL r = LOG(sum) + mx;
    const REAL g = r >= LOG_ZERO_R ? g_lh : (REAL)0;
    for (int64_t i = 0; i < n; i++) {
        const REAL gl = g * EXPN(l[i] - r) * dl[i]; /* d / d log t of pair i */
        if (ea[i] > 0) gea[i] += gl / ea[i];
        const REAL dx = x[3 * i] - h0, dy = x[3 * i + 1] - h1, dz = x[3 * i + 2] - h2;
        const REAL z = (dx * dx + dy * dy + dz * dz) * ka;
        const REAL g2 = gl * c2 / ERFCX(z);
        gx[3 * i] += g2 * dx; gx[3 * i + 1] += g2 * dy; gx[3 * i + 2] += g2 * dz;
    }
}

/* the adjoint of haz_fwd: gradients of g_lh * lh + sum_i g_la[i] la[i] added into gx, gs and the
 * shooter weights' gea, ged. work: haz_work(m) + 2 n entries. */
static void SFN(haz_bwd)(const SFN(SPrm) *q, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                         const REAL *ea, const REAL *ed, const REAL *aa, REAL g_lh, const REAL *g_la, REAL *gx,
                         REAL *gs, REAL *gea, REAL *ged, REAL *work) {
    if (g_lh != 0 && n > 0) {
        /* the HVU: one log-sum-exp over all attackers (its pair values in the tail of the work space) */
        REAL *l = work + SFN(haz_work)(m), *dl = l + n;
        if (q->ser_a)
            SFN(haz_hvu_bwd)(n, x, h, ea, q->lwa, q->kern_a, 1, g_lh, l, dl, gx, gea);
        else
            SFN(haz_hvu_bwd)(n, x, h, ea, q->lwa, q->kern_a, 0, g_lh, l, dl, gx, gea);
    }
    if (!g_la || m == 0) return;
    REAL *l = work, *dl = l + m * HT, *gf = dl + m * HT, *mx = gf + m * HT, *r = mx + HT, *xs = r + HT, *ys = xs + HT;
    REAL *zs = ys + HT, *gxs = zs + HT, *gys = gxs + HT, *gzs = gys + HT, *gi = gzs + HT, *lwd = gi + HT;
    for (int64_t k = 0; k < m; k++) lwd[k] = SFN(log_w)(ed[k], q->lwd);
    for (int64_t i0 = 0; i0 < n; i0 += HT) {
        const int64_t cnt = n - i0 < HT ? n - i0 : HT;
        int any = 0;
        for (int64_t i = 0; i < cnt; i++) {
            gi[i] = (q->mode == 3 && aa[i0 + i] == 0) ? (REAL)0 : g_la[i0 + i];
            any |= gi[i] != 0;
        }
        if (!any) continue;
        for (int64_t i = 0; i < cnt; i++) {
            xs[i] = x[3 * (i0 + i)]; ys[i] = x[3 * (i0 + i) + 1]; zs[i] = x[3 * (i0 + i) + 2];
            gxs[i] = gys[i] = gzs[i] = 0;
        }
        if (q->ser_d)
            SFN(haz_tile_bwd)(cnt, m, xs, ys, zs, s, lwd, ed, q->kern_d, 1, gi, l, dl, gf, mx, r, gxs, gys, gzs, gs, ged);
        else
            SFN(haz_tile_bwd)(cnt, m, xs, ys, zs, s, lwd, ed, q->kern_d, 0, gi, l, dl, gf, mx, r, gxs, gys, gzs, gs, ged);
        for (int64_t i = 0; i < cnt; i++) {
            gx[3 * (i0 + i)] += gxs[i]; gx[3 * (i0 + i) + 1] += gys[i]; gx[3 * (i0 + i) + 2] += gzs[i];
        }
    }
}

/* the tape entry of one state (t_k): x v qa F la aa | s w qd ld ad | q0 lq0 lh ah */
static inline int64_t SFN(tape_size)(int64_t n, int64_t m) { return 12 * n + 9 * m + 4; }

typedef struct {
    REAL *x, *v, *qa, *F, *la, *aa, *s, *w, *qd, *ld, *ad, *sc; /* sc: q0 lq0 lh ah */
} SFN(St);

static SFN(St) SFN(st_at)(REAL *e, int64_t n, int64_t m) {
    SFN(St) t = {e, e + 3 * n, e + 6 * n, e + 7 * n, e + 10 * n, e + 11 * n, e + 12 * n, e + 12 * n + 3 * m,
                 e + 12 * n + 6 * m, e + 12 * n + 7 * m, e + 12 * n + 8 * m, e + 12 * n + 9 * m};
    return t;
}

static int SFN(finite)(const REAL *v, int64_t count) { return FN(all_finite)(v, count); }

/* -inf from its bits (the kernel is compiled with -ffinite-math-only) */
static inline REAL SFN(neg_inf)(void) {
    const UINT bits = EXP_MASK | SIGN_BIT;
    REAL v;
    memcpy(&v, &bits, sizeof v);
    return v;
}

/* the weights of the mode rule (Simulator._weights) of a state */
static void SFN(weights)(int mode, int64_t n, int64_t m, const SFN(St) *t, REAL *ca, REAL *cd, REAL *ea, REAL *ed) {
    for (int64_t i = 0; i < n; i++) {
        ca[i] = mode == 1 ? (REAL)1 : mode == 2 ? t->qa[i] : t->aa[i];
        ea[i] = (mode == 1 || mode == 2) ? t->qa[i] : t->aa[i];
    }
    for (int64_t k = 0; k < m; k++) {
        cd[k] = mode == 1 ? (REAL)1 : mode == 2 ? t->qd[k] : t->ad[k];
        ed[k] = (mode == 1 || mode == 2) ? t->qd[k] : t->ad[k];
    }
}

typedef struct {
    const SFN(SPrm) *q;
    const int64_t *d;
    void *const *p;
    int64_t b0, b1;
    int status;
} SFN(SJob);

#define PTR(idx) ((REAL *)jb->p[idx])

static void SFN(fwd_job)(SFN(SJob) *jb) {
    const SFN(SPrm) *q = jb->q;
    const int64_t B = jb->d[D_B], n = jb->d[D_N], m = jb->d[D_M], steps = jb->d[D_STEPS], kind = jb->d[D_KIND];
    const int has_w = (int)jb->d[D_WSEQ], haz = (int)jb->d[D_HAZ], rec = (int)jb->d[D_REC];
    const int64_t every = jb->d[D_TAPE], T = SFN(tape_size)(n, m);
    const int mode = q->mode, masked = mode == 0 || mode == 3;
    const REAL dt = q->dt, hdt = q->hdt, hdt2 = q->hdt2, bd = q->damping, umax = q->u_max;
    const size_t nw = FN(work_size)(n, m);
    const size_t nbuf = nw + 2 * (size_t)T + 2 * (size_t)(n + m) + SFN(haz_work)(m) + (size_t)n + 3 * (size_t)n + 8;
    REAL *buf = (REAL *)malloc(sizeof(REAL) * nbuf);
    if (!buf) { jb->status = -1; return; }
    FN(Work) w = FN(work_at)(buf, n, m);
    REAL *cur = buf + nw, *nxt = cur + T, *ca = nxt + T, *cd = ca + n, *ea = cd + m, *ed = ea + n, *lrow = ed + m;
    REAL *vh = lrow + SFN(haz_work)(m) + n;
    const uint8_t *aa_in = (const uint8_t *)jb->p[I_AA], *ad_in = (const uint8_t *)jb->p[I_AD];
    const uint8_t *ah_in = (const uint8_t *)jb->p[I_AH];
    uint8_t *aa_out = (uint8_t *)jb->p[O_AA], *ad_out = (uint8_t *)jb->p[O_AD], *ah_out = (uint8_t *)jb->p[O_AH];
    const REAL *draws = (const REAL *)jb->p[I_DRAWS];
    const int64_t nd = 1 + n + m;
    for (int64_t b = jb->b0; b < jb->b1; b++) {
        SFN(St) c = SFN(st_at)(cur, n, m), x1 = SFN(st_at)(nxt, n, m);
        const REAL *h = PTR(I_H) + 3 * b;
        /* load the state at t_0 */
        memcpy(c.x, PTR(I_X) + 3 * n * b, sizeof(REAL) * 3 * n);
        memcpy(c.v, PTR(I_V) + 3 * n * b, sizeof(REAL) * 3 * n);
        memcpy(c.qa, PTR(I_QA) + n * b, sizeof(REAL) * n);
        memcpy(c.F, PTR(I_F) + 3 * n * b, sizeof(REAL) * 3 * n);
        memcpy(c.la, PTR(I_LA) + n * b, sizeof(REAL) * n);
        memcpy(c.s, PTR(I_S) + 3 * m * b, sizeof(REAL) * 3 * m);
        memcpy(c.w, PTR(I_W) + 3 * m * b, sizeof(REAL) * 3 * m);
        memcpy(c.qd, PTR(I_QD) + m * b, sizeof(REAL) * m);
        memcpy(c.ld, PTR(I_LD) + m * b, sizeof(REAL) * m);
        for (int64_t i = 0; i < n; i++) c.aa[i] = aa_in[n * b + i] ? (REAL)1 : (REAL)0;
        for (int64_t k = 0; k < m; k++) c.ad[k] = ad_in[m * b + k] ? (REAL)1 : (REAL)0;
        c.sc[0] = PTR(I_Q0)[b]; c.sc[1] = PTR(I_LQ0)[b]; c.sc[2] = PTR(I_LH)[b]; c.sc[3] = ah_in[b] ? (REAL)1 : (REAL)0;
        /* inputs checked once (the pair kernel's rule: a non-finite engagement gives NaN, never a crash);
         * q0 and lq0 may be 0 / -inf legitimately (P0), so they are not checked */
        int ok = SFN(finite)(c.x, 3 * n) & SFN(finite)(c.v, 3 * n) & SFN(finite)(c.qa, n) & SFN(finite)(c.F, 3 * n) &
                 SFN(finite)(c.s, 3 * m) & SFN(finite)(c.w, 3 * m) & SFN(finite)(c.qd, m) & SFN(finite)(h, 3);
        if (kind == 0) ok &= SFN(finite)(PTR(I_CTRL) + 3 * m * b, 3 * m);
        for (int64_t k = 0; kind != 0 && k < steps; k++) ok &= SFN(finite)(PTR(I_CTRL) + 3 * m * (B * k + b), 3 * m);
        for (int64_t k = 0; has_w && k < steps; k++) ok &= SFN(finite)(PTR(I_WSEQ) + 3 * m * (B * k + b), 3 * m);
        REAL *tape = every ? PTR(O_TAPE) + (size_t)b * (size_t)((steps + every - 1) / every + (steps % every == 0)) * T
                           : NULL;
        for (int64_t k = 0; k < steps; k++) {
            if (tape && k % every == 0) memcpy(tape + (k / every) * T, cur, sizeof(REAL) * T);
            if (!ok) { /* NaN from here on */
                FN(fill_nan)(nxt, T);
                for (int64_t i = 0; i < n; i++) x1.aa[i] = c.aa[i];
                for (int64_t j = 0; j < m; j++) x1.ad[j] = c.ad[j];
                x1.sc[3] = c.sc[3];
                if (haz) { FN(fill_nan)(PTR(O_ZH) + B * k + b, 1); FN(fill_nan)(PTR(O_ZA) + n * (B * k + b), n); }
                goto record;
            }
            SFN(weights)(mode, n, m, &c, ca, cd, ea, ed);
            if (haz) /* rates on the state at t_k, like the factors of this step */
                SFN(haz_fwd)(q, n, m, c.x, c.s, h, ea, ed, c.aa, PTR(O_ZH) + B * k + b, PTR(O_ZA) + n * (B * k + b), lrow);
            /* 1-2. attackers: half kick and drift with F_k */
            for (int64_t i = 0; i < n; i++) {
                REAL a[3];
                for (int e = 0; e < 3; e++) a[e] = c.F[3 * i + e] - bd * c.v[3 * i + e];
                const REAL sc = SFN(sat_scale)(a[0] * a[0] + a[1] * a[1] + a[2] * a[2], q->a_max, q->a_max2);
                for (int e = 0; e < 3; e++) {
                    vh[3 * i + e] = c.v[3 * i + e] + hdt * (a[e] * sc);
                    const REAL xn = c.x[3 * i + e] + dt * vh[3 * i + e];
                    x1.x[3 * i + e] = (masked && c.aa[i] == 0) ? c.x[3 * i + e] : xn;
                }
            }
            /* 3. defenders */
            for (int64_t j = 0; j < m; j++) {
                REAL sn[3], wn[3];
                if (kind == 2) {
                    const REAL *sp = PTR(I_CTRL) + 3 * m * (B * k + b) + 3 * j;
                    for (int e = 0; e < 3; e++) {
                        sn[e] = sp[e];
                        wn[e] = has_w ? PTR(I_WSEQ)[3 * m * (B * k + b) + 3 * j + e] : (sp[e] - c.s[3 * j + e]) / dt;
                    }
                } else {
                    const REAL *up = PTR(I_CTRL) + 3 * m * (kind == 0 ? b : B * k + b) + 3 * j;
                    REAL u[3];
                    for (int e = 0; e < 3; e++) {
                        u[e] = up[e] < -umax ? -umax : up[e] > umax ? umax : up[e];
                        wn[e] = c.w[3 * j + e] + dt * u[e];
                    }
                    if (q->has_vmax) {
                        const REAL sc = SFN(sat_scale)(wn[0] * wn[0] + wn[1] * wn[1] + wn[2] * wn[2], q->v_max, q->v_max2);
                        for (int e = 0; e < 3; e++) {
                            wn[e] = wn[e] * sc;
                            sn[e] = c.s[3 * j + e] + hdt * (c.w[3 * j + e] + wn[e]);
                        }
                    } else
                        for (int e = 0; e < 3; e++) sn[e] = c.s[3 * j + e] + dt * c.w[3 * j + e] + hdt2 * u[e];
                }
                for (int e = 0; e < 3; e++) {
                    x1.s[3 * j + e] = (masked && c.ad[j] == 0) ? c.s[3 * j + e] : sn[e];
                    x1.w[3 * j + e] = wn[e]; /* masked by the new alive flags below */
                }
            }
            /* 4. attrition (factors from the configuration at t_k) and removals */
            if (mode == 0) {
                const REAL *dr = draws + nd * (B * k + b);
                x1.sc[3] = (c.sc[3] != 0 && dr[0] < EXPL(c.sc[2])) ? (REAL)1 : (REAL)0;
                for (int64_t i = 0; i < n; i++) x1.aa[i] = (c.aa[i] != 0 && dr[1 + i] < EXPL(c.la[i])) ? (REAL)1 : (REAL)0;
                for (int64_t j = 0; j < m; j++)
                    x1.ad[j] = (c.ad[j] != 0 && dr[1 + n + j] < EXPL(c.ld[j])) ? (REAL)1 : (REAL)0;
                for (int64_t i = 0; i < n; i++) x1.qa[i] = x1.aa[i];
                for (int64_t j = 0; j < m; j++) x1.qd[j] = x1.ad[j];
                x1.sc[0] = x1.sc[3];
                /* log Q0: the HVU's conditional survival along the realised path (its factors whatever
                 * its own draw: it is static and shoots nobody), as in physics.advance */
                x1.sc[1] = c.sc[1] + c.sc[2];
            } else {
                for (int64_t i = 0; i < n; i++) x1.qa[i] = c.qa[i] * EXPL((mode == 3 && c.aa[i] == 0) ? (REAL)0 : c.la[i]);
                for (int64_t j = 0; j < m; j++) x1.qd[j] = c.qd[j] * EXPL((mode == 3 && c.ad[j] == 0) ? (REAL)0 : c.ld[j]);
                x1.sc[1] = c.sc[1] + c.sc[2];
                x1.sc[0] = c.sc[0] * EXPL(c.sc[2]);
                if (mode == 3) {
                    for (int64_t i = 0; i < n; i++) x1.aa[i] = (c.aa[i] != 0 && x1.qa[i] >= q->thr) ? (REAL)1 : (REAL)0;
                    for (int64_t j = 0; j < m; j++) x1.ad[j] = (c.ad[j] != 0 && x1.qd[j] >= q->thr) ? (REAL)1 : (REAL)0;
                    x1.sc[3] = x1.sc[0] >= q->thr ? (REAL)1 : (REAL)0;
                } else {
                    for (int64_t i = 0; i < n; i++) x1.aa[i] = c.aa[i];
                    for (int64_t j = 0; j < m; j++) x1.ad[j] = c.ad[j];
                    x1.sc[3] = c.sc[3];
                }
            }
            if (masked)
                for (int64_t j = 0; j < m; j++)
                    if (x1.ad[j] == 0) x1.w[3 * j] = x1.w[3 * j + 1] = x1.w[3 * j + 2] = 0;
            /* 5. E_{k+1} on the new configuration; second half kick */
            ok = SFN(finite)(x1.x, 3 * n) & SFN(finite)(x1.s, 3 * m) & SFN(finite)(vh, 3 * n) &
                 SFN(finite)(x1.qa, n) & SFN(finite)(x1.qd, m);
            if (!ok) {
                FN(fill_nan)(x1.x, 3 * n); FN(fill_nan)(x1.v, 3 * n); FN(fill_nan)(x1.qa, n); FN(fill_nan)(x1.F, 3 * n);
                FN(fill_nan)(x1.la, n); FN(fill_nan)(x1.s, 3 * m); FN(fill_nan)(x1.w, 3 * m); FN(fill_nan)(x1.qd, m);
                FN(fill_nan)(x1.ld, m); FN(fill_nan)(x1.sc, 3);
                goto record;
            }
            SFN(weights)(mode, n, m, &x1, ca, cd, ea, ed);
            FN(forward_one)(&q->pp, n, m, x1.x, x1.s, h, ca, cd, ea, ed, x1.F, x1.la, x1.ld, &x1.sc[2], &w);
            for (int64_t i = 0; i < n; i++) {
                REAL a[3];
                for (int e = 0; e < 3; e++) a[e] = x1.F[3 * i + e] - bd * vh[3 * i + e];
                const REAL sc = SFN(sat_scale)(a[0] * a[0] + a[1] * a[1] + a[2] * a[2], q->a_max, q->a_max2);
                for (int e = 0; e < 3; e++) {
                    const REAL vn = vh[3 * i + e] + hdt * (a[e] * sc);
                    x1.v[3 * i + e] = (masked && x1.aa[i] == 0) ? (REAL)0 : vn;
                }
            }
        record:
            /* the histories of t_{k+1} */
            PTR(O_HQ0)[B * k + b] = x1.sc[0];
            PTR(O_HLQ0)[B * k + b] = x1.sc[1];
            memcpy(PTR(O_HQA) + n * (B * k + b), x1.qa, sizeof(REAL) * n);
            memcpy(PTR(O_HQD) + m * (B * k + b), x1.qd, sizeof(REAL) * m);
            if (rec) {
                memcpy(PTR(O_RX) + 3 * n * (B * k + b), x1.x, sizeof(REAL) * 3 * n);
                memcpy(PTR(O_RS) + 3 * m * (B * k + b), x1.s, sizeof(REAL) * 3 * m);
            }
            REAL *tmp = cur; cur = nxt; nxt = tmp;
            c = SFN(st_at)(cur, n, m); x1 = SFN(st_at)(nxt, n, m);
        }
        if (tape && steps % every == 0) memcpy(tape + (steps / every) * T, cur, sizeof(REAL) * T);
        /* the state at t_n */
        memcpy(PTR(O_X) + 3 * n * b, c.x, sizeof(REAL) * 3 * n);
        memcpy(PTR(O_V) + 3 * n * b, c.v, sizeof(REAL) * 3 * n);
        memcpy(PTR(O_QA) + n * b, c.qa, sizeof(REAL) * n);
        memcpy(PTR(O_F) + 3 * n * b, c.F, sizeof(REAL) * 3 * n);
        memcpy(PTR(O_LA) + n * b, c.la, sizeof(REAL) * n);
        memcpy(PTR(O_S) + 3 * m * b, c.s, sizeof(REAL) * 3 * m);
        memcpy(PTR(O_W) + 3 * m * b, c.w, sizeof(REAL) * 3 * m);
        memcpy(PTR(O_QD) + m * b, c.qd, sizeof(REAL) * m);
        memcpy(PTR(O_LD) + m * b, c.ld, sizeof(REAL) * m);
        for (int64_t i = 0; i < n; i++) aa_out[n * b + i] = c.aa[i] != 0;
        for (int64_t j = 0; j < m; j++) ad_out[m * b + j] = c.ad[j] != 0;
        PTR(O_Q0)[b] = c.sc[0]; PTR(O_LQ0)[b] = c.sc[1]; PTR(O_LH)[b] = c.sc[2]; ah_out[b] = c.sc[3] != 0;
    }
    free(buf);
}

#define GP(idx) ((const REAL *)jb->p[idx])
/* g[i] of an optional gradient (NULL: zero) */
#define GOPT(ptr, i) ((ptr) ? (ptr)[i] : (REAL)0)

static void SFN(bwd_job)(SFN(SJob) *jb) {
    const SFN(SPrm) *q = jb->q;
    const int64_t B = jb->d[D_B], n = jb->d[D_N], m = jb->d[D_M], steps = jb->d[D_STEPS], kind = jb->d[D_KIND];
    const int has_w = (int)jb->d[D_WSEQ], haz = (int)jb->d[D_HAZ], rec = (int)jb->d[D_REC];
    const int64_t T = SFN(tape_size)(n, m);
    const int mode = q->mode, masked = mode == 0 || mode == 3, diffq = mode != 0;
    const REAL dt = q->dt, hdt = q->hdt, hdt2 = q->hdt2, bd = q->damping, umax = q->u_max;
    const size_t nw = FN(work_size)(n, m);
    /* adjoints of the state (gx gv gqa gs gw gqd) and of E (gF gla gld), the pair backward's outputs
     * (px ps ph pca pcd pea ped), the weights (ca cd ea ed), v_half and its adjoint, the hazard rows */
    const size_t nbuf = nw + (size_t)(6 * n + n + 6 * m + m) + (size_t)(3 * n + n + m) +
                        (size_t)(3 * n + 3 * m + 3 + n + m + n + m) + (size_t)(2 * n + 2 * m) + (size_t)(6 * n) +
                        SFN(haz_work)(m) + (size_t)(2 * n) + 16;
    REAL *buf = (REAL *)malloc(sizeof(REAL) * nbuf);
    if (!buf) { jb->status = -1; return; }
    FN(Work) w = FN(work_at)(buf, n, m);
    REAL *gx = buf + nw, *gv = gx + 3 * n, *gqa = gv + 3 * n, *gs = gqa + n, *gw = gs + 3 * m, *gqd = gw + 3 * m;
    REAL *gF = gqd + m, *gla = gF + 3 * n, *gld = gla + n;
    REAL *px = gld + m, *ps = px + 3 * n, *ph = ps + 3 * m, *pca = ph + 3, *pcd = pca + n, *pea = pcd + m, *ped = pea + n;
    REAL *ca = ped + m, *cd = ca + n, *ea = cd + m, *ed = ea + n, *vh = ed + m, *gvh = vh + 3 * n, *hrow = gvh + 3 * n;
    const REAL *tape_all = GP(B_TAPE);
    for (int64_t b = jb->b0; b < jb->b1; b++) {
        const REAL *h = GP(B_H) + 3 * b;
        const REAL *tape = tape_all + (size_t)b * (size_t)(steps + 1) * T;
#define LOADG(dst, src, cnt)                                                                                  \
    do {                                                                                                      \
        if (GP(src)) memcpy(dst, GP(src) + (cnt) * b, sizeof(REAL) * (cnt)); else memset(dst, 0, sizeof(REAL) * (cnt)); \
    } while (0)
        LOADG(gx, G_X, 3 * n); LOADG(gv, G_V, 3 * n); LOADG(gqa, G_QA, n); LOADG(gs, G_S, 3 * m);
        LOADG(gw, G_W, 3 * m); LOADG(gqd, G_QD, m); LOADG(gF, G_F, 3 * n); LOADG(gla, G_LA, n); LOADG(gld, G_LD, m);
#undef LOADG
        REAL gq0 = GOPT(GP(G_Q0), b), glq0 = GOPT(GP(G_LQ0), b), glh = GOPT(GP(G_LH), b);
        REAL *gu = kind == 0 ? (REAL *)jb->p[R_CTRL] + 3 * m * b : NULL; /* held u: summed over the steps */
        if (gu) memset(gu, 0, sizeof(REAL) * 3 * m);
        for (int64_t k = steps - 1; k >= 0; k--) {
            SFN(St) c = SFN(st_at)((REAL *)tape + k * T, n, m), x1 = SFN(st_at)((REAL *)tape + (k + 1) * T, n, m);
            const int64_t hk = B * k + b; /* the histories' row of t_{k+1} */
            /* (a) the histories of t_{k+1} */
            gq0 += GOPT(GP(G_HQ0), hk);
            glq0 += GOPT(GP(G_HLQ0), hk);
            if (GP(G_HQA)) for (int64_t i = 0; i < n; i++) gqa[i] += GP(G_HQA)[n * hk + i];
            if (GP(G_HQD)) for (int64_t j = 0; j < m; j++) gqd[j] += GP(G_HQD)[m * hk + j];
            if (rec && GP(G_RX)) for (int64_t i = 0; i < 3 * n; i++) gx[i] += GP(G_RX)[3 * n * hk + i];
            if (rec && GP(G_RS)) for (int64_t j = 0; j < 3 * m; j++) gs[j] += GP(G_RS)[3 * m * hk + j];
            /* (b) v_half again */
            for (int64_t i = 0; i < n; i++) {
                REAL a[3];
                for (int e = 0; e < 3; e++) a[e] = c.F[3 * i + e] - bd * c.v[3 * i + e];
                const REAL sc = SFN(sat_scale)(a[0] * a[0] + a[1] * a[1] + a[2] * a[2], q->a_max, q->a_max2);
                for (int e = 0; e < 3; e++) vh[3 * i + e] = c.v[3 * i + e] + hdt * (a[e] * sc);
            }
            /* (c) second half kick: v' = v_half + dt/2 sat(F' - b v_half) (0 where not alive at t_{k+1}) */
            for (int64_t i = 0; i < n; i++) {
                const int live = !(masked && x1.aa[i] == 0);
                REAL a[3], g[3];
                for (int e = 0; e < 3; e++) {
                    a[e] = x1.F[3 * i + e] - bd * vh[3 * i + e];
                    g[e] = live ? hdt * gv[3 * i + e] : (REAL)0;
                }
                SFN(sat_vjp)(a, q->a_max, q->a_max2, g);
                for (int e = 0; e < 3; e++) {
                    gvh[3 * i + e] = (live ? gv[3 * i + e] : (REAL)0) - bd * g[e];
                    gF[3 * i + e] += g[e];
                }
            }
            /* (d) w' masked by the new flags */
            if (masked)
                for (int64_t j = 0; j < m; j++)
                    if (x1.ad[j] == 0) gw[3 * j] = gw[3 * j + 1] = gw[3 * j + 2] = 0;
            /* (e) E_{k+1} = the pair evaluation of the configuration at t_{k+1} */
            SFN(weights)(mode, n, m, &x1, ca, cd, ea, ed);
            FN(backward_one)(&q->pp, n, m, x1.x, x1.s, h, ca, cd, ea, ed, gF, gla, gld, glh, px, ps, ph, pca, pcd, pea,
                             ped, &w);
            for (int64_t i = 0; i < 3 * n; i++) gx[i] += px[i];
            for (int64_t j = 0; j < 3 * m; j++) gs[j] += ps[j];
            if (mode == 1) {
                for (int64_t i = 0; i < n; i++) gqa[i] += pea[i];
                for (int64_t j = 0; j < m; j++) gqd[j] += ped[j];
            } else if (mode == 2) {
                for (int64_t i = 0; i < n; i++) gqa[i] += pca[i] + pea[i];
                for (int64_t j = 0; j < m; j++) gqd[j] += pcd[j] + ped[j];
            }
            /* (f) attrition: Q' = Q exp(L) (P3: L = 0 where dropped at t_k), log Q0' = log Q0 + lh */
            if (diffq) {
                for (int64_t i = 0; i < n; i++) {
                    const int frozen = mode == 3 && c.aa[i] == 0;
                    const REAL g = gqa[i];
                    gla[i] = frozen ? (REAL)0 : g * x1.qa[i];
                    gqa[i] = g * EXPL(frozen ? (REAL)0 : c.la[i]);
                }
                for (int64_t j = 0; j < m; j++) {
                    const int frozen = mode == 3 && c.ad[j] == 0;
                    const REAL g = gqd[j];
                    gld[j] = frozen ? (REAL)0 : g * x1.qd[j];
                    gqd[j] = g * EXPL(frozen ? (REAL)0 : c.ld[j]);
                }
                glh = gq0 * x1.sc[0] + glq0;
                gq0 = gq0 * EXPL(c.sc[2]);
            } else {
                for (int64_t i = 0; i < n; i++) gla[i] = gqa[i] = 0;
                for (int64_t j = 0; j < m; j++) gld[j] = gqd[j] = 0;
                glh = glq0; /* log Q0' = log Q0 + lh (the flag q0 carries no gradient) */
                gq0 = 0;
            }
            /* (g) drift and first half kick: x' = x + dt v_half (alive), v_half = v + dt/2 sat(F - b v) */
            for (int64_t i = 0; i < n; i++) {
                const int live = !(masked && c.aa[i] == 0);
                REAL a[3], g[3];
                for (int e = 0; e < 3; e++) {
                    a[e] = c.F[3 * i + e] - bd * c.v[3 * i + e];
                    const REAL gh_ = gvh[3 * i + e] + (live ? dt * gx[3 * i + e] : (REAL)0);
                    gvh[3 * i + e] = gh_;
                    g[e] = hdt * gh_;
                }
                SFN(sat_vjp)(a, q->a_max, q->a_max2, g);
                for (int e = 0; e < 3; e++) {
                    gv[3 * i + e] = gvh[3 * i + e] - bd * g[e];
                    gF[3 * i + e] = g[e]; /* the adjoint of F_k from here on */
                }
            }
            /* defenders */
            for (int64_t j = 0; j < m; j++) {
                const int live = !(masked && c.ad[j] == 0);
                REAL *gsj = gs + 3 * j, *gwj = gw + 3 * j;
                if (kind == 2) {
                    REAL *rc = (REAL *)jb->p[R_CTRL] + 3 * m * (B * k + b) + 3 * j;
                    for (int e = 0; e < 3; e++) {
                        rc[e] = live ? gsj[e] : (REAL)0;
                        if (!live) continue;
                        gsj[e] = 0;
                    }
                    if (has_w) {
                        REAL *rw = (REAL *)jb->p[R_WSEQ] + 3 * m * (B * k + b) + 3 * j;
                        for (int e = 0; e < 3; e++) rw[e] = gwj[e];
                    } else
                        for (int e = 0; e < 3; e++) {
                            rc[e] += gwj[e] / dt;
                            gsj[e] -= gwj[e] / dt;
                        }
                    for (int e = 0; e < 3; e++) gwj[e] = 0; /* w_k enters nothing of a prescribed step */
                    continue;
                }
                const REAL *up = GP(B_CTRL) + 3 * m * (kind == 0 ? b : B * k + b) + 3 * j;
                REAL guc[3] = {0, 0, 0};
                if (!live) { /* s' = s; w' = 0 (the flags at t_{k+1} are a subset of those at t_k) */
                    for (int e = 0; e < 3; e++) gwj[e] = 0;
                } else if (q->has_vmax) {
                    REAL wr[3], g[3];
                    for (int e = 0; e < 3; e++) {
                        const REAL u = up[e] < -umax ? -umax : up[e] > umax ? umax : up[e];
                        wr[e] = c.w[3 * j + e] + dt * u;
                        g[e] = hdt * gsj[e] + gwj[e];
                    }
                    SFN(sat_vjp)(wr, q->v_max, q->v_max2, g);
                    for (int e = 0; e < 3; e++) {
                        gwj[e] = hdt * gsj[e] + g[e];
                        guc[e] = dt * g[e];
                    }
                } else
                    for (int e = 0; e < 3; e++) {
                        guc[e] = hdt2 * gsj[e] + dt * gwj[e];
                        gwj[e] = dt * gsj[e] + gwj[e];
                    }
                for (int e = 0; e < 3; e++) {
                    const REAL g = (up[e] >= -umax && up[e] <= umax) ? guc[e] : (REAL)0;
                    if (kind == 0) gu[3 * j + e] += g;
                    else ((REAL *)jb->p[R_CTRL])[3 * m * (B * k + b) + 3 * j + e] = g;
                }
            }
            /* (h) the hazards of the configuration at t_k */
            if (haz && (GP(G_ZH) || GP(G_ZA))) {
                const REAL gzh = GOPT(GP(G_ZH), B * k + b);
                const REAL *gza = GP(G_ZA) ? GP(G_ZA) + n * (B * k + b) : NULL;
                SFN(weights)(mode, n, m, &c, ca, cd, ea, ed);
                for (int64_t i = 0; i < n; i++) pea[i] = 0;
                for (int64_t j = 0; j < m; j++) ped[j] = 0;
                SFN(haz_bwd)(q, n, m, c.x, c.s, h, ea, ed, c.aa, gzh, gza, gx, gs, pea, ped, hrow);
                if (mode == 1 || mode == 2) {
                    for (int64_t i = 0; i < n; i++) gqa[i] += pea[i];
                    for (int64_t j = 0; j < m; j++) gqd[j] += ped[j];
                }
            }
        }
        memcpy((REAL *)jb->p[R_X] + 3 * n * b, gx, sizeof(REAL) * 3 * n);
        memcpy((REAL *)jb->p[R_V] + 3 * n * b, gv, sizeof(REAL) * 3 * n);
        memcpy((REAL *)jb->p[R_QA] + n * b, gqa, sizeof(REAL) * n);
        memcpy((REAL *)jb->p[R_S] + 3 * m * b, gs, sizeof(REAL) * 3 * m);
        memcpy((REAL *)jb->p[R_W] + 3 * m * b, gw, sizeof(REAL) * 3 * m);
        memcpy((REAL *)jb->p[R_QD] + m * b, gqd, sizeof(REAL) * m);
        memcpy((REAL *)jb->p[R_F] + 3 * n * b, gF, sizeof(REAL) * 3 * n);
        memcpy((REAL *)jb->p[R_LA] + n * b, gla, sizeof(REAL) * n);
        memcpy((REAL *)jb->p[R_LD] + m * b, gld, sizeof(REAL) * m);
        ((REAL *)jb->p[R_Q0])[b] = gq0;
        ((REAL *)jb->p[R_LQ0])[b] = glq0;
        ((REAL *)jb->p[R_LH])[b] = glh;
    }
    free(buf);
}

#undef PTR
#undef GP
#undef GOPT

static int SFN(fwd_entry)(void *arg) {
    SFN(fwd_job)((SFN(SJob) *)arg);
    return ((SFN(SJob) *)arg)->status;
}

static int SFN(bwd_entry)(void *arg) {
    SFN(bwd_job)((SFN(SJob) *)arg);
    return ((SFN(SJob) *)arg)->status;
}

static int SFN(srun)(const SFN(SPrm) *q, const int64_t *d, void *const *p, int backward) {
    const int64_t batch = d[D_B];
    const int nthreads = thread_count((int)d[D_THREADS], batch);
    SFN(SJob) jobs[64];
    for (int t = 0; t < nthreads; t++) {
        SFN(SJob) jb = {q, d, p, batch * t / nthreads, batch * (t + 1) / nthreads, 0};
        jobs[t] = jb;
    }
    return run_parallel(jobs, sizeof jobs[0], nthreads, backward ? SFN(bwd_entry) : SFN(fwd_entry));
}

int SFN(steps_forward)(const double *prm, const int64_t *dims, void *const *ptrs) {
    SFN(SPrm) q = SFN(load_sprm)(prm);
    return SFN(srun)(&q, dims, ptrs, 0);
}

int SFN(steps_backward)(const double *prm, const int64_t *dims, void *const *ptrs) {
    SFN(SPrm) q = SFN(load_sprm)(prm);
    return SFN(srun)(&q, dims, ptrs, 1);
}

/* the hazards of one configuration per engagement (tests and the per-call path): lh (B,), la (B, N) */
int SFN(hazards)(const double *prm, int64_t batch, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                 const REAL *ea, const REAL *ed, const REAL *aa, REAL *lh, REAL *la) {
    SFN(SPrm) q = SFN(load_sprm)(prm);
    REAL *row = (REAL *)malloc(sizeof(REAL) * (SFN(haz_work)(m) + (size_t)n + 1));
    if (!row) return -1;
    for (int64_t b = 0; b < batch; b++)
        SFN(haz_fwd)(&q, n, m, x + 3 * n * b, s + 3 * m * b, h + 3 * b, ea + n * b, ed + m * b, aa + n * b, lh + b,
                     la + n * b, row);
    free(row);
    return 0;
}

#undef SFN
#undef LOG_ZERO_R
