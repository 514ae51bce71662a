/* DualBarrierCBF.filter_action for float32 on the CPU: the whole filter in one pass.
 *
 * The batched torch path (dual_barrier.py) spends its time in hundreds of small sub-batch
 * tensor operations. Here steps 1-2 run for 16 envs at a time across SIMD lanes (screen_block);
 * each env whose nominal is not accepted goes on through steps 3-4 on its own (correct_env), in
 * registers. With one obstacle in the plane (the case where the screen is cheapest and the
 * corrections dominate) the screen reads whole blocks contiguously (screen_one) and the
 * rejected envs are queued and corrected 16 at a time across lanes too (correct_lanes), with
 * correct_env's operations, so with its answers bit for bit; so are the rejected envs of any
 * block in the plane where only the first obstacle slot is in use (a scene padded to more
 * slots, after screen_block). A batch is split across OpenMP threads (or by the caller, across
 * Python threads, without OpenMP). The algorithm and every float32 barrier expression are the
 * torch path's, operation for operation and in its order (compiled with -ffp-contract=off and
 * without -ffast-math), so the barrier values this kernel verifies are the ones
 * ``barriers.barrier_rows`` computes in eager torch, up to sqrt: this one is correctly rounded,
 * torch's (MKL's, on large tensors) is within 1 ulp of it. The linearisation may round
 * differently (it only shapes the QP; its answer is verified exactly), and the QP is solved in
 * double, as ``qp.solve_box_qp`` does.
 *
 * Per env:
 *   1. state values checked (finite, radii >= 0); current barrier rows h(x);
 *   2. the nominal action checked exactly: h(x'(u)) >= (1 - gamma) h(x) and |u_i| <= a;
 *   3. otherwise linearise at the clipped nominal, solve the QP, verify the exact next state
 *      (h(x') >= min(h(x), 0)), re-linearise at the QP answer (refinements) or once at the
 *      braking action where the QP is infeasible;
 *   4. no verified action: the braking action, flagged as fallback.
 * Rows: hard barriers [M obstacles, D upper walls, D lower walls], then soft barriers likewise.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __AVX2__
#include <immintrin.h>
#endif
#ifdef _OPENMP
#include <omp.h>
#endif

#define MAX_DIM 3
#define INLINE __attribute__((always_inline))
#define MAX_ROWS 256 /* 2 (M + 2 D): the caller uses the torch path beyond */
#define MAX_QP_ROWS (MAX_ROWS + 2 * MAX_DIM)

/* The filter's constants (the batch's dimensions are compile-time parameters instead). */
typedef struct {
    float a, half_over_a, half_dt, dt, half_dt2, dt2, keep, tighten;
    float inv_a; /* for the linearisation only, whose rounding need not match torch's */
    double a64, tol;
    int passes;
} Consts;

static inline INLINE float braking_distance(float speed, const Consts *c) {
    return speed * speed * c->half_over_a + speed * c->half_dt;
}

static inline INLINE float sign_of(float w) { return w > 0.0f ? 1.0f : (w < 0.0f ? -1.0f : 0.0f); }
/* torch.minimum / torch.maximum for the finite values they see here (libm's fminf is a call) */
static inline INLINE float min_f(float x, float y) { return y < x ? y : x; }
static inline INLINE float max_f(float x, float y) { return y > x ? y : x; }
static inline INLINE double min_d(double x, double y) { return y < x ? y : x; }
static inline INLINE double max_d(double x, double y) { return y > x ? y : x; }

static inline INLINE float braking_offset(float r, float w, const Consts *c) {
    float reach = sign_of(w) * braking_distance(fabsf(w), c);
    float low = min_f(reach, 0.0f), high = max_f(reach, 0.0f);
    return min_f(max_f(-r, low), high);
}

/* What barrier_rows computes per obstacle on the way, kept for linearise at the same state. */
typedef struct {
    float rel[MAX_ROWS / 2 * MAX_DIM], w[MAX_ROWS / 2 * MAX_DIM], off[MAX_ROWS / 2 * MAX_DIM];
    float gap_len[MAX_ROWS / 2];
} Parts;

/* Barrier rows at (p, v) with obstacles at o moving at ov: h[0 .. half) hard, h[half ..) soft;
 * masked-out slots +inf (pad: 0 for a real slot, +inf for a masked one; selecting on it rather
 * than on the byte mask keeps the loop branch-free, so it vectorises over obstacles). In 3-D,
 * zmul is 0 for a planar slot (a vertical cylinder: the vertical components of r and w are
 * dropped) and 1 otherwise (an exact no-op). */
static inline INLINE void barrier_rows(const Consts *c, const int d, const int m, const float *p,
                                       const float *v, const float *o, const float *ov,
                                       const float *radius, const float *pad, const float *zmul,
                                       const float *low, const float *high, float *h,
                                       Parts *parts) {
    const int half = m + 2 * d;
    for (int j = 0; j < m; j++) {
        float dist_sq = 0.0f, gap_sq = 0.0f;
        for (int i = 0; i < d; i++) {
            float r = p[i] - o[j * d + i], w = v[i] - ov[j * d + i];
            if (d == 3 && i == 2) { /* a planar slot (zmul 0): no vertical component */
                r = r * zmul[j];
                w = w * zmul[j];
            }
            float off = braking_offset(r, w, c);
            float q = r + off;
            dist_sq = dist_sq + r * r;
            gap_sq = gap_sq + q * q;
            parts->rel[j * d + i] = r;
            parts->w[j * d + i] = w;
            parts->off[j * d + i] = off;
        }
        float rad = radius[j], gap_len = sqrtf(gap_sq);
        parts->gap_len[j] = gap_len;
        float hard = dist_sq - rad * rad, soft = gap_len - rad - 1e-3f;
        h[j] = pad[j] == 0.0f ? hard : INFINITY;
        h[half + j] = pad[j] == 0.0f ? soft : INFINITY;
    }
    for (int i = 0; i < d; i++) {
        float to_high = high[i] - p[i], to_low = p[i] - low[i];
        float up = max_f(v[i], 0.0f), down = max_f(-v[i], 0.0f);
        h[m + i] = to_high;
        h[m + d + i] = to_low;
        h[half + m + i] = to_high - braking_distance(up, c) - 1e-3f;
        h[half + m + d + i] = to_low - braking_distance(down, c) - 1e-3f;
    }
}

/* The exact next state under u: p', v' and the obstacles' constant-velocity prediction. */
static inline INLINE void step(const Consts *c, const int d, const int m, const float *p, const float *v, const float *o,
                 const float *ov, const float *u, float *p1, float *v1, float *o1) {
    for (int i = 0; i < d; i++) {
        p1[i] = p[i] + v[i] * c->dt + u[i] * c->half_dt2;
        v1[i] = v[i] + u[i] * c->dt;
    }
    for (int k = 0; k < m * d; k++) o1[k] = o[k] + ov[k] * c->dt;
}

/* The next state's minima over obstacles and walls (masked rows are +inf: they do not count). */
static inline INLINE void next_minima(const int half, const float *h1, float *hard,
                                      float *soft) {
    float lo_h = INFINITY, lo_s = INFINITY;
    for (int k = 0; k < half; k++) {
        lo_h = min_f(lo_h, h1[k]);
        lo_s = min_f(lo_s, h1[half + k]);
    }
    *hard = lo_h;
    *soft = lo_s;
}

/* barriers.wall_soft_limit: the largest action toward a wall that keeps its next h_soft at
 * the target (room: the distance to the wall - eps - the target; speed toward the wall). */
static inline INLINE float wall_soft_limit(const Consts *c, float room, float speed) {
    float excess = room - speed * c->half_dt;
    float reach = sqrtf(c->dt2 + 2.0f * max_f(excess, 0.0f) * c->inv_a);
    float next_speed =
        excess > 0.0f ? 2.0f * excess / (c->dt + reach) : 2.0f * room / c->dt - speed;
    return (next_speed - speed) / c->dt;
}

/* G u >= b: the CBF conditions h(x'(u)) >= (1 - gamma) h(x) linearised at u_lin (G row-major,
 * rows x d), given the state (p, v, the arena), the next state's rows h1 under u_lin and the
 * parts barrier_rows computed for them; the walls' soft rows are exact bounds instead.
 * Mirrors barriers.linearised_constraints. */
static inline INLINE void linearise(const Consts *c, const int d, const int m, const float *p,
                                    const float *v, const float *low, const float *high,
                                    const Parts *parts, const uint8_t *real, const float *u_lin,
                                    const float *h0, const float *h1, float *G, float *b,
                                    uint8_t *qp_rows) {
    const int half = m + 2 * d;
    for (int j = 0; j < m; j++) { /* masked slots too (their rows are not real): no branch */
        float inv_norm = 1.0f / max_f(parts->gap_len[j], 1e-12f);
        for (int i = 0; i < d; i++) {
            float rel = parts->rel[j * d + i], off = parts->off[j * d + i];
            G[j * d + i] = c->dt2 * rel;
            int at_reach = (off != 0.0f) && (off != -rel);
            float slope = c->half_dt2 +
                          (at_reach ? c->dt * (fabsf(parts->w[j * d + i]) * c->inv_a + c->half_dt)
                                    : 0.0f);
            G[(half + j) * d + i] = (rel + off) * inv_norm * slope;
        }
    }
    for (int k = 0; k < 2 * d; k++)
        for (int i = 0; i < d; i++) G[(m + k) * d + i] = G[(half + m + k) * d + i] = 0.0f;
    for (int i = 0; i < d; i++) {
        G[(m + i) * d + i] = -c->half_dt2;
        G[(m + d + i) * d + i] = c->half_dt2;
        G[(half + m + i) * d + i] = -1.0f;
        G[(half + m + d + i) * d + i] = 1.0f;
    }
    /* rows but the walls' soft ones, no branch: a masked row is not a candidate */
    for (int k = 0; k < half + m; k++) {
        float gu = 0.0f, box_min = 0.0f;
        for (int i = 0; i < d; i++) {
            gu = gu + G[k * d + i] * u_lin[i];
            box_min = box_min - c->a * fabsf(G[k * d + i]);
        }
        float tighten = c->tighten * (1.0f + fabsf(h1[k]));
        b[k] = c->keep * h0[k] - h1[k] + tighten + gu;
        /* Rows the whole box satisfies, with room for this float test's rounding, are not
         * candidates for the QP; it tests the rest exactly. */
        qp_rows[k] = real[k] & !(b[k] <= box_min * (1.0f + 1e-5f));
    }
    for (int i = 0; i < d; i++) { /* the walls' soft rows: -u_i >= -upper, u_i >= lower */
        const int k_high = half + m + i, k_low = half + m + d + i;
        float target_high = c->keep * h0[k_high] + c->tighten * (1.0f + fabsf(h1[k_high]));
        float target_low = c->keep * h0[k_low] + c->tighten * (1.0f + fabsf(h1[k_low]));
        b[k_high] = -wall_soft_limit(c, high[i] - p[i] - 1e-3f - target_high, v[i]);
        b[k_low] = -wall_soft_limit(c, p[i] - low[i] - 1e-3f - target_low, -v[i]);
        qp_rows[k_high] = !(b[k_high] <= -c->a * (1.0f + 1e-5f));
        qp_rows[k_low] = !(b[k_low] <= -c->a * (1.0f + 1e-5f));
    }
}

/* ---- the QP: min 1/2 |u - u0|^2 s.t. g_k . u >= b_k, |u_i| <= a, in double (qp.py) ---- */

static inline INLINE int in_polytope(int d, const double *u, int k, const double *g, const double *b,
                       const double *lo, const double *hi, double tol) {
    for (int i = 0; i < d; i++)
        if (!(u[i] >= lo[i] - tol && u[i] <= hi[i] + tol)) return 0;
    for (int r = 0; r < k; r++) {
        double lhs = 0.0;
        for (int i = 0; i < d; i++) lhs += g[r * d + i] * u[i];
        if (!(lhs >= b[r] - tol)) return 0;
    }
    return 1;
}

/* Seidel's incremental 2-D projection (qp._incremental_2d). */
/* One constraint ``slope * t >= need`` on the line parameter t, narrowing [lo, hi]; nearly
 * parallel ones (|slope| <= 1e-12) are left to the final check. */
static inline INLINE void narrow(double slope, double need, double *lo, double *hi) {
    if (fabs(slope) <= 1e-12) return;
    double bound = need / slope;
    if (slope > 0) *lo = max_d(*lo, bound);
    else *hi = min_d(*hi, bound);
}

static int incremental_2d(const double *u0, int k, const double *g, const double *b,
                          const double *box_lo, const double *box_hi, double tol, double *u) {
    double ux = min_d(max_d(u0[0], box_lo[0]), box_hi[0]);
    double uy = min_d(max_d(u0[1], box_lo[1]), box_hi[1]);
    for (int j = 0; j < k; j++) {
        double nx = g[2 * j], ny = g[2 * j + 1], violation = b[j] - (nx * ux + ny * uy);
        /* A row violated by less than tol is projected onto too where it can be: that finds
         * the exact vertex of two nearly parallel rows, which skipping it would move by up to
         * tol / sin(angle); where it cannot (rounding empties the interval: many rows
         * through one point), the point satisfies it within tol as it is. */
        if (!(violation > 0.0)) continue;
        /* On row j's line f + t (ax, ay): the earlier rows and the box sides bound t. */
        double fx = nx * b[j], fy = ny * b[j], ax = -ny, ay = nx;
        double t0 = ax * (u0[0] - fx) + ay * (u0[1] - fy);
        double lo = -INFINITY, hi = INFINITY;
        for (int i = 0; i < j; i++)
            narrow(g[2 * i] * ax + g[2 * i + 1] * ay, b[i] - (g[2 * i] * fx + g[2 * i + 1] * fy),
                   &lo, &hi);
        const double box_slope[4] = {ax, ay, -ax, -ay};
        const double box_need[4] = {box_lo[0] - fx, box_lo[1] - fy, fx - box_hi[0],
                                    fy - box_hi[1]};
        for (int i = 0; i < 4; i++) narrow(box_slope[i], box_need[i], &lo, &hi);
        /* An empty interval within rounding (thin wedges) is judged at its midpoint. */
        double t = lo <= hi ? min_d(max_d(t0, lo), hi) : 0.5 * (lo + hi);
        int fits = 1;
        for (int i = 0; i < j && fits; i++) {
            double slope = g[2 * i] * ax + g[2 * i + 1] * ay;
            double need = b[i] - (g[2 * i] * fx + g[2 * i + 1] * fy);
            fits = slope * t >= need - tol;
        }
        for (int i = 0; i < 4 && fits; i++) fits = box_slope[i] * t >= box_need[i] - tol;
        if (!fits) {
            if (violation <= tol) continue;
            return 0;
        }
        ux = fx + t * ax;
        uy = fy + t * ay;
    }
    u[0] = ux;
    u[1] = uy;
    return 1;
}

/* Active-set enumeration for D = 3 (qp._enumerate): singles and pairs of planes count when
 * their KKT multipliers are >= 0 and they are feasible; triples: the nearest feasible vertex. */
static int enumerate_3d(const double *u0, int k, const double *g_in, const double *b_in,
                        const double *lo, const double *hi, double tol, double *u) {
    double g[MAX_QP_ROWS * 3], b[MAX_QP_ROWS];
    int c = k + 6;
    for (int r = 0; r < k * 3; r++) g[r] = g_in[r];
    for (int r = 0; r < k; r++) b[r] = b_in[r];
    for (int s = 0; s < 6; s++) {
        for (int i = 0; i < 3; i++) g[(k + s) * 3 + i] = (s % 3 == i) ? (s < 3 ? 1.0 : -1.0) : 0.0;
        b[k + s] = s < 3 ? lo[s] : -hi[s - 3];
    }
    double residual_u0[MAX_QP_ROWS];
    for (int r = 0; r < c; r++) {
        double lhs = 0.0;
        for (int i = 0; i < 3; i++) lhs += g[r * 3 + i] * u0[i];
        residual_u0[r] = b[r] - lhs;
    }
    for (int size = 1; size <= 3; size++) {
        double best = INFINITY, cand[3], chosen[3] = {0.0, 0.0, 0.0};
        int idx[3] = {0, 1, 2};
        if (size > c) break;
        for (;;) {
            double lam[3] = {0, 0, 0};
            int ok = 1;
            const double *r0 = &g[idx[0] * 3];
            if (size == 1) {
                double det = r0[0] * r0[0] + r0[1] * r0[1] + r0[2] * r0[2];
                ok = det > 1e-12;
                lam[0] = residual_u0[idx[0]] / (ok ? det : 1.0);
            } else if (size == 2) {
                const double *r1 = &g[idx[1] * 3];
                double g00 = r0[0] * r0[0] + r0[1] * r0[1] + r0[2] * r0[2];
                double g01 = r0[0] * r1[0] + r0[1] * r1[1] + r0[2] * r1[2];
                double g11 = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2];
                double det = g00 * g11 - g01 * g01;
                ok = det > 64 * 2.220446049250313e-16;
                double inv = 1.0 / (ok ? det : 1.0);
                double q0 = residual_u0[idx[0]], q1 = residual_u0[idx[1]];
                lam[0] = (g11 * q0 - g01 * q1) * inv;
                lam[1] = (g00 * q1 - g01 * q0) * inv;
            } else {
                const double *r1 = &g[idx[1] * 3], *r2 = &g[idx[2] * 3];
                double M[3][3];
                const double *rs[3] = {r0, r1, r2};
                for (int x = 0; x < 3; x++)
                    for (int y = 0; y < 3; y++)
                        M[x][y] = rs[x][0] * rs[y][0] + rs[x][1] * rs[y][1] + rs[x][2] * rs[y][2];
                double det = M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1]) -
                             M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0]) +
                             M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]);
                ok = det > 1e-6;
                if (ok) {
                    double q[3] = {residual_u0[idx[0]], residual_u0[idx[1]], residual_u0[idx[2]]};
                    for (int col = 0; col < 3; col++) {
                        double Mc[3][3];
                        for (int x = 0; x < 3; x++)
                            for (int y = 0; y < 3; y++) Mc[x][y] = (y == col) ? q[x] : M[x][y];
                        lam[col] = (Mc[0][0] * (Mc[1][1] * Mc[2][2] - Mc[1][2] * Mc[2][1]) -
                                    Mc[0][1] * (Mc[1][0] * Mc[2][2] - Mc[1][2] * Mc[2][0]) +
                                    Mc[0][2] * (Mc[1][0] * Mc[2][1] - Mc[1][1] * Mc[2][0])) /
                                   det;
                    }
                }
            }
            for (int s = 0; s < size; s++)
                if (!isfinite(residual_u0[idx[s]])) ok = 0;
            if (ok && size < 3)
                for (int s = 0; s < size; s++)
                    if (!(lam[s] >= -tol)) ok = 0;
            if (ok) {
                for (int i = 0; i < 3; i++) {
                    cand[i] = u0[i];
                    for (int s = 0; s < size; s++) cand[i] += lam[s] * g[idx[s] * 3 + i];
                }
                if (in_polytope(3, cand, c, g, b, lo, hi, tol)) {
                    double dist = 0.0;
                    for (int i = 0; i < 3; i++) dist += (cand[i] - u0[i]) * (cand[i] - u0[i]);
                    if (dist < best) {
                        best = dist;
                        for (int i = 0; i < 3; i++) chosen[i] = cand[i];
                    }
                }
            }
            /* next combination of `size` out of c, lexicographic */
            int pos = size - 1;
            while (pos >= 0 && idx[pos] == c - size + pos) pos--;
            if (pos < 0) break;
            idx[pos]++;
            for (int s = pos + 1; s < size; s++) idx[s] = idx[s - 1] + 1;
        }
        if (best < INFINITY) {
            for (int i = 0; i < 3; i++) u[i] = chosen[i];
            return 1;
        }
    }
    return 0;
}

/* Rows on one axis become bounds of the box (the walls' rows: half of them); the others are
 * normalised, and dropped where the whole box [-a, a]^D satisfies them. Then u0 if it is
 * feasible, else the 2-D or 3-D solve. Returns 1 and u, or 0 (infeasible). */
static inline INLINE int solve_box_qp(const Consts *c, const int d, const int rows,
                                      const double *u0, const float *G, const float *b,
                                      const uint8_t *real, double *u) {
    const double a = c->a64, tol = c->tol;
    double g[MAX_QP_ROWS * MAX_DIM], bh[MAX_QP_ROWS], lo[MAX_DIM], hi[MAX_DIM];
    int k = 0, u0_feasible = 1;
    for (int i = 0; i < d; i++) {
        lo[i] = -a;
        hi[i] = a;
    }
    for (int r = 0; r < rows; r++) {
        if (!real[r]) continue;
        double row[MAX_DIM], norm_sq = 0.0, box_min = 0.0, rhs = (double)b[r];
        int nonzero = 0, axis = 0;
        for (int i = 0; i < d; i++) {
            row[i] = (double)G[r * d + i];
            norm_sq += row[i] * row[i];
            box_min -= a * fabs(row[i]);
            if (row[i] != 0.0) {
                nonzero++;
                axis = i;
            }
        }
        if (nonzero == 0) {
            if (rhs <= 0) continue;
            return 0;
        }
        if (nonzero == 1) { /* g u_axis >= rhs */
            double bound = rhs / row[axis];
            if (row[axis] > 0) lo[axis] = max_d(lo[axis], bound);
            else hi[axis] = min_d(hi[axis], bound);
            continue;
        }
        /* A row every point of the box satisfies is dropped: u0 satisfies it too if u0 is in
         * the box, and if u0 is not it is infeasible whatever this row says. */
        if (!(box_min < rhs)) continue;
        double inv = 1.0 / sqrt(norm_sq), lhs = 0.0;
        for (int i = 0; i < d; i++) {
            row[i] *= inv;
            lhs += row[i] * u0[i];
        }
        rhs *= inv;
        if (!(lhs >= rhs - tol)) u0_feasible = 0;
        for (int i = 0; i < d; i++) g[k * d + i] = row[i];
        bh[k++] = rhs;
    }
    for (int i = 0; i < d; i++) {
        if (!(lo[i] <= hi[i] + tol)) return 0; /* the bounds on this axis contradict */
        if (!(u0[i] >= lo[i] - tol && u0[i] <= hi[i] + tol)) u0_feasible = 0;
    }
    if (u0_feasible) {
        for (int i = 0; i < d; i++) u[i] = u0[i];
        return 1;
    }
    return d == 2 ? incremental_2d(u0, k, g, bh, lo, hi, tol, u)
                  : enumerate_3d(u0, k, g, bh, lo, hi, tol, u);
}

/* The batch: the caller's arrays (shapes as SafetyState) and the outputs. */
typedef struct {
    const float *position, *velocity, *obstacle_position, *obstacle_velocity, *obstacle_radius;
    const uint8_t *obstacle_mask, *planar; /* planar: NULL, or (N, M) in 3-D */
    const float *arena_low, *arena_high, *nominal;
    int arena_stride;
    float *action_out, *hard_out, *soft_out;
    uint8_t *intervened_out, *fallback_out;
} Batch;

/* ---- steps 1-2, LANES envs at once ----
 * Up to and including the exact check of its nominal action, every env runs the same
 * straight-line arithmetic: here it runs across envs, one lane per env (the loops over lanes
 * vectorise), with barrier_rows' operations in its order, so a lane accepts its nominal
 * exactly when the scalar algorithm would, with the same next-state minima. For the envs it
 * does not accept, each lane keeps h(x), h(x'(u)) and the parts of the latter, from which
 * correct_env goes on. */
#define LANES 16
#define SLOT_CHUNK 8 /* obstacle slots gathered into lanes at a time */
#define MAX_SLOTS (MAX_ROWS / 2)

typedef struct {
    float p[MAX_DIM][LANES], v[MAX_DIM][LANES], u[MAX_DIM][LANES];
    float p1[MAX_DIM][LANES], v1[MAX_DIM][LANES], low[MAX_DIM][LANES], high[MAX_DIM][LANES];
    float h0[MAX_ROWS][LANES], h1[MAX_ROWS][LANES]; /* rows at x and at x'(u) */
    float rel[MAX_SLOTS * MAX_DIM][LANES], w[MAX_SLOTS * MAX_DIM][LANES]; /* parts at x'(u) */
    float off[MAX_SLOTS * MAX_DIM][LANES], gap_len[MAX_SLOTS][LANES];
    int valid[LANES];    /* every state value finite, radii >= 0 */
    int finite[LANES];   /* the nominal is finite */
    int in_box[LANES];   /* ... and inside the actuator box */
    int accepted[LANES]; /* ... and passes the exact check: executed as it is */
    float hard[LANES], soft[LANES]; /* the minima at x'(u) */
    int live; /* screen_block: the slots in use in some env of the block (the first ones) */
    /* screen_one's obstacle, kept for the queue */
    float o[2][LANES], ov[2][LANES], radius[LANES];
    int real[LANES];
} Block;

static inline INLINE uint32_t is_special(float x) { /* inf or NaN: exponent bits all ones */
    uint32_t bits;
    memcpy(&bits, &x, sizeof bits);
    return (uint32_t)((bits & 0x7f800000u) == 0x7f800000u);
}

/* Any inf or NaN among count values (branch-free, so it vectorises). */
static inline INLINE uint32_t any_special(const float *x, int64_t count) {
    uint32_t special = 0;
    for (int64_t k = 0; k < count; k++) special |= is_special(x[k]);
    return special;
}

/* Whether envs e0 .. e0 + n - 1 all have finite state values and radii >= 0: contiguous
 * scans, fast for a whole block (n = 1: one env). */
static inline INLINE int block_valid(const int d, const int m, const Batch *x, int64_t e0,
                                     int n) {
    const int64_t stride = x->arena_stride;
    const float *radius = x->obstacle_radius + e0 * m;
    uint32_t bad = any_special(x->position + e0 * d, (int64_t)n * d) |
                   any_special(x->velocity + e0 * d, (int64_t)n * d) |
                   any_special(x->obstacle_position + e0 * m * d, (int64_t)n * m * d) |
                   any_special(x->obstacle_velocity + e0 * m * d, (int64_t)n * m * d) |
                   any_special(x->arena_low + e0 * stride, stride ? (int64_t)n * d : d) |
                   any_special(x->arena_high + e0 * stride, stride ? (int64_t)n * d : d);
    for (int64_t k = 0; k < (int64_t)n * m; k++)
        bad |= is_special(radius[k]) | !(radius[k] >= 0.0f);
    return !bad;
}

/* Whether obstacle slot j is real in any of envs e0 .. e0 + lanes - 1. */
static inline INLINE int slot_in_use(const int m, const Batch *x, int64_t e0, int lanes, int j) {
    uint8_t any = 0;
    for (int l = 0; l < lanes; l++) any |= x->obstacle_mask[(e0 + l) * m + j];
    return any != 0;
}

/* Envs e0 .. e0 + lanes - 1; the lanes beyond repeat the last (their answers are not used). */
static inline INLINE void screen_block(const Consts *c, const int d, const int m, const Batch *x,
                                       int64_t e0, int lanes, Block *B) {
    const int half = m + 2 * d, stride = x->arena_stride;
    const float keep = c->keep;
    int pass[LANES];
    const int all_valid = block_valid(d, m, x, e0, lanes);
    for (int l = 0; l < LANES; l++) {
        const int64_t e = e0 + (l < lanes ? l : lanes - 1);
        uint32_t nominal_special = 0;
        int in_box = 1;
        for (int i = 0; i < d; i++) {
            float p = x->position[e * d + i], v = x->velocity[e * d + i];
            float u = x->nominal[e * d + i];
            float low = x->arena_low[e * stride + i], high = x->arena_high[e * stride + i];
            nominal_special |= is_special(u);
            in_box &= fabsf(u) <= c->a;
            B->p[i][l] = p;
            B->v[i][l] = v;
            B->u[i][l] = u;
            B->low[i][l] = low;
            B->high[i][l] = high;
        }
        B->valid[l] = all_valid || block_valid(d, m, x, e, 1);
        B->finite[l] = !nominal_special;
        B->in_box[l] = in_box;
        B->hard[l] = B->soft[l] = INFINITY;
        pass[l] = 1;
    }
    for (int i = 0; i < d; i++)
        for (int l = 0; l < LANES; l++) { /* step(): the robot's next state under u */
            B->p1[i][l] = B->p[i][l] + B->v[i][l] * c->dt + B->u[i][l] * c->half_dt2;
            B->v1[i][l] = B->v[i][l] + B->u[i][l] * c->dt;
        }
    /* Trailing slots masked in every env of the block (a scene with fewer obstacles than
     * slots: one in `single`) get their rows, +inf, without the arithmetic, and zero parts:
     * correct_env reads every slot's (a masked slot's count nowhere, but must be defined). */
    int live = m;
    while (live > 0 && !slot_in_use(m, x, e0, lanes, live - 1)) live--;
    B->live = live;
    for (int slot = live; slot < m; slot++)
        for (int l = 0; l < LANES; l++) {
            B->h0[slot][l] = B->h0[half + slot][l] = INFINITY;
            B->h1[slot][l] = B->h1[half + slot][l] = INFINITY;
            B->gap_len[slot][l] = 0.0f;
            for (int i = 0; i < d; i++)
                B->rel[slot * d + i][l] = B->w[slot * d + i][l] = B->off[slot * d + i][l] = 0.0f;
        }
    /* The obstacles, SLOT_CHUNK slots at a time: gathered into lanes first, so that the
     * arithmetic reads contiguous lanes (full-width vectors). */
    for (int j0 = 0; j0 < live; j0 += SLOT_CHUNK) {
        const int slots = live - j0 < SLOT_CHUNK ? live - j0 : SLOT_CHUNK;
        float o[SLOT_CHUNK][MAX_DIM][LANES], ov[SLOT_CHUNK][MAX_DIM][LANES];
        float radius_of[SLOT_CHUNK][LANES], zmul_of[SLOT_CHUNK][LANES];
        int real_of[SLOT_CHUNK][LANES];
        int32_t lane_slots[LANES]; /* lane l's first slot, counted from env e0's */
        for (int l = 0; l < LANES; l++) lane_slots[l] = (l < lanes ? l : lanes - 1) * m;
#ifdef __AVX2__
        /* AVX2 gathers, 8 lanes each: on 6 obstacle slots 13 % faster than element by element
         * (the transposition into lanes was a quarter of the screen); the same values. */
        const __m256i slot_lo = _mm256_loadu_si256((const __m256i *)lane_slots);
        const __m256i slot_hi = _mm256_loadu_si256((const __m256i *)(lane_slots + 8));
        const __m256i dims = _mm256_set1_epi32(d);
        const __m256i value_lo = _mm256_mullo_epi32(slot_lo, dims);
        const __m256i value_hi = _mm256_mullo_epi32(slot_hi, dims);
        for (int j = 0; j < slots; j++) {
            const int64_t at = e0 * m + j0 + j;
            for (int i = 0; i < d; i++) {
                const float *pos = x->obstacle_position + at * d + i;
                const float *vel = x->obstacle_velocity + at * d + i;
                _mm256_storeu_ps(&o[j][i][0], _mm256_i32gather_ps(pos, value_lo, 4));
                _mm256_storeu_ps(&o[j][i][8], _mm256_i32gather_ps(pos, value_hi, 4));
                _mm256_storeu_ps(&ov[j][i][0], _mm256_i32gather_ps(vel, value_lo, 4));
                _mm256_storeu_ps(&ov[j][i][8], _mm256_i32gather_ps(vel, value_hi, 4));
            }
            const float *radius = x->obstacle_radius + at;
            _mm256_storeu_ps(&radius_of[j][0], _mm256_i32gather_ps(radius, slot_lo, 4));
            _mm256_storeu_ps(&radius_of[j][8], _mm256_i32gather_ps(radius, slot_hi, 4));
            for (int l = 0; l < LANES; l++)
                real_of[j][l] = x->obstacle_mask[at + lane_slots[l]] != 0;
        }
#else
        for (int j = 0; j < slots; j++) {
            const int64_t at = e0 * m + j0 + j;
            for (int l = 0; l < LANES; l++) {
                for (int i = 0; i < d; i++) {
                    o[j][i][l] = x->obstacle_position[(at + lane_slots[l]) * d + i];
                    ov[j][i][l] = x->obstacle_velocity[(at + lane_slots[l]) * d + i];
                }
                radius_of[j][l] = x->obstacle_radius[at + lane_slots[l]];
                real_of[j][l] = x->obstacle_mask[at + lane_slots[l]] != 0;
            }
        }
#endif
        if (d == 3)
            for (int j = 0; j < slots; j++)
                for (int l = 0; l < LANES; l++)
                    zmul_of[j][l] = (x->planar != NULL &&
                                     x->planar[e0 * m + j0 + j + lane_slots[l]])
                                        ? 0.0f
                                        : 1.0f;
        for (int j = 0; j < slots; j++) {
            const int slot = j0 + j;
#pragma GCC ivdep /* the lanes are independent: no runtime aliasing checks */
            for (int l = 0; l < LANES; l++) { /* barrier_rows() now and at the next state */
                float dist_sq = 0.0f, gap_sq = 0.0f, dist1_sq = 0.0f, gap1_sq = 0.0f;
                for (int i = 0; i < d; i++) {
                    float r = B->p[i][l] - o[j][i][l], w = B->v[i][l] - ov[j][i][l];
                    float o1 = o[j][i][l] + ov[j][i][l] * c->dt;
                    float r1 = B->p1[i][l] - o1, w1 = B->v1[i][l] - ov[j][i][l];
                    if (d == 3 && i == 2) { /* planar slots: no vertical component */
                        const float z = zmul_of[j][l];
                        r = r * z;
                        w = w * z;
                        r1 = r1 * z;
                        w1 = w1 * z;
                    }
                    float q = r + braking_offset(r, w, c);
                    float off1 = braking_offset(r1, w1, c);
                    float q1 = r1 + off1;
                    dist_sq = dist_sq + r * r;
                    gap_sq = gap_sq + q * q;
                    dist1_sq = dist1_sq + r1 * r1;
                    gap1_sq = gap1_sq + q1 * q1;
                    B->rel[slot * d + i][l] = r1;
                    B->w[slot * d + i][l] = w1;
                    B->off[slot * d + i][l] = off1;
                }
                float rad = radius_of[j][l], gap_len1 = sqrtf(gap1_sq);
                int real = real_of[j][l];
                float hard = dist_sq - rad * rad, hard1 = dist1_sq - rad * rad;
                float soft = sqrtf(gap_sq) - rad - 1e-3f, soft1 = gap_len1 - rad - 1e-3f;
                B->gap_len[slot][l] = gap_len1;
                B->h0[slot][l] = real ? hard : INFINITY;
                B->h0[half + slot][l] = real ? soft : INFINITY;
                B->h1[slot][l] = real ? hard1 : INFINITY;
                B->h1[half + slot][l] = real ? soft1 : INFINITY;
                pass[l] &= ((hard1 >= keep * hard) & (soft1 >= keep * soft)) | !real;
                B->hard[l] = real ? min_f(B->hard[l], hard1) : B->hard[l];
                B->soft[l] = real ? min_f(B->soft[l], soft1) : B->soft[l];
            }
        }
    }
    for (int i = 0; i < d; i++)
#pragma GCC ivdep
        for (int l = 0; l < LANES; l++) { /* the walls */
            float p = B->p[i][l], v = B->v[i][l], p1 = B->p1[i][l], v1 = B->v1[i][l];
            float to_high = B->high[i][l] - p, to_low = p - B->low[i][l];
            float to_high1 = B->high[i][l] - p1, to_low1 = p1 - B->low[i][l];
            float soft_high = to_high - braking_distance(max_f(v, 0.0f), c) - 1e-3f;
            float soft_low = to_low - braking_distance(max_f(-v, 0.0f), c) - 1e-3f;
            float soft_high1 = to_high1 - braking_distance(max_f(v1, 0.0f), c) - 1e-3f;
            float soft_low1 = to_low1 - braking_distance(max_f(-v1, 0.0f), c) - 1e-3f;
            B->h0[m + i][l] = to_high;
            B->h0[m + d + i][l] = to_low;
            B->h0[half + m + i][l] = soft_high;
            B->h0[half + m + d + i][l] = soft_low;
            B->h1[m + i][l] = to_high1;
            B->h1[m + d + i][l] = to_low1;
            B->h1[half + m + i][l] = soft_high1;
            B->h1[half + m + d + i][l] = soft_low1;
            pass[l] &= (to_high1 >= keep * to_high) & (to_low1 >= keep * to_low) &
                       (soft_high1 >= keep * soft_high) & (soft_low1 >= keep * soft_low);
            B->hard[l] = min_f(min_f(B->hard[l], to_high1), to_low1);
            B->soft[l] = min_f(min_f(B->soft[l], soft_high1), soft_low1);
        }
    for (int l = 0; l < LANES; l++)
        B->accepted[l] = B->valid[l] & B->finite[l] & B->in_box[l] & pass[l];
}

/* screen_block for one obstacle in the plane and a whole block of envs: the same values, with
 * only what the queued correction reads kept (it computes the rows again, across lanes). The
 * inputs are first copied into lanes (loops that vectorise as deinterleaving loads), then
 * screened in one loop. */
static inline INLINE void screen_one(const Consts *c, const Batch *x, int64_t e0, Block *B) {
    const float keep = c->keep;
    const float *position = x->position + e0 * 2, *velocity = x->velocity + e0 * 2;
    const float *nominal = x->nominal + e0 * 2, *obstacle = x->obstacle_position + e0 * 2;
    const float *obstacle_velocity = x->obstacle_velocity + e0 * 2;
    const float *radius = x->obstacle_radius + e0;
    const uint8_t *mask = x->obstacle_mask + e0;
    float(*o)[LANES] = B->o, (*ov)[LANES] = B->ov;
    int *real = B->real;
    for (int l = 0; l < LANES; l++)
        for (int i = 0; i < 2; i++) {
            B->p[i][l] = position[2 * l + i];
            B->v[i][l] = velocity[2 * l + i];
            B->u[i][l] = nominal[2 * l + i];
            o[i][l] = obstacle[2 * l + i];
            ov[i][l] = obstacle_velocity[2 * l + i];
        }
    if (x->arena_stride == 0)
        for (int i = 0; i < 2; i++)
            for (int l = 0; l < LANES; l++) {
                B->low[i][l] = x->arena_low[i];
                B->high[i][l] = x->arena_high[i];
            }
    else
        for (int l = 0; l < LANES; l++)
            for (int i = 0; i < 2; i++) {
                B->low[i][l] = x->arena_low[(e0 + l) * 2 + i];
                B->high[i][l] = x->arena_high[(e0 + l) * 2 + i];
            }
#ifdef __AVX2__
    for (int l = 0; l < LANES; l += 8) { /* (GCC widens these bytes one at a time) */
        const __m256i bytes = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i *)&mask[l]));
        const __m256i is_zero = _mm256_cmpeq_epi32(bytes, _mm256_setzero_si256());
        _mm256_storeu_si256((__m256i *)&real[l], _mm256_andnot_si256(is_zero, _mm256_set1_epi32(1)));
    }
#else
    for (int l = 0; l < LANES; l++) real[l] = mask[l] != 0;
#endif
    for (int l = 0; l < LANES; l++) B->radius[l] = radius[l];
#pragma GCC ivdep
    for (int l = 0; l < LANES; l++) {
        uint32_t special = 0, nominal_special = 0;
        int in_box = 1, pass = 1;
        float dist_sq = 0.0f, gap_sq = 0.0f, dist1_sq = 0.0f, gap1_sq = 0.0f;
        float p1[2], v1[2];
        for (int i = 0; i < 2; i++) {
            float p = B->p[i][l], v = B->v[i][l], u = B->u[i][l];
            special |= is_special(p) | is_special(v) | is_special(o[i][l]) |
                       is_special(ov[i][l]) | is_special(B->low[i][l]) |
                       is_special(B->high[i][l]);
            nominal_special |= is_special(u);
            in_box &= fabsf(u) <= c->a;
            p1[i] = p + v * c->dt + u * c->half_dt2;
            v1[i] = v + u * c->dt;
            float r = p - o[i][l], w = v - ov[i][l];
            float q = r + braking_offset(r, w, c);
            float o1 = o[i][l] + ov[i][l] * c->dt;
            float r1 = p1[i] - o1, w1 = v1[i] - ov[i][l];
            float q1 = r1 + braking_offset(r1, w1, c);
            dist_sq = dist_sq + r * r;
            gap_sq = gap_sq + q * q;
            dist1_sq = dist1_sq + r1 * r1;
            gap1_sq = gap1_sq + q1 * q1;
        }
        float rad = radius[l];
        special |= is_special(rad) | !(rad >= 0.0f);
        float hard = dist_sq - rad * rad, hard1 = dist1_sq - rad * rad;
        float soft = sqrtf(gap_sq) - rad - 1e-3f, soft1 = sqrtf(gap1_sq) - rad - 1e-3f;
        pass &= ((hard1 >= keep * hard) & (soft1 >= keep * soft)) | !real[l];
        float lo_h = real[l] ? min_f(INFINITY, hard1) : INFINITY;
        float lo_s = real[l] ? min_f(INFINITY, soft1) : INFINITY;
        for (int i = 0; i < 2; i++) { /* the walls */
            float p = B->p[i][l], v = B->v[i][l], low = B->low[i][l], high = B->high[i][l];
            float to_high = high - p, to_low = p - low;
            float to_high1 = high - p1[i], to_low1 = p1[i] - low;
            float soft_high = to_high - braking_distance(max_f(v, 0.0f), c) - 1e-3f;
            float soft_low = to_low - braking_distance(max_f(-v, 0.0f), c) - 1e-3f;
            float soft_high1 = to_high1 - braking_distance(max_f(v1[i], 0.0f), c) - 1e-3f;
            float soft_low1 = to_low1 - braking_distance(max_f(-v1[i], 0.0f), c) - 1e-3f;
            pass &= (to_high1 >= keep * to_high) & (to_low1 >= keep * to_low) &
                    (soft_high1 >= keep * soft_high) & (soft_low1 >= keep * soft_low);
            lo_h = min_f(min_f(lo_h, to_high1), to_low1);
            lo_s = min_f(min_f(lo_s, soft_high1), soft_low1);
        }
        B->valid[l] = !special;
        B->finite[l] = !nominal_special;
        B->in_box[l] = in_box;
        B->hard[l] = lo_h;
        B->soft[l] = lo_s;
        B->accepted[l] = (!special) & (!nominal_special) & in_box & pass;
    }
}

/* ---- steps 3-4 for env e, lane l of its screened block: its nominal was not accepted ---- */
static inline INLINE void correct_env(const Consts *cp, const int d, const int m, const Batch *x,
                                      int64_t e, const Block *B, int l) {
    const Consts c = *cp;
    const int half = m + 2 * d, rows = 2 * half;
    const float *p = x->position + e * d, *v = x->velocity + e * d;
    const float *o = x->obstacle_position + e * m * d, *ov = x->obstacle_velocity + e * m * d;
    const float *radius = x->obstacle_radius + e * m, *low = x->arena_low + e * x->arena_stride;
    const float *high = x->arena_high + e * x->arena_stride, *nom = x->nominal + e * d;
    const uint8_t *mask = x->obstacle_mask + e * m;
    float *act = x->action_out + e * d;

    float h0[MAX_ROWS], h1[MAX_ROWS], G[MAX_ROWS * MAX_DIM], b[MAX_ROWS];
    float target[MAX_DIM], u_lin[MAX_DIM], brake[MAX_DIM];
    float p1[MAX_DIM], v1[MAX_DIM], o1[MAX_SLOTS * MAX_DIM];
    uint8_t real[MAX_ROWS], qp_rows[MAX_ROWS];
    float pad[MAX_SLOTS], zmul[MAX_SLOTS];
    Parts parts;
    for (int j = 0; j < m; j++) {
        real[j] = real[half + j] = mask[j] != 0;
        pad[j] = mask[j] ? 0.0f : INFINITY;
        zmul[j] = (d == 3 && x->planar != NULL && x->planar[e * m + j]) ? 0.0f : 1.0f;
    }
    for (int k = m; k < half; k++) real[k] = real[half + k] = 1; /* the walls */
    for (int k = 0; k < rows; k++) {
        h0[k] = B->h0[k][l];
        h1[k] = B->h1[k][l];
    }
    for (int k = 0; k < m * d; k++) {
        parts.rel[k] = B->rel[k][l];
        parts.w[k] = B->w[k][l];
        parts.off[k] = B->off[k][l];
    }
    for (int j = 0; j < m; j++) parts.gap_len[j] = B->gap_len[j][l];
    const int finite = B->finite[l], in_box = B->in_box[l];
    int accepted = 0;
    for (int i = 0; i < d; i++) {
        target[i] = finite ? nom[i] : 0.0f;
        u_lin[i] = min_f(max_f(target[i], -c.a), c.a);
        brake[i] = min_f(max_f(-v[i] / c.dt, -c.a), c.a);
    }

    /* 3. QP, verify, refine: each pass linearises at u_lin, whose exact next-state rows
     * h1 (the screen's, for the nominal) verify it when it is a QP answer */
    if (finite) {
        int candidate = 0, at_brake = 0;
        double u0[MAX_DIM], u[MAX_DIM];
        for (int i = 0; i < d; i++) u0[i] = (double)target[i];
        if (!in_box) {
            step(&c, d, m, p, v, o, ov, u_lin, p1, v1, o1);
            barrier_rows(&c, d, m, p1, v1, o1, ov, radius, pad, zmul, low, high, h1, &parts);
        }
        for (int pass = 0; pass <= c.passes; pass++) {
            if (candidate) {
                int ok = 1;
                for (int k = 0; k < rows; k++) ok &= h1[k] >= min_f(h0[k], 0.0f);
                if (ok) {
                    accepted = 1;
                    break;
                }
            }
            if (pass == c.passes) break;
            linearise(&c, d, m, p, v, low, high, &parts, real, u_lin, h0, h1, G, b, qp_rows);
            if (solve_box_qp(&c, d, rows, u0, G, b, qp_rows, u)) {
                for (int i = 0; i < d; i++)
                    u_lin[i] = min_f(max_f((float)u[i], -c.a), c.a);
                candidate = 1;
            } else if (!at_brake) {
                for (int i = 0; i < d; i++) u_lin[i] = brake[i];
                at_brake = 1;
                candidate = 0;
            } else {
                break;
            }
            step(&c, d, m, p, v, o, ov, u_lin, p1, v1, o1);
            barrier_rows(&c, d, m, p1, v1, o1, ov, radius, pad, zmul, low, high, h1, &parts);
        }
        if (accepted)
            for (int i = 0; i < d; i++) target[i] = u_lin[i];
    }
    /* 4. the backup */
    if (!accepted) {
        for (int i = 0; i < d; i++) target[i] = brake[i];
        step(&c, d, m, p, v, o, ov, brake, p1, v1, o1);
        barrier_rows(&c, d, m, p1, v1, o1, ov, radius, pad, zmul, low, high, h1, &parts);
    }
    next_minima(half, h1, &x->hard_out[e], &x->soft_out[e]);
    int changed = !finite;
    for (int i = 0; i < d; i++) {
        act[i] = target[i];
        if (act[i] != nom[i]) changed = 1;
    }
    x->intervened_out[e] = (uint8_t)changed;
    x->fallback_out[e] = (uint8_t)!accepted;
}

/* ---- steps 3-4 for one obstacle in the plane (or only the first slot in use), QLANES
 * corrected envs at once ----
 * The corrected envs of consecutive blocks are queued, and their corrections run across lanes
 * too: correct_env's passes with each branch a select, its QP (solve_box_qp and
 * incremental_2d for the at most two rows that are not bounds of the box) with each row's work
 * done in every lane of a vector where one lane needs it. Every operation is correct_env's, in
 * its order (the order of mins and maxes aside, which does not change them), so
 * the answers are its answers bit for bit. Rows: 0 the obstacle's hard one, 1-2 the upper
 * walls', 3-4 the lower walls', then 5-9 the soft ones likewise. */
#define QLANES 16
#define QROWS 10

/* Queued envs: their inputs and where their correction stands. correct_lanes takes the first
 * QLANES (the lanes beyond count: copies of the last, whose answers are not written); the
 * rest of the capacity takes what arrives past them before the next flush (and the vector
 * compactions' writes, up to 8 entries past count). */
#define QCAP (2 * QLANES)
typedef struct {
    int64_t env[QCAP];
    int count;
    float p[2][QCAP], v[2][QCAP], o[2][QCAP], ov[2][QCAP], radius[QCAP];
    float low[2][QCAP], high[2][QCAP], nominal[2][QCAP];
    float u_lin[2][QCAP]; /* the later stage: where its first pass linearises */
    int real[QCAP], finite[QCAP], candidate[QCAP], at_brake[QCAP];
} Queue;

static inline INLINE void copy_lane(Queue *to, int n, const Queue *from, int l) {
    to->env[n] = from->env[l];
    for (int i = 0; i < 2; i++) {
        to->p[i][n] = from->p[i][l];
        to->v[i][n] = from->v[i][l];
        to->o[i][n] = from->o[i][l];
        to->ov[i][n] = from->ov[i][l];
        to->low[i][n] = from->low[i][l];
        to->high[i][n] = from->high[i][l];
        to->nominal[i][n] = from->nominal[i][l];
        to->u_lin[i][n] = from->u_lin[i][l];
    }
    to->radius[n] = from->radius[l];
    to->real[n] = from->real[l];
    to->finite[n] = from->finite[l];
    to->candidate[n] = from->candidate[l];
    to->at_brake[n] = from->at_brake[l];
}

/* Barrier rows (and the linearisation's parts) at one state of every lane. */
typedef struct {
    float h[QROWS][QLANES], rel[2][QLANES], w[2][QLANES], off[2][QLANES], gap_len[QLANES];
} LaneRows;

/* barrier_rows for every lane into h: at the queued states (u NULL), or at their next states
 * under u (step()'s arithmetic), then with the linearisation's parts too (R). */
static inline INLINE void lane_rows(const Consts *c, const Queue *q, const float (*u)[QLANES],
                                    float (*h)[QLANES], LaneRows *R) {
#pragma GCC ivdep
    for (int l = 0; l < QLANES; l++) {
        float dist_sq = 0.0f, gap_sq = 0.0f;
        for (int i = 0; i < 2; i++) {
            float p = q->p[i][l], v = q->v[i][l], o = q->o[i][l];
            if (u) {
                p = p + v * c->dt + u[i][l] * c->half_dt2;
                v = v + u[i][l] * c->dt;
                o = o + q->ov[i][l] * c->dt;
            }
            float r = p - o, w = v - q->ov[i][l];
            float off = braking_offset(r, w, c);
            float gap = r + off;
            dist_sq = dist_sq + r * r;
            gap_sq = gap_sq + gap * gap;
            if (R) {
                R->rel[i][l] = r;
                R->w[i][l] = w;
                R->off[i][l] = off;
            }
            float to_high = q->high[i][l] - p, to_low = p - q->low[i][l];
            h[1 + i][l] = to_high;
            h[3 + i][l] = to_low;
            h[6 + i][l] = to_high - braking_distance(max_f(v, 0.0f), c) - 1e-3f;
            h[8 + i][l] = to_low - braking_distance(max_f(-v, 0.0f), c) - 1e-3f;
        }
        float rad = q->radius[l], gap_len = sqrtf(gap_sq);
        if (R) R->gap_len[l] = gap_len;
        h[0][l] = q->real[l] ? dist_sq - rad * rad : INFINITY;
        h[5][l] = q->real[l] ? gap_len - rad - 1e-3f : INFINITY;
    }
}

/* The QP in double, 4 lanes to a vector (GCC's vector extensions: AVX registers where the
 * build has them, pairs of SSE2 ones otherwise; the same arithmetic either way). Comparisons
 * give masks of all ones or zeros; select, min and max are min_d's and max_d's (a NaN in y
 * leaves x). */
typedef double v4d __attribute__((vector_size(32)));
typedef int64_t v4i __attribute__((vector_size(32)));
typedef float v4f __attribute__((vector_size(16)));
typedef int32_t v4s __attribute__((vector_size(16)));

#ifdef __AVX__
static inline INLINE v4d select_d(v4i mask, v4d x, v4d y) {
    return _mm256_blendv_pd(y, x, (__m256d)mask);
}
/* vminpd a, b is a < b ? a : b, vmaxpd a > b ? a : b */
static inline INLINE v4d min_v(v4d x, v4d y) { return _mm256_min_pd(y, x); }
static inline INLINE v4d max_v(v4d x, v4d y) { return _mm256_max_pd(y, x); }
#else
static inline INLINE v4d select_d(v4i mask, v4d x, v4d y) {
    return (v4d)(((v4i)x & mask) | ((v4i)y & ~mask));
}
static inline INLINE v4d min_v(v4d x, v4d y) { return select_d(y < x, y, x); }
static inline INLINE v4d max_v(v4d x, v4d y) { return select_d(y > x, y, x); }
#endif
static inline INLINE int any_v(v4i mask) { /* some lane's mask is set */
#ifdef __AVX__
    return _mm256_movemask_pd((__m256d)mask) != 0;
#else
    return (mask[0] | mask[1] | mask[2] | mask[3]) != 0;
#endif
}
static inline INLINE v4d abs_v(v4d x) { return (v4d)((v4i)x & INT64_MAX); }
static inline INLINE v4d sqrt_v(v4d x) {
#ifdef __AVX__
    return _mm256_sqrt_pd(x);
#else
    return (v4d){sqrt(x[0]), sqrt(x[1]), sqrt(x[2]), sqrt(x[3])};
#endif
}
/* (GCC 12 converts vector extensions' 4 floats through memory, 2 at a time) */
static inline INLINE v4d load_f(const float *x) { /* 4 floats as doubles */
#ifdef __AVX__
    return _mm256_cvtps_pd(_mm_loadu_ps(x));
#else
    v4f f;
    memcpy(&f, x, sizeof f);
    return __builtin_convertvector(f, v4d);
#endif
}
static inline INLINE v4i load_flags(const int *x) { /* 4 masks (0 or -1), widened */
#ifdef __AVX2__
    return (v4i)_mm256_cvtepi32_epi64(_mm_loadu_si128((const __m128i *)x));
#else
    v4s f;
    memcpy(&f, x, sizeof f);
    return __builtin_convertvector(f, v4i);
#endif
}
static inline INLINE v4d load_d(const double *x) {
    v4d v;
    memcpy(&v, x, sizeof v);
    return v;
}

/* One side of incremental_2d's interval on the line: narrow() for 4 lanes. */
static inline INLINE void narrow_v(v4i use, v4d slope, v4d need, v4d *lo, v4d *hi) {
    v4d bound = need / slope;
    use &= ~(abs_v(slope) <= 1e-12);
    *lo = select_d(use & (slope > 0), max_v(*lo, bound), *lo);
    *hi = select_d(use & ~(slope > 0), min_v(*hi, bound), *hi);
}

/* linearise at u_lin, then solve_box_qp: feasible[l] and u[l] (u0 where u0 is feasible). */
static inline INLINE void lane_qp(const Consts *c, const Queue *q, const float (*h0)[QLANES],
                                  const LaneRows *R, const float (*u_lin)[QLANES],
                                  const double (*u0)[QLANES], int *feasible,
                                  double (*u)[QLANES]) {
    const double a = c->a64, tol = c->tol;
    /* G: the obstacle's rows (0 and 5). b: -inf for a row that is not one of the QP's
     * candidates: as a bound of the box it then bounds nothing, and an obstacle row with it
     * is neither infeasible nor kept (the candidates' b is never -inf: -inf <= any bound). */
    float G[2][2][QLANES], b[QROWS][QLANES];
    int near_wall[QLANES]; /* mask: a wall's hard row is a candidate */
#pragma GCC ivdep
    for (int l = 0; l < QLANES; l++) {
        float inv_norm = 1.0f / max_f(R->gap_len[l], 1e-12f);
        for (int i = 0; i < 2; i++) {
            float rel = R->rel[i][l], off = R->off[i][l];
            G[0][i][l] = c->dt2 * rel;
            int at_reach = (off != 0.0f) && (off != -rel);
            float slope = c->half_dt2 +
                          (at_reach ? c->dt * (fabsf(R->w[i][l]) * c->inv_a + c->half_dt) : 0.0f);
            G[1][i][l] = (rel + off) * inv_norm * slope;
        }
        for (int s = 0; s < 2; s++) { /* rows 0 and 5 */
            const int k = 5 * s;
            float gu = 0.0f, box_min = 0.0f;
            for (int i = 0; i < 2; i++) {
                gu = gu + G[s][i][l] * u_lin[i][l];
                box_min = box_min - c->a * fabsf(G[s][i][l]);
            }
            float h1 = R->h[k][l];
            float tighten = c->tighten * (1.0f + fabsf(h1));
            float row = c->keep * h0[k][l] - h1 + tighten + gu;
            b[k][l] = q->real[l] & !(row <= box_min * (1.0f + 1e-5f)) ? row : -INFINITY;
        }
        int near = 0;
        for (int k = 1; k < 5; k++) { /* G: -half_dt2 (upper walls) or half_dt2 on one axis */
            const int i = (k - 1) % 2;
            const float g = k < 3 ? -c->half_dt2 : c->half_dt2;
            /* linearise's sums over both axes, the other axis's coefficient 0 */
            float gu = i == 0 ? (0.0f + g * u_lin[0][l]) + 0.0f * u_lin[1][l]
                              : (0.0f + 0.0f * u_lin[0][l]) + g * u_lin[1][l];
            float box_min = 0.0f - c->a * fabsf(g);
            float h1 = R->h[k][l];
            float tighten = c->tighten * (1.0f + fabsf(h1));
            float row = c->keep * h0[k][l] - h1 + tighten + gu;
            int candidate = !(row <= box_min * (1.0f + 1e-5f));
            b[k][l] = candidate ? row : -INFINITY;
            near |= candidate;
        }
        near_wall[l] = -near;
        for (int i = 0; i < 2; i++) {
            const int k_high = 6 + i, k_low = 8 + i;
            float p = q->p[i][l], v = q->v[i][l];
            float target_high = c->keep * h0[k_high][l] + c->tighten * (1.0f + fabsf(R->h[k_high][l]));
            float target_low = c->keep * h0[k_low][l] + c->tighten * (1.0f + fabsf(R->h[k_low][l]));
            float high = -wall_soft_limit(c, q->high[i][l] - p - 1e-3f - target_high, v);
            float low = -wall_soft_limit(c, p - q->low[i][l] - 1e-3f - target_low, -v);
            b[k_high][l] = !(high <= -c->a * (1.0f + 1e-5f)) ? high : -INFINITY;
            b[k_low][l] = !(low <= -c->a * (1.0f + 1e-5f)) ? low : -INFINITY;
        }
    }
    /* solve_box_qp, then incremental_2d over the rows it keeps (the obstacle's, when they
     * are not bounds of the box), in order */
    for (int l = 0; l < QLANES; l += 4) {
        const v4d u0x = load_d(&u0[0][l]), u0y = load_d(&u0[1][l]);
        v4i bad = {0, 0, 0, 0}, u0_ok = ~bad;
        v4d lo0 = -a + (v4d){0, 0, 0, 0}, lo1 = lo0, hi0 = -lo0, hi1 = hi0;
        v4d gx[2], gy[2], rhs_n[2];
        v4i pushed[2];
        for (int s = 0; s < 2; s++) { /* rows 0 and 5 */
            const int k = 5 * s;
            const v4d r0 = load_f(&G[s][0][l]), r1 = load_f(&G[s][1][l]), rhs = load_f(&b[k][l]);
            const v4d norm_sq = 0.0 + r0 * r0 + r1 * r1;
            const v4d box_min = 0.0 - a * abs_v(r0) - a * abs_v(r1);
            const v4i nz0 = r0 != 0.0, nz1 = r1 != 0.0;
            bad |= ~nz0 & ~nz1 & ~(rhs <= 0.0);
            /* one nonzero: a bound on its axis */
            const v4i one = (nz0 ^ nz1) & (rhs > -INFINITY);
            if (any_v(one)) { /* the divisions only where a lane needs them, here and below */
                const v4d along = select_d(nz1, r1, r0), bound = rhs / along;
                const v4i up = along > 0.0;
                lo0 = select_d(one & ~nz1 & up, max_v(lo0, bound), lo0);
                hi0 = select_d(one & ~nz1 & ~up, min_v(hi0, bound), hi0);
                lo1 = select_d(one & nz1 & up, max_v(lo1, bound), lo1);
                hi1 = select_d(one & nz1 & ~up, min_v(hi1, bound), hi1);
            }
            /* two: normalised, unless the whole box satisfies it */
            pushed[s] = nz0 & nz1 & (box_min < rhs);
            const v4d inv = 1.0 / sqrt_v(norm_sq);
            gx[s] = r0 * inv;
            gy[s] = r1 * inv;
            rhs_n[s] = rhs * inv;
            const v4d lhs = 0.0 + gx[s] * u0x + gy[s] * u0y;
            u0_ok &= ~(pushed[s] & ~(lhs >= rhs_n[s] - tol));
        }
        /* the walls' hard rows: -+half_dt2 u_i >= b; their soft rows: -+u_i >= b */
        const double g = (double)c->half_dt2;
        if (any_v(load_flags(&near_wall[l]))) {
            hi0 = min_v(hi0, load_f(&b[1][l]) / -g);
            hi1 = min_v(hi1, load_f(&b[2][l]) / -g);
            lo0 = max_v(lo0, load_f(&b[3][l]) / g);
            lo1 = max_v(lo1, load_f(&b[4][l]) / g);
        }
        hi0 = min_v(hi0, -load_f(&b[6][l]));
        hi1 = min_v(hi1, -load_f(&b[7][l]));
        lo0 = max_v(lo0, load_f(&b[8][l]));
        lo1 = max_v(lo1, load_f(&b[9][l]));
        bad |= ~(lo0 <= hi0 + tol) | ~(lo1 <= hi1 + tol);
        u0_ok &= (u0x >= lo0 - tol) & (u0x <= hi0 + tol) & (u0y >= lo1 - tol) & (u0y <= hi1 + tol);
        v4d ux = min_v(max_v(u0x, lo0), hi0), uy = min_v(max_v(u0y, lo1), hi1);
        v4i stuck = {0, 0, 0, 0};
        for (int j = 0; j < 2; j++) {
            const v4d nx = gx[j], ny = gy[j], bj = rhs_n[j];
            const v4d violation = bj - (nx * ux + ny * uy);
            const v4i active = pushed[j] & (violation > 0.0);
            if (!any_v(active)) continue;
            const v4d fx = nx * bj, fy = ny * bj, ax = -ny, ay = nx;
            const v4d t0 = ax * (u0x - fx) + ay * (u0y - fy);
            v4d t_lo = -INFINITY + (v4d){0, 0, 0, 0}, t_hi = -t_lo;
            const v4i earlier = j == 1 ? pushed[0] : (v4i){0, 0, 0, 0};
            const v4d e_slope = gx[0] * ax + gy[0] * ay;
            const v4d e_need = rhs_n[0] - (gx[0] * fx + gy[0] * fy);
            if (j == 1) narrow_v(earlier, e_slope, e_need, &t_lo, &t_hi);
            const v4d box_slope[4] = {ax, ay, -ax, -ay};
            const v4d box_need[4] = {lo0 - fx, lo1 - fy, fx - hi0, fy - hi1};
            for (int i = 0; i < 4; i++) narrow_v(~(v4i){0, 0, 0, 0}, box_slope[i], box_need[i], &t_lo, &t_hi);
            const v4d t = select_d(t_lo <= t_hi, min_v(max_v(t0, t_lo), t_hi), 0.5 * (t_lo + t_hi));
            v4i fits = ~earlier | (e_slope * t >= e_need - tol);
            for (int i = 0; i < 4; i++) fits &= box_slope[i] * t >= box_need[i] - tol;
            stuck |= active & ~fits & ~(violation <= tol);
            const v4i move = active & fits;
            ux = select_d(move, fx + t * ax, ux);
            uy = select_d(move, fy + t * ay, uy);
        }
        const v4i ok = ~bad & (u0_ok | ~stuck);
        const v4d sx = select_d(u0_ok, u0x, ux), sy = select_d(u0_ok, u0y, uy);
        const v4s flags = __builtin_convertvector(ok & 1, v4s);
        memcpy(&feasible[l], &flags, sizeof flags);
        memcpy(&u[0][l], &sx, sizeof sx);
        memcpy(&u[1][l], &sy, sizeof sy);
    }
}

#ifdef __AVX2__
/* For each 8-bit mask, the positions of its set bits, packed first: a permutation that
 * compresses the lanes a mask selects (filled when the library loads). */
static int32_t compress_lanes[256][8];

__attribute__((constructor)) static void fill_compress_lanes(void) {
    for (int mask = 0; mask < 256; mask++) {
        int n = 0;
        for (int l = 0; l < 8; l++)
            if (mask >> l & 1) compress_lanes[mask][n++] = l;
        while (n < 8) compress_lanes[mask][n++] = 0;
    }
}

/* The lanes (of 8 from `from`) selected by mask, packed at `to`; 8 values are written. */
static inline INLINE void compress_f(float *to, const float *from, __m256i order) {
    _mm256_storeu_ps(to, _mm256_permutevar8x32_ps(_mm256_loadu_ps(from), order));
}
static inline INLINE void compress_i(int *to, const int *from, __m256i order) {
    _mm256_storeu_si256((__m256i *)to, _mm256_permutevar8x32_epi32(
                                           _mm256_loadu_si256((const __m256i *)from), order));
}
#endif

/* correct_env for the first QLANES queued envs, across lanes, from pass 0 (later given) or
 * from pass 1 (the later stage: later NULL). Nearly every group of 16 has some env that needs
 * a second QP, and a quarter of them do: after pass 0 those move on to `later`, so that the
 * second pass runs on full lanes. Writes the outputs of the envs it finishes. */
static inline INLINE void correct_lanes(const Consts *cp, const Batch *x, const Queue *q,
                                        Queue *later) {
    const Consts c = *cp;
    float h0[QROWS][QLANES], target[2][QLANES], u_lin[2][QLANES], brake[2][QLANES];
    float hard[QLANES], soft[QLANES];
    double u0[2][QLANES], u[2][QLANES];
    int done[QLANES], accepted[QLANES], candidate[QLANES], at_brake[QLANES], feasible[QLANES];
    int moved[QLANES];
    LaneRows R;
    lane_rows(&c, q, NULL, h0, NULL);
    /* loops of one element type each: they vectorise well */
    for (int i = 0; i < 2; i++)
        for (int l = 0; l < QLANES; l++) {
            target[i][l] = q->finite[l] ? q->nominal[i][l] : 0.0f;
            u_lin[i][l] = later ? min_f(max_f(target[i][l], -c.a), c.a) : q->u_lin[i][l];
            brake[i][l] = min_f(max_f(-q->v[i][l] / c.dt, -c.a), c.a);
        }
    for (int i = 0; i < 2; i++)
        for (int l = 0; l < QLANES; l++) u0[i][l] = (double)target[i][l];
    int pending = 0; /* lanes not done */
    for (int l = 0; l < QLANES; l++) {
        done[l] = !q->finite[l];
        pending += q->finite[l];
        candidate[l] = later ? 0 : q->candidate[l];
        at_brake[l] = later ? 0 : q->at_brake[l];
        accepted[l] = moved[l] = 0;
    }
    for (int l = 0; l < QLANES; l++) hard[l] = soft[l] = INFINITY;
    lane_rows(&c, q, u_lin, R.h, &R);
    const int first = later ? 0 : 1;
    for (int pass = first; pass <= c.passes; pass++) {
        /* A verified candidate is executed. No lane has one at the first pass: pass 0 has
         * no QP answer yet, and the later stage gets the lanes whose check at pass 1 failed
         * (their rows recomputed here are the same values). */
        int remaining = 0;
        if (pass > first) {
#pragma GCC ivdep
            for (int l = 0; l < QLANES; l++) {
                int ok = 1;
                for (int k = 0; k < QROWS; k++) ok &= R.h[k][l] >= min_f(h0[k][l], 0.0f);
                const int now = (!done[l]) & candidate[l] & ok;
                float lo_h = INFINITY, lo_s = INFINITY;
                for (int k = 0; k < QROWS / 2; k++) {
                    lo_h = min_f(lo_h, R.h[k][l]);
                    lo_s = min_f(lo_s, R.h[QROWS / 2 + k][l]);
                }
                hard[l] = now ? lo_h : hard[l];
                soft[l] = now ? lo_s : soft[l];
                for (int i = 0; i < 2; i++) target[i][l] = now ? u_lin[i][l] : target[i][l];
                accepted[l] |= now;
                done[l] |= now;
                remaining += !done[l];
            }
        } else {
            remaining = pending;
        }
        if (pass == c.passes || remaining == 0) break;
        if (later && pass == 1) { /* the rest go on in the later stage */
            for (int l = 0; l < QLANES; l++) moved[l] = (!done[l]) & (l < q->count);
#ifdef __AVX2__
            for (int h = 0; h < QLANES; h += 8) {
                const __m256i moving = _mm256_loadu_si256((const __m256i *)&moved[h]);
                const int mask = 0xff ^ _mm256_movemask_ps(_mm256_castsi256_ps(
                                            _mm256_cmpeq_epi32(moving, _mm256_setzero_si256())));
                const __m256i order = _mm256_loadu_si256((const __m256i *)compress_lanes[mask]);
                const int n = later->count, count = __builtin_popcount((unsigned)mask);
                for (int i = 0; i < 2; i++) {
                    compress_f(&later->p[i][n], &q->p[i][h], order);
                    compress_f(&later->v[i][n], &q->v[i][h], order);
                    compress_f(&later->o[i][n], &q->o[i][h], order);
                    compress_f(&later->ov[i][n], &q->ov[i][h], order);
                    compress_f(&later->low[i][n], &q->low[i][h], order);
                    compress_f(&later->high[i][n], &q->high[i][h], order);
                    compress_f(&later->nominal[i][n], &q->nominal[i][h], order);
                    compress_f(&later->u_lin[i][n], &u_lin[i][h], order);
                }
                compress_f(&later->radius[n], &q->radius[h], order);
                compress_i(&later->real[n], &q->real[h], order);
                compress_i(&later->finite[n], &q->finite[h], order);
                compress_i(&later->candidate[n], &candidate[h], order);
                compress_i(&later->at_brake[n], &at_brake[h], order);
                for (int k = 0; k < count; k++) later->env[n + k] = q->env[h + compress_lanes[mask][k]];
                later->count = n + count;
            }
#else
            for (int l = 0; l < q->count; l++) {
                if (!moved[l]) continue;
                const int n = later->count++;
                copy_lane(later, n, q, l);
                for (int i = 0; i < 2; i++) later->u_lin[i][n] = u_lin[i][l];
                later->candidate[n] = candidate[l];
                later->at_brake[n] = at_brake[l];
            }
#endif
            break;
        }
        lane_qp(&c, q, h0, &R, u_lin, u0, feasible, u);
#pragma GCC ivdep
        for (int l = 0; l < QLANES; l++) {
            const int solved = (!done[l]) & feasible[l];
            const int to_brake = (!done[l]) & (!feasible[l]) & (!at_brake[l]);
            for (int i = 0; i < 2; i++) {
                float solution = min_f(max_f((float)u[i][l], -c.a), c.a);
                u_lin[i][l] = solved ? solution : (to_brake ? brake[i][l] : u_lin[i][l]);
            }
            candidate[l] = solved ? 1 : (to_brake ? 0 : candidate[l]);
            done[l] |= (!feasible[l]) & at_brake[l];
            at_brake[l] |= to_brake;
        }
        lane_rows(&c, q, u_lin, R.h, &R);
    }
    int braking = 0;
    for (int l = 0; l < QLANES; l++) braking |= (!accepted[l]) & (!moved[l]);
    if (braking) { /* 4. the backup */
        lane_rows(&c, q, brake, R.h, &R);
#pragma GCC ivdep
        for (int l = 0; l < QLANES; l++) {
            float lo_h = INFINITY, lo_s = INFINITY;
            for (int k = 0; k < QROWS / 2; k++) {
                lo_h = min_f(lo_h, R.h[k][l]);
                lo_s = min_f(lo_s, R.h[QROWS / 2 + k][l]);
            }
            hard[l] = accepted[l] ? hard[l] : lo_h;
            soft[l] = accepted[l] ? soft[l] : lo_s;
            for (int i = 0; i < 2; i++) target[i][l] = accepted[l] ? target[i][l] : brake[i][l];
        }
    }
    int changed[QLANES];
    for (int l = 0; l < QLANES; l++)
        changed[l] = (!q->finite[l]) | (target[0][l] != q->nominal[0][l]) |
                     (target[1][l] != q->nominal[1][l]);
    for (int l = 0; l < q->count; l++) { /* a moved lane's are written again, later */
        const int64_t e = q->env[l];
        for (int i = 0; i < 2; i++) x->action_out[e * 2 + i] = target[i][l];
        x->intervened_out[e] = (uint8_t)changed[l];
        x->fallback_out[e] = (uint8_t)!accepted[l];
        x->hard_out[e] = hard[l];
        x->soft_out[e] = soft[l];
    }
}

/* Queues env e, lane l of its screened block, of a batch with m slots of which only the first
 * can be in use (in the plane). */
static inline INLINE void enqueue(const Batch *x, const int m, const Block *B, int l, int64_t e,
                                  Queue *q) {
    const int n = q->count++;
    q->env[n] = e;
    for (int i = 0; i < 2; i++) {
        q->p[i][n] = B->p[i][l];
        q->v[i][n] = B->v[i][l];
        q->nominal[i][n] = B->u[i][l];
        q->low[i][n] = B->low[i][l];
        q->high[i][n] = B->high[i][l];
        q->o[i][n] = x->obstacle_position[e * m * 2 + i];
        q->ov[i][n] = x->obstacle_velocity[e * m * 2 + i];
    }
    q->radius[n] = x->obstacle_radius[e * m];
    q->real[n] = x->obstacle_mask[e * m] != 0;
    q->finite[n] = B->finite[l];
}

/* Corrects the first QLANES queued envs (or all, if fewer: the lanes beyond repeat the last),
 * from pass 0 (later given) or on in the later stage; what is left moves to the front. */
static inline INLINE void flush_queue(const Consts *c, const Batch *x, Queue *q, Queue *later) {
    const int taken = q->count < QLANES ? q->count : QLANES, left = q->count - taken;
    q->count = taken;
    for (int n = taken; n < QLANES; n++) copy_lane(q, n, q, taken - 1);
    correct_lanes(c, x, q, later);
    if (left > 0) { /* the second half to the front, whole (the lanes past count unused) */
        const size_t f = QLANES * sizeof(float), i32 = QLANES * sizeof(int);
        memcpy(q->env, q->env + QLANES, QLANES * sizeof q->env[0]);
        for (int i = 0; i < 2; i++) {
            memcpy(q->p[i], q->p[i] + QLANES, f);
            memcpy(q->v[i], q->v[i] + QLANES, f);
            memcpy(q->o[i], q->o[i] + QLANES, f);
            memcpy(q->ov[i], q->ov[i] + QLANES, f);
            memcpy(q->low[i], q->low[i] + QLANES, f);
            memcpy(q->high[i], q->high[i] + QLANES, f);
            memcpy(q->nominal[i], q->nominal[i] + QLANES, f);
            memcpy(q->u_lin[i], q->u_lin[i] + QLANES, f);
        }
        memcpy(q->radius, q->radius + QLANES, f);
        memcpy(q->real, q->real + QLANES, i32);
        memcpy(q->finite, q->finite + QLANES, i32);
        memcpy(q->candidate, q->candidate + QLANES, i32);
        memcpy(q->at_brake, q->at_brake + QLANES, i32);
    }
    q->count = left;
}

#ifdef __AVX2__
/* Queues a screened block's rejected lanes, 8 at a time, with vector permutations (screen_one
 * kept every input the queue needs in B). Up to 8 entries past count are written. */
static inline INLINE void enqueue_block(const Block *B, int64_t e0, Queue *q) {
    const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    for (int h = 0; h < LANES; h += 8) {
        const __m256i accepted = _mm256_loadu_si256((const __m256i *)&B->accepted[h]);
        const int mask = _mm256_movemask_ps(
            _mm256_castsi256_ps(_mm256_cmpeq_epi32(accepted, _mm256_setzero_si256())));
        const __m256i order = _mm256_loadu_si256((const __m256i *)compress_lanes[mask]);
        const int n = q->count;
        for (int i = 0; i < 2; i++) {
            compress_f(&q->p[i][n], &B->p[i][h], order);
            compress_f(&q->v[i][n], &B->v[i][h], order);
            compress_f(&q->nominal[i][n], &B->u[i][h], order);
            compress_f(&q->low[i][n], &B->low[i][h], order);
            compress_f(&q->high[i][n], &B->high[i][h], order);
            compress_f(&q->o[i][n], &B->o[i][h], order);
            compress_f(&q->ov[i][n], &B->ov[i][h], order);
        }
        compress_f(&q->radius[n], &B->radius[h], order);
        compress_i(&q->real[n], &B->real[h], order);
        compress_i(&q->finite[n], &B->finite[h], order);
        const __m256i lanes = _mm256_permutevar8x32_epi32(iota, order);
        const __m256i base = _mm256_set1_epi64x(e0 + h);
        _mm256_storeu_si256((__m256i *)&q->env[n],
                            _mm256_add_epi64(base, _mm256_cvtepi32_epi64(
                                                       _mm256_castsi256_si128(lanes))));
        _mm256_storeu_si256((__m256i *)&q->env[n + 4],
                            _mm256_add_epi64(base, _mm256_cvtepi32_epi64(
                                                       _mm256_extracti128_si256(lanes, 1))));
        q->count = n + __builtin_popcount((unsigned)mask);
    }
}
#endif

/* Envs [start, end), LANES at a time. Inlined into one copy per D (and one for M = 1 in 2-D),
 * so that every loop over axes unrolls. Returns how many envs have an invalid state, or -2
 * without memory. */
static inline INLINE int64_t filter_range(const Consts *c, const int d, const int m,
                                          const Batch *x, int64_t start, int64_t end) {
    Block *B = malloc(sizeof *B); /* ~120 KB: too much for some threads' stacks */
    if (B == NULL) return -2;
    /* In the plane, the blocks where at most the first of M >= 1 obstacle slots is in use (one
     * obstacle, or a scene padded to more slots) correct their envs across lanes. */
    const int queued = d == 2;
    Queue *q = NULL, *later = NULL;
    if (queued) {
        q = malloc(2 * sizeof *q);
        if (q == NULL) {
            free(B);
            return -2;
        }
        later = q + 1;
        q->count = later->count = 0;
    }
    int64_t invalid = 0;
    for (int64_t e0 = start; e0 < end; e0 += LANES) {
        const int lanes = end - e0 < LANES ? (int)(end - e0) : LANES;
        if (d == 2 && m == 1 && lanes == LANES) {
            screen_one(c, x, e0, B);
            /* every env's outputs as accepted (vector stores; the corrected envs' are written
             * again when their queue is flushed), then the rest queued without a branch each */
            float *action = x->action_out + e0 * 2;
            for (int l = 0; l < LANES; l++)
                for (int i = 0; i < 2; i++) action[2 * l + i] = B->u[i][l];
            memset(x->intervened_out + e0, 0, LANES);
            memset(x->fallback_out + e0, 0, LANES);
            for (int l = 0; l < LANES; l++) {
                x->hard_out[e0 + l] = B->hard[l];
                x->soft_out[e0 + l] = B->soft[l];
                invalid += !B->valid[l];
            }
#ifdef __AVX2__
            enqueue_block(B, e0, q);
#else
            int lane_of[LANES], rejected = 0;
            for (int l = 0; l < LANES; l++) {
                lane_of[rejected] = l;
                rejected += !B->accepted[l];
            }
            for (int n = 0; n < rejected; n++) enqueue(x, 1, B, lane_of[n], e0 + lane_of[n], q);
#endif
            if (q->count >= QLANES) flush_queue(c, x, q, later);
            if (later->count >= QLANES) flush_queue(c, x, later, NULL);
            continue;
        }
        screen_block(c, d, m, x, e0, lanes, B);
        const int in_lanes = queued && m >= 1 && B->live <= 1; /* (M = 0: no slot to read) */
        for (int l = 0; l < lanes; l++) {
            const int64_t e = e0 + l;
            invalid += !B->valid[l];
            if (!B->accepted[l]) {
                if (in_lanes) {
                    enqueue(x, m, B, l, e, q);
                    if (q->count == QLANES) flush_queue(c, x, q, later);
                    if (later->count >= QLANES) flush_queue(c, x, later, NULL);
                } else {
                    correct_env(c, d, m, x, e, B, l);
                }
                continue;
            }
            for (int i = 0; i < d; i++) x->action_out[e * d + i] = B->u[i][l];
            x->intervened_out[e] = 0;
            x->fallback_out[e] = 0;
            x->hard_out[e] = B->hard[l];
            x->soft_out[e] = B->soft[l];
        }
    }
    if (queued) {
        if (q->count > 0) flush_queue(c, x, q, later);
        while (later->count > 0) flush_queue(c, x, later, NULL);
        free(q);
    }
    free(B);
    return invalid;
}

/* Envs [start, end) on the calling thread. One obstacle in the plane gets a copy of its own,
 * with every loop over rows and slots of known length: 17 % faster on it (a copy per obstacle
 * count would double the build). Not inlined: the serial and the OpenMP path share it. */
static __attribute__((noinline)) int64_t filter_slice(const Consts c, const int d, const int m,
                                                      const Batch x, int64_t start,
                                                      int64_t end) {
    /* c and x are locals here (by value): the compiler can tell that no output aliases them */
    if (d == 2 && m == 1) return filter_range(&c, 2, 1, &x, start, end);
    return d == 2 ? filter_range(&c, 2, m, &x, start, end)
                  : filter_range(&c, 3, m, &x, start, end);
}

/* How many of the envs [start, end) intervened and fell back (what a caller counts every
 * call: one pass over the flags here instead of two reductions of its own). */
static void count_flags(const Batch x, int64_t start, int64_t end, int64_t *counts) {
    int64_t intervened = 0, fallback = 0;
    for (int64_t e = start; e < end; e++) {
        intervened += x.intervened_out[e];
        fallback += x.fallback_out[e];
    }
    counts[0] = intervened;
    counts[1] = fallback;
}

/* Filter envs [start, end): on the calling thread (threads <= 1, or a build without OpenMP),
 * else split across `threads` OpenMP threads in whole blocks of LANES envs. The OpenMP
 * runtime is the process's: torch's, when torch has loaded its libgomp (same soname), so the
 * kernel runs on torch's warm thread team instead of competing with its spinning threads.
 * Returns how many of the envs have an invalid state (non-finite value or negative radius):
 * the caller then raises, naming the field; or -1 if M or D is out of range (the caller checks
 * them first), -2 without memory for a working block. With `flag_counts` (else NULL), also
 * how many of the envs intervened and fell back, [intervened, fallback]. */
int64_t dual_barrier_filter_f32(
    int64_t start, int64_t end, int threads, int m, int d,
    const float *position, const float *velocity, const float *obstacle_position,
    const float *obstacle_velocity, const float *obstacle_radius, const uint8_t *obstacle_mask,
    const uint8_t *planar, const float *arena_low, const float *arena_high, int arena_stride,
    const float *nominal,
    double accel_limit, double dt, double gamma, int refinements, double feas_tol,
    float *action_out, uint8_t *intervened_out, uint8_t *fallback_out, float *hard_out,
    float *soft_out, int64_t *flag_counts) {
    Consts c;
    c.a = (float)accel_limit;
    c.half_over_a = (float)(0.5 / accel_limit);
    c.half_dt = (float)(0.5 * dt);
    c.dt = (float)dt;
    c.half_dt2 = (float)(0.5 * dt * dt);
    c.dt2 = (float)(dt * dt);
    c.keep = (float)(1.0 - gamma);
    c.tighten = (float)(1.1920928955078125e-07 * 64.0);
    c.inv_a = (float)(1.0 / accel_limit);
    c.a64 = accel_limit;
    c.tol = feas_tol;
    c.passes = refinements + 2;
    const Batch x = {position, velocity, obstacle_position, obstacle_velocity, obstacle_radius,
                     obstacle_mask, d == 3 ? planar : NULL, arena_low, arena_high, nominal,
                     arena_stride, action_out,
                     hard_out, soft_out, intervened_out, fallback_out};
    if ((d != 2 && d != 3) || m < 0 || 2 * (m + 2 * d) > MAX_ROWS) return -1;
    int64_t result;
#ifdef _OPENMP
    if (threads > 1) {
        int64_t invalid = 0, error = 0;
#pragma omp parallel num_threads(threads) reduction(+ : invalid) reduction(min : error)
        {
            const int64_t k = omp_get_num_threads(), t = omp_get_thread_num();
            const int64_t blocks = (end - start + LANES - 1) / LANES;
            const int64_t lo = start + blocks * t / k * LANES;
            const int64_t hi = start + blocks * (t + 1) / k * LANES;
            int64_t part = filter_slice(c, d, m, x, lo, hi < end ? hi : end);
            if (part < 0) error = part;
            else invalid += part;
        }
        result = error < 0 ? error : invalid;
    } else
#else
    (void)threads;
#endif
    result = filter_slice(c, d, m, x, start, end);
    if (result >= 0 && flag_counts != NULL) count_flags(x, start, end, flag_counts);
    return result;
}

/* 1 if this build splits dual_barrier_filter_f32 across OpenMP threads. */
int dual_barrier_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

/* The kernel's QP on its own, for tests against OSQP and qp.solve_box_qp: n instances of
 * k rows (G: n x k x d, b: n x k, float32 like the filter's linearisation; u0: n x d double).
 * Writes u (n x d) and feasible (n); returns 0, or -1 if k or d is out of range. */
int64_t dual_barrier_box_qp(int64_t n, int k, int d, const double *u0, const float *G,
                            const float *b, double accel_limit, double feas_tol, double *u_out,
                            uint8_t *feasible_out) {
    if (k < 0 || k > MAX_ROWS || (d != 2 && d != 3)) return -1;
    Consts c = {0};
    c.a64 = accel_limit;
    c.tol = feas_tol;
    uint8_t real[MAX_ROWS];
    for (int r = 0; r < k; r++) real[r] = 1;
    for (int64_t e = 0; e < n; e++) {
        const double *start = u0 + e * d;
        double *u = u_out + e * d;
        int ok = solve_box_qp(&c, d, k, start, G + e * k * d, b + e * k, real, u);
        if (!ok)
            for (int i = 0; i < d; i++) u[i] = start[i];
        feasible_out[e] = (uint8_t)ok;
    }
    return 0;
}
