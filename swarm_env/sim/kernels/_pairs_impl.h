/* The fused all-pairs kernel for one floating type; included by _pairs.c once per type with
 * REAL (float | double), UINT (the unsigned integer of its size), SUF (the functions' suffix), the
 * bit masks EXP_MASK and QUIET_BIT, and the functions SQRT, ERFC, ERFC_EXP (erfc(z), and exp(-z^2)
 * through a pointer), LOG1P defined. The
 * formulas are those of swarm_env/physics.py (_pair_forward and _PairKernel), which documents the
 * model; here every pair (i, j) is visited once, in registers, with the differences x_i - y_j
 * formed directly (no Gram form, so no cancellation in r^2).
 *
 * Per engagement, with the others y = [attackers, defenders, HVU]:
 *   F_i       = sum_j a_j p(r_ij) (x_i - y_j) - K_leader (x_i - h) / |x_i - h|
 *   log_att_i = sum_k log1p(-lambda_d dt e_def_k Phi(r_ik^2 / sigma_d))
 *   log_def_k = sum_i log1p(-lambda_a dt e_att_i Phi(r_ik^2 / sigma_a)),  log_hvu likewise
 * with a_j = -alpha_I c_att_j (attackers), -alpha_d c_def_k (defenders), p = 1/r^2 - r0/r^3 below
 * the block's cut-off (d1 or s0, r0 = d0 or s0) and 0 beyond, r clamped at r_min, and
 * Phi(r^2 / sigma) = erfc(min(r^2 kernel, cap)).
 *
 * Layout of the others (structure of arrays, one engagement at a time): the N attackers padded to
 * a multiple of LANES, then the M defenders padded likewise. Padding entries sit far away with zero
 * weights, so every pair loop runs in whole vectors and they add nothing. The HVU (leader pull and
 * the attackers' fire on it) is one loop over the attackers, vectorised over them.
 *
 * Most rows never reach a defender: before contact and after the swarm has passed, attacker i is
 * beyond the repulsion's cut-off and beyond the cap of both damage kernels (Phi = erfc(cap),
 * Phi' = 0) for every defender. Each row therefore first finds its smallest r^2 to the defenders (a
 * cheap pass); a far row's defender terms are then the same for every pair: no repulsion, a damage
 * factor log1p(w erfc(cap)) per pair and no position gradient, summed in closed form per
 * engagement (what the pair loop computes there, up to the order of the float additions). */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define FN(name) CAT(name, SUF)
#define LANES 8
#define PAD(k) (((k) + LANES - 1) / LANES * LANES)
#define FAR ((REAL)1e6)
#define SQRT_PI_2 1.1283791670955126

typedef struct {
    REAL alpha_i, d0, d1_sq, alpha_d, s0, s0_sq, k_leader, r_min_sq, la_dt, ld_dt, kern_a, kern_d, cap;
    int series; /* log1p(t) by t (1 - t/2 + t^2/3 - t^3/4): float32 with lambda dt <= 0.01 */
} FN(Prm);

static FN(Prm) FN(load_prm)(const double *v) {
    FN(Prm) q;
    q.alpha_i = (REAL)v[0]; q.d0 = (REAL)v[1]; q.d1_sq = (REAL)v[2]; q.alpha_d = (REAL)v[3];
    q.s0 = (REAL)v[4]; q.s0_sq = (REAL)v[5]; q.k_leader = (REAL)v[6]; q.r_min_sq = (REAL)v[7];
    q.la_dt = (REAL)v[8]; q.ld_dt = (REAL)v[9]; q.kern_a = (REAL)v[10]; q.kern_d = (REAL)v[11];
    q.cap = (REAL)v[12]; q.series = v[13] != 0.0;
    return q;
}

#define LOG1P_SERIES(t) ((t) * ((REAL)1 + (t) * ((REAL)-0.5 + (t) * ((REAL)(1.0 / 3.0) - (REAL)0.25 * (t)))))

/* Work space of one engagement. na = PAD(N) attackers then nd = PAD(M) defenders: positions yx,
 * yy, yz and force weights aw (na + nd each), the defenders' shooter terms wd (nd); per attacker
 * (na each) the HVU terms hx, hy, hz, hw; acc: the forward's damage terms and column sums, the
 * backward's gradient accumulators. */
typedef struct {
    int64_t na, nd;
    REAL *yx, *yy, *yz, *aw, *wd, *hx, *hy, *hz, *hw, *acc;
} FN(Work);

static size_t FN(work_size)(int64_t n, int64_t m) {
    const int64_t na = PAD(n), nd = PAD(m), kk = na + nd;
    /* fields, then acc at its larger (backward) use: gy (3 kk), ga (kk), gwd, gl (nd each), gF (3 na) */
    return (size_t)(4 * kk + nd + 4 * na + 4 * kk + 2 * nd + 3 * na + LANES);
}

static FN(Work) FN(work_at)(REAL *buf, int64_t n, int64_t m) {
    const int64_t na = PAD(n), nd = PAD(m), kk = na + nd;
    REAL *h = buf + 4 * kk + nd;
    FN(Work) w = {na, nd, buf, buf + kk, buf + 2 * kk, buf + 3 * kk, buf + 4 * kk, h, h + na, h + 2 * na, h + 3 * na,
                  h + 4 * na};
    return w;
}

static void FN(gather)(const FN(Prm) *q, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                       const REAL *ca, const REAL *cd, const REAL *ed, FN(Work) *w) {
    const int64_t na = w->na, nd = w->nd;
    for (int64_t j = 0; j < na; j++) {
        const int real = j < n;
        w->yx[j] = real ? x[3 * j] : FAR; w->yy[j] = real ? x[3 * j + 1] : FAR; w->yz[j] = real ? x[3 * j + 2] : FAR;
        w->aw[j] = real ? -q->alpha_i * ca[j] : (REAL)0;
    }
    for (int64_t k = 0; k < nd; k++) {
        const int real = k < m;
        w->yx[na + k] = real ? s[3 * k] : FAR; w->yy[na + k] = real ? s[3 * k + 1] : FAR;
        w->yz[na + k] = real ? s[3 * k + 2] : FAR;
        w->aw[na + k] = real ? -q->alpha_d * cd[k] : (REAL)0;
        w->wd[k] = real ? -q->ld_dt * ed[k] : (REAL)0;
    }
    (void)h;
}

/* the smallest squared distance from attacker i to a defender */
static inline REAL FN(row_r2)(int64_t nd, REAL xi, REAL yi, REAL zi, const REAL *restrict sx, const REAL *restrict sy,
                              const REAL *restrict sz) {
    REAL lo = FAR * FAR;
    for (int64_t k = 0; k < nd; k++) {
        const REAL dx = xi - sx[k], dy = yi - sy[k], dz = zi - sz[k];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        lo = r2 < lo ? r2 : lo;
    }
    return lo;
}

/* r^2 beyond which a pair has no repulsion (r >= s0) and both damage kernels are capped
 * (r^2 kernel >= cap), with a relative margin against rounding at the boundary */
static inline REAL FN(far_sq)(const FN(Prm) *q) {
    const REAL cap2 = q->cap / (q->kern_d < q->kern_a ? q->kern_d : q->kern_a);
    return (cap2 > q->s0_sq ? cap2 : q->s0_sq) * (REAL)1.0001;
}

static inline REAL FN(log1p_)(REAL t, int series) { return series ? LOG1P_SERIES(t) : LOG1P(t); }

/* the pair weight of one repulsive/cohesive pair: a p(r) with p = v^2 (1 - r0 v), v = 1/r (r clamped
 * at r_min), 0 at and beyond the cut-off; and (pp) dp/dr^2 = -v^4 (1 - 1.5 r0 v), 0 beyond the
 * cut-off and where r was clamped */
static inline REAL FN(pair_p)(REAL r2, REAL rmin2, REAL cut_sq, REAL r0, REAL *pp) {
    const REAL v = (REAL)1 / SQRT(r2 < rmin2 ? rmin2 : r2), v2 = v * v;
    const int in = r2 < cut_sq;
    *pp = (in && r2 > rmin2) ? -v2 * v2 * ((REAL)1 - (REAL)1.5 * r0 * v) : (REAL)0;
    return in ? v2 * ((REAL)1 - r0 * v) : (REAL)0;
}

/* ---- forward -------------------------------------------------------------------------------- */
/* attacker i against the attackers: the cohesion. j = i has x_i - y_j = 0 exactly, so it adds 0. */
static inline void FN(att_fwd)(int64_t na, REAL xi, REAL yi, REAL zi, const REAL *restrict yx,
                               const REAL *restrict yy, const REAL *restrict yz, const REAL *restrict aw, REAL rmin2,
                               REAL d1_sq, REAL d0, REAL *f) {
    REAL fx = 0, fy = 0, fz = 0;
    for (int64_t j = 0; j < na; j++) {
        const REAL dx = xi - yx[j], dy = yi - yy[j], dz = zi - yz[j];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        REAL pp;
        const REAL c = aw[j] * FN(pair_p)(r2, rmin2, d1_sq, d0, &pp);
        fx += c * dx; fy += c * dy; fz += c * dz;
    }
    f[0] += fx; f[1] += fy; f[2] += fz;
}

/* attacker i against the defenders: the repulsion into f; the damage terms t of both kernels, the
 * defenders' fire on i (t_d, summed into la) and i's fire on each defender (t_a, into ld[k]).
 * ``series`` is a constant at each call, so the compiler makes one loop per variant. */
static inline void FN(def_fwd)(int64_t nd, REAL xi, REAL yi, REAL zi, const REAL *restrict sx,
                               const REAL *restrict sy, const REAL *restrict sz, const REAL *restrict as,
                               const REAL *restrict wd, REAL *restrict td,
                               REAL *restrict ta, REAL *restrict ld, REAL rmin2, REAL s0_sq, REAL s0, REAL kd, REAL ka,
                               REAL cap, REAL wa, int series, REAL *f, REAL *la_) {
    REAL fx = 0, fy = 0, fz = 0, la = 0;
    for (int64_t k = 0; k < nd; k++) {
        const REAL dx = xi - sx[k], dy = yi - sy[k], dz = zi - sz[k];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        REAL pp;
        const REAL c = as[k] * FN(pair_p)(r2, rmin2, s0_sq, s0, &pp);
        fx += c * dx; fy += c * dy; fz += c * dz;
        const REAL zd = r2 * kd < cap ? r2 * kd : cap, za = r2 * ka < cap ? r2 * ka : cap;
        const REAL t_d = wd[k] * ERFC(zd), t_a = wa * ERFC(za);
        if (series) {
            la += LOG1P_SERIES(t_d);
            ld[k] += LOG1P_SERIES(t_a);
        } else {
            td[k] = t_d;
            ta[k] = t_a;
        }
    }
    f[0] += fx; f[1] += fy; f[2] += fz;
    if (!series) /* log1p is a library call: in a loop of its own, so that the one above vectorises */
        for (int64_t k = 0; k < nd; k++) { la += LOG1P(td[k]); ld[k] += LOG1P(ta[k]); }
    *la_ = la;
}

/* the HVU, for every attacker at once (vectorised over them): the leader pull (p = 1/r, a = -K,
 * no cut-off) into hx, hy, hz, and the sum of the attackers' log-factors on it (returned) */
static inline REAL FN(hvu_fwd)(int64_t n, const REAL *restrict yx, const REAL *restrict yy, const REAL *restrict yz,
                               const REAL *restrict ea, const REAL *h, REAL *restrict hx, REAL *restrict hy,
                               REAL *restrict hz, REAL rmin2, REAL kl, REAL ka, REAL cap, REAL la_dt, int series) {
    const REAL h0 = h[0], h1 = h[1], h2 = h[2];
    REAL lh = 0;
    for (int64_t i = 0; i < n; i++) {
        const REAL dx = yx[i] - h0, dy = yy[i] - h1, dz = yz[i] - h2;
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        const REAL c = -kl / SQRT(r2 < rmin2 ? rmin2 : r2);
        hx[i] = c * dx; hy[i] = c * dy; hz[i] = c * dz;
        const REAL za = r2 * ka < cap ? r2 * ka : cap;
        const REAL t = -la_dt * ea[i] * ERFC(za);
        lh += series ? LOG1P_SERIES(t) : LOG1P(t);
    }
    return lh;
}

static void FN(forward_one)(const FN(Prm) *q, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                            const REAL *ca, const REAL *cd, const REAL *ea, const REAL *ed, REAL *force,
                            REAL *log_att, REAL *log_def, REAL *log_hvu, FN(Work) *w) {
    FN(gather)(q, n, m, x, s, h, ca, cd, ed, w);
    const int64_t na = w->na, nd = w->nd;
    const REAL *sx = w->yx + na, *sy = w->yy + na, *sz = w->yz + na, *as = w->aw + na;
    REAL *restrict ld = w->acc, *restrict td = ld + nd, *restrict ta = td + nd;
    const REAL rmin2 = q->r_min_sq, kd = q->kern_d, ka = q->kern_a, cap = q->cap, ecap = ERFC(q->cap);
    const REAL far2 = FN(far_sq)(q);
    for (int64_t k = 0; k < nd; k++) ld[k] = 0;
    if (q->series)
        *log_hvu = FN(hvu_fwd)(n, w->yx, w->yy, w->yz, ea, h, w->hx, w->hy, w->hz, rmin2, q->k_leader, ka, cap, q->la_dt, 1);
    else
        *log_hvu = FN(hvu_fwd)(n, w->yx, w->yy, w->yz, ea, h, w->hx, w->hy, w->hz, rmin2, q->k_leader, ka, cap, q->la_dt, 0);
    /* a far row's damage: la = sum_k log1p(wd_k ecap) (the same for every far row), and each
     * defender's log1p(wa_i ecap) summed over the far rows into ld_far */
    REAL la_far = 0, ld_far = 0;
    for (int64_t k = 0; k < m; k++) la_far += FN(log1p_)(w->wd[k] * ecap, q->series);
    for (int64_t i = 0; i < n; i++) {
        const REAL xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];
        REAL f[3] = {w->hx[i], w->hy[i], w->hz[i]};
        FN(att_fwd)(na, xi, yi, zi, w->yx, w->yy, w->yz, w->aw, rmin2, q->d1_sq, q->d0, f);
        const REAL wa = -q->la_dt * ea[i];
        REAL la = 0;
        if (FN(row_r2)(nd, xi, yi, zi, sx, sy, sz) >= far2) {
            la = la_far;
            ld_far += FN(log1p_)(wa * ecap, q->series);
        } else if (q->series)
            FN(def_fwd)(nd, xi, yi, zi, sx, sy, sz, as, w->wd, td, ta, ld, rmin2, q->s0_sq, q->s0, kd, ka, cap, wa, 1, f,
                        &la);
        else
            FN(def_fwd)(nd, xi, yi, zi, sx, sy, sz, as, w->wd, td, ta, ld, rmin2, q->s0_sq, q->s0, kd, ka, cap, wa, 0, f,
                        &la);
        force[3 * i] = f[0]; force[3 * i + 1] = f[1]; force[3 * i + 2] = f[2];
        log_att[i] = la;
    }
    for (int64_t k = 0; k < m; k++) log_def[k] = ld[k] + ld_far;
}

/* ---- backward ------------------------------------------------------------------------------- *
 * Per pair, with d = x_i - y_j, gd = gF_i . d, p' = dp/dr^2 (0 beyond the cut-off and where r was
 * clamped), G = dL/dr^2 of the pair (force and damage terms):
 *   dL/da_j += p gd;   dL/dd = a_j p gF_i + 2 G d, added to x_i and subtracted from y_j;
 *   force:  G = a_j p' gd, p' = -v^4 (1 - 1.5 r0 v) (p = v^2 - r0 v^3) or -v^3 / 2 (p = v);
 *   damage: t = w Phi(z), L = gL log1p(t): dL/dw = gL Phi / (1 + t),
 *           G += gL / (1 + t) w Phi'(z) kernel with Phi'(z) = -2/sqrt(pi) exp(-z^2) (0 where capped).
 * The attackers' diagonal j = i is never visited (its d is 0, but a_j p gF_i would not cancel
 * exactly in the sums). */

/* the attacker pairs (i, j > i) once each: j's pull on i (a_j p d) and i's on j (-a_i p d) share
 * r, p and p'. With u = a_j gF_i - a_i gF_j the pair's part of L is p u . d, so
 *   dL/dd = p u + 2 p' (u . d) d (added to x_i, subtracted from x_j),
 *   dL/da_j += p gF_i . d,  dL/da_i -= p gF_j . d.
 * j runs from the vector block that holds i + 1, the lanes j <= i masked, so the loop stays in
 * whole vectors; the padding has a = 0 and gF = 0. */
static inline void FN(att_bwd)(int64_t i, int64_t na, REAL xi, REAL yi, REAL zi, REAL gfx, REAL gfy, REAL gfz, REAL ai,
                               const REAL *restrict yx, const REAL *restrict yy, const REAL *restrict yz,
                               const REAL *restrict aw, const REAL *restrict fx_, const REAL *restrict fy_,
                               const REAL *restrict fz_, REAL *restrict gyx, REAL *restrict gyy, REAL *restrict gyz,
                               REAL *restrict ga, REAL rmin2, REAL d0, REAL d1_sq, REAL *g, REAL *gai) {
    REAL ax = 0, ay = 0, az = 0, sa = 0;
    for (int64_t j = (i + 1) / LANES * LANES; j < na; j++) {
        const REAL dx = xi - yx[j], dy = yi - yy[j], dz = zi - yz[j];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        REAL pp;
        REAL p = FN(pair_p)(r2, rmin2, d1_sq, d0, &pp);
        if (j <= i) p = pp = 0; /* the lanes before i + 1 in its vector block */
        const REAL gdi = gfx * dx + gfy * dy + gfz * dz, gdj = fx_[j] * dx + fy_[j] * dy + fz_[j] * dz;
        const REAL aj = aw[j];
        ga[j] += p * gdi;
        sa -= p * gdj;
        const REAL ux = aj * gfx - ai * fx_[j], uy = aj * gfy - ai * fy_[j], uz = aj * gfz - ai * fz_[j];
        const REAL g2 = (REAL)2 * pp * (aj * gdi - ai * gdj);
        const REAL cx = p * ux + g2 * dx, cy = p * uy + g2 * dy, cz = p * uz + g2 * dz;
        ax += cx; ay += cy; az += cz;
        gyx[j] -= cx; gyy[j] -= cy; gyz[j] -= cz;
    }
    g[0] += ax; g[1] += ay; g[2] += az;
    *gai += sa;
}

static inline void FN(def_bwd)(int64_t nd, REAL xi, REAL yi, REAL zi, REAL gfx, REAL gfy, REAL gfz,
                               const REAL *restrict sx, const REAL *restrict sy, const REAL *restrict sz,
                               const REAL *restrict as, const REAL *restrict wd, const REAL *restrict gld,
                               REAL *restrict gsx, REAL *restrict gsy, REAL *restrict gsz,
                               REAL *restrict gas, REAL *restrict gwd, REAL rmin2, REAL s0, REAL s0_sq, REAL kd,
                               REAL ka, REAL cap, REAL wa, REAL g_la, REAL *g, REAL *gwa_) {
    const REAL dkd = (REAL)-SQRT_PI_2 * kd, dka = (REAL)-SQRT_PI_2 * ka;
    REAL ax = 0, ay = 0, az = 0, gwa = 0;
    for (int64_t k = 0; k < nd; k++) {
        const REAL dx = xi - sx[k], dy = yi - sy[k], dz = zi - sz[k];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        REAL pp;
        const REAL p = FN(pair_p)(r2, rmin2, s0_sq, s0, &pp);
        const REAL gd = gfx * dx + gfy * dy + gfz * dz;
        gas[k] += p * gd;
        /* the defenders' fire on i (kernel sigma_d) and i's fire on defender k (sigma_a) */
        const REAL zdr = r2 * kd, zar = r2 * ka;
        const REAL zd = zdr < cap ? zdr : cap, za = zar < cap ? zar : cap;
        REAL ezd = 0, eza = 0; /* exp(-z^2), shared by Phi and Phi' */
        const REAL phd = ERFC_EXP(zd, &ezd), pha = ERFC_EXP(za, &eza);
        const REAL rd = g_la / ((REAL)1 + wd[k] * phd), ra = gld[k] / ((REAL)1 + wa * pha);
        gwd[k] += rd * phd;
        gwa += ra * pha;
        const REAL ed_ = zdr >= cap ? (REAL)0 : dkd * ezd;
        const REAL ea_ = zar >= cap ? (REAL)0 : dka * eza;
        const REAL ap = as[k] * p, g2 = (REAL)2 * (as[k] * pp * gd + rd * wd[k] * ed_ + ra * wa * ea_);
        const REAL cx = ap * gfx + g2 * dx, cy = ap * gfy + g2 * dy, cz = ap * gfz + g2 * dz;
        ax += cx; ay += cy; az += cz;
        gsx[k] -= cx; gsy[k] -= cy; gsz[k] -= cz;
    }
    g[0] += ax; g[1] += ay; g[2] += az;
    *gwa_ += gwa;
}

/* the HVU terms of every attacker (vectorised over them): the leader pull's and the attackers'
 * fire's gradients on x_i into hx, hy, hz (the HVU's is minus their sum, returned in gh) and
 * dL/dw_a of attacker i's fire on the HVU into hw */
static inline void FN(hvu_bwd)(int64_t n, const REAL *restrict yx, const REAL *restrict yy, const REAL *restrict yz,
                               const REAL *restrict ea, const REAL *h, const REAL *restrict gF, REAL glh,
                               REAL *restrict hx, REAL *restrict hy, REAL *restrict hz, REAL *restrict hw, REAL rmin2,
                               REAL kl, REAL ka, REAL cap, REAL la_dt, REAL *gh) {
    const REAL h0 = h[0], h1 = h[1], h2 = h[2], dka = (REAL)-SQRT_PI_2 * ka;
    REAL sx = 0, sy = 0, sz = 0;
    for (int64_t i = 0; i < n; i++) {
        const REAL dx = yx[i] - h0, dy = yy[i] - h1, dz = yz[i] - h2;
        const REAL gfx = gF[3 * i], gfy = gF[3 * i + 1], gfz = gF[3 * i + 2];
        const REAL r2 = dx * dx + dy * dy + dz * dz;
        const REAL v = (REAL)1 / SQRT(r2 < rmin2 ? rmin2 : r2);
        const REAL pp = r2 > rmin2 ? (REAL)-0.5 * v * v * v : (REAL)0;
        const REAL gd = gfx * dx + gfy * dy + gfz * dz;
        const REAL zar = r2 * ka, za = zar < cap ? zar : cap;
        REAL eza;
        const REAL wa = -la_dt * ea[i], pha = ERFC_EXP(za, &eza), ra = glh / ((REAL)1 + wa * pha);
        hw[i] = ra * pha;
        const REAL ea_ = zar < cap ? dka * eza : (REAL)0;
        const REAL ap = -kl * v, g2 = (REAL)2 * (-kl * pp * gd + ra * wa * ea_);
        const REAL cx = ap * gfx + g2 * dx, cy = ap * gfy + g2 * dy, cz = ap * gfz + g2 * dz;
        hx[i] = cx; hy[i] = cy; hz[i] = cz;
        sx += cx; sy += cy; sz += cz;
    }
    gh[0] = -sx; gh[1] = -sy; gh[2] = -sz;
}

static void FN(backward_one)(const FN(Prm) *q, int64_t n, int64_t m, const REAL *x, const REAL *s, const REAL *h,
                             const REAL *ca, const REAL *cd, const REAL *ea, const REAL *ed, const REAL *gF,
                             const REAL *gla, const REAL *gld, REAL glh, REAL *gx, REAL *gs, REAL *gh, REAL *gca,
                             REAL *gcd, REAL *gea, REAL *ged, FN(Work) *w) {
    FN(gather)(q, n, m, x, s, h, ca, cd, ed, w);
    const int64_t na = w->na, nd = w->nd, kk = na + nd;
    const REAL *sx = w->yx + na, *sy = w->yy + na, *sz = w->yz + na, *as = w->aw + na;
    REAL *gyx = w->acc, *gyy = gyx + kk, *gyz = gyy + kk, *ga = gyz + kk, *gwd = ga + kk, *gl = gwd + nd;
    const REAL rmin2 = q->r_min_sq, kd = q->kern_d, ka = q->kern_a, cap = q->cap, ecap = ERFC(q->cap);
    const REAL far2 = FN(far_sq)(q);
    REAL gla_far = 0, gl_sum = 0; /* far rows: the sum of their g_la; the sum of the defenders' gL */
    for (int64_t j = 0; j < 4 * kk + nd; j++) gyx[j] = 0;
    for (int64_t k = 0; k < nd; k++) gl[k] = k < m ? gld[k] : (REAL)0;
    for (int64_t k = 0; k < m; k++) gl_sum += gld[k];
    REAL *gfs = gl + nd; /* the attackers' gF as structure of arrays, padded with zeros */
    for (int64_t j = 0; j < na; j++)
        for (int c = 0; c < 3; c++) gfs[c * na + j] = j < n ? gF[3 * j + c] : (REAL)0;
    FN(hvu_bwd)(n, w->yx, w->yy, w->yz, ea, h, gF, glh, w->hx, w->hy, w->hz, w->hw, rmin2, q->k_leader, ka, cap,
                q->la_dt, gh);
    for (int64_t i = 0; i < n; i++) {
        const REAL xi = x[3 * i], yi = x[3 * i + 1], zi = x[3 * i + 2];
        const REAL gfx = gF[3 * i], gfy = gF[3 * i + 1], gfz = gF[3 * i + 2];
        REAL g[3] = {w->hx[i], w->hy[i], w->hz[i]}, gwa = w->hw[i], gai = 0;
        FN(att_bwd)(i, na, xi, yi, zi, gfx, gfy, gfz, w->aw[i], w->yx, w->yy, w->yz, w->aw, gfs, gfs + na,
                    gfs + 2 * na, gyx, gyy, gyz, ga, rmin2, q->d0, q->d1_sq, g, &gai);
        ga[i] += gai; /* every row i' < i has added its column i already; no later row touches it */
        const REAL wa = -q->la_dt * ea[i];
        if (FN(row_r2)(nd, xi, yi, zi, sx, sy, sz) >= far2) {
            /* far row: no position gradient; dL/dw of both kernels' constant factors */
            gla_far += gla[i];
            gwa += gl_sum * ecap / ((REAL)1 + wa * ecap);
        } else
            FN(def_bwd)(nd, xi, yi, zi, gfx, gfy, gfz, sx, sy, sz, as, w->wd, gl, gyx + na, gyy + na, gyz + na, ga + na,
                        gwd, rmin2, q->s0, q->s0_sq, kd, ka, cap, wa, gla[i], g, &gwa);
        gx[3 * i] = g[0]; gx[3 * i + 1] = g[1]; gx[3 * i + 2] = g[2];
        gea[i] = gwa * -q->la_dt;
    }
    for (int64_t j = 0; j < n; j++) {
        gx[3 * j] += gyx[j]; gx[3 * j + 1] += gyy[j]; gx[3 * j + 2] += gyz[j];
        gca[j] = ga[j] * -q->alpha_i;
    }
    for (int64_t k = 0; k < m; k++) {
        gs[3 * k] = gyx[na + k]; gs[3 * k + 1] = gyy[na + k]; gs[3 * k + 2] = gyz[na + k];
        gcd[k] = ga[na + k] * -q->alpha_d;
        ged[k] = (gwd[k] + gla_far * ecap / ((REAL)1 + w->wd[k] * ecap)) * -q->ld_dt;
    }
}

/* ---- batch entry points: engagements split over threads ------------------------------------- *
 * The kernel is compiled with -ffinite-math-only (so 1/sqrt and 1/x become the vector estimate
 * instructions plus a Newton step), under which the compiler may assume that no value is NaN or
 * infinite. An engagement whose inputs are not all finite therefore never enters the loops: all
 * its outputs are NaN (tested with integer operations on the bit patterns, which those flags do
 * not touch), as a torch kernel would propagate them. */
static int FN(all_finite)(const REAL *v, int64_t count) {
    int bad = 0;
    for (int64_t i = 0; i < count; i++) {
        UINT bits;
        memcpy(&bits, v + i, sizeof bits);
        bad |= (bits & EXP_MASK) == EXP_MASK;
    }
    return !bad;
}

static void FN(fill_nan)(REAL *v, int64_t count) {
    const UINT bits = EXP_MASK | QUIET_BIT;
    for (int64_t i = 0; i < count; i++) memcpy(v + i, &bits, sizeof bits);
}

typedef struct {
    const FN(Prm) *q;
    int64_t b0, b1, n, m;
    const REAL *x, *s, *h, *ca, *cd, *ea, *ed, *gF, *gla, *gld, *glh;
    REAL *o0, *o1, *o2, *o3, *o4, *o5, *o6; /* forward: force, log_att, log_def, log_hvu; backward: the 7 grads */
    int backward, status;
} FN(Job);

static void FN(run_job)(FN(Job) *jb) {
    const int64_t n = jb->n, m = jb->m;
    REAL *buf = (REAL *)malloc(sizeof(REAL) * FN(work_size)(n, m));
    if (!buf) { jb->status = -1; return; }
    FN(Work) w = FN(work_at)(buf, n, m);
    for (int64_t b = jb->b0; b < jb->b1; b++) {
        const REAL *x = jb->x + 3 * n * b, *s = jb->s + 3 * m * b, *h = jb->h + 3 * b;
        const REAL *ca = jb->ca + n * b, *cd = jb->cd + m * b, *ea = jb->ea + n * b, *ed = jb->ed + m * b;
        int ok = FN(all_finite)(x, 3 * n) & FN(all_finite)(s, 3 * m) & FN(all_finite)(h, 3) & FN(all_finite)(ca, n) &
                 FN(all_finite)(cd, m) & FN(all_finite)(ea, n) & FN(all_finite)(ed, m);
        if (!jb->backward) {
            REAL *force = jb->o0 + 3 * n * b, *la = jb->o1 + n * b, *ld = jb->o2 + m * b, *lh = jb->o3 + b;
            if (ok)
                FN(forward_one)(jb->q, n, m, x, s, h, ca, cd, ea, ed, force, la, ld, lh, &w);
            else {
                FN(fill_nan)(force, 3 * n); FN(fill_nan)(la, n); FN(fill_nan)(ld, m); FN(fill_nan)(lh, 1);
            }
            continue;
        }
        const REAL *gF = jb->gF + 3 * n * b, *gla = jb->gla + n * b, *gld = jb->gld + m * b;
        ok &= FN(all_finite)(gF, 3 * n) & FN(all_finite)(gla, n) & FN(all_finite)(gld, m) & FN(all_finite)(jb->glh + b, 1);
        REAL *gx = jb->o0 + 3 * n * b, *gs = jb->o1 + 3 * m * b, *gh = jb->o2 + 3 * b, *gca = jb->o3 + n * b;
        REAL *gcd = jb->o4 + m * b, *gea = jb->o5 + n * b, *ged = jb->o6 + m * b;
        if (ok)
            FN(backward_one)(jb->q, n, m, x, s, h, ca, cd, ea, ed, gF, gla, gld, jb->glh[b], gx, gs, gh, gca, gcd, gea,
                             ged, &w);
        else {
            FN(fill_nan)(gx, 3 * n); FN(fill_nan)(gs, 3 * m); FN(fill_nan)(gh, 3); FN(fill_nan)(gca, n);
            FN(fill_nan)(gcd, m); FN(fill_nan)(gea, n); FN(fill_nan)(ged, m);
        }
    }
    free(buf);
}

static int FN(job_entry)(void *arg) {
    FN(run_job)((FN(Job) *)arg);
    return ((FN(Job) *)arg)->status;
}

static int FN(run)(FN(Job) *proto, int64_t batch, int nthreads) {
    nthreads = thread_count(nthreads, batch);
    FN(Job) jobs[64];
    for (int t = 0; t < nthreads; t++) {
        jobs[t] = *proto;
        jobs[t].b0 = batch * t / nthreads;
        jobs[t].b1 = batch * (t + 1) / nthreads;
        jobs[t].status = 0;
    }
    return run_parallel(jobs, sizeof jobs[0], nthreads, FN(job_entry));
}

int FN(pairs_forward)(const double *prm, int64_t batch, int64_t n, int64_t m, const REAL *x, const REAL *s,
                      const REAL *h, const REAL *ca, const REAL *cd, const REAL *ea, const REAL *ed, REAL *force,
                      REAL *log_att, REAL *log_def, REAL *log_hvu, int nthreads) {
    FN(Prm) q = FN(load_prm)(prm);
    FN(Job) jb = {&q, 0, 0, n, m, x, s, h, ca, cd, ea, ed, NULL, NULL, NULL, NULL,
                  force, log_att, log_def, log_hvu, NULL, NULL, NULL, 0, 0};
    return FN(run)(&jb, batch, nthreads);
}

int FN(pairs_backward)(const double *prm, int64_t batch, int64_t n, int64_t m, const REAL *x, const REAL *s,
                       const REAL *h, const REAL *ca, const REAL *cd, const REAL *ea, const REAL *ed, const REAL *gF,
                       const REAL *gla, const REAL *gld, const REAL *glh, REAL *gx, REAL *gs, REAL *gh, REAL *gca,
                       REAL *gcd, REAL *gea, REAL *ged, int nthreads) {
    FN(Prm) q = FN(load_prm)(prm);
    FN(Job) jb = {&q, 0, 0, n, m, x, s, h, ca, cd, ea, ed, gF, gla, gld, glh,
                  gx, gs, gh, gca, gcd, gea, ged, 1, 0};
    return FN(run)(&jb, batch, nthreads);
}

#undef LANES
#undef PAD
#undef FAR
/* the instance's parameters, so that the next instance (or _step.c) defines them afresh */
#undef REAL
#undef UINT
#undef EXP_MASK
#undef QUIET_BIT
#undef SUF
#undef SQRT
#undef ERFC
#undef ERFC_EXP
#undef LOG1P
