/* The Toy2D env's own step for float32 on the CPU: ``envs.toy2d.physics_step``, ``observe``
 * and the arithmetic of ``envs.scenes.sample_layouts`` (after its random draws), per env in
 * one pass each.
 *
 * Eager torch spends a Toy2D step in ~60 tensor operations (a respawn of a few envs in ~100
 * more, each a fixed cost of microseconds); here each is one loop over the envs. Every float32
 * expression is the torch function's, operation for operation and in its order (compiled with
 * -ffp-contract=off and without -ffast-math, like the filter's kernel), so the results are
 * the same bit for bit:
 *   * a Python float constant enters as torch rounds it: to float32, after any arithmetic
 *     between Python floats has been done in double (``0.5 * dt * dt``, ``high - low``);
 *   * ``torch.linalg.vector_norm`` over the last dim of D <= 8 floats is, in torch's CPU
 *     kernel, a scalar loop ``acc += x * x`` from 0 that the AVX2 and AVX-512 builds compile
 *     to fused multiply-adds: ``norm`` does the same where ``fused`` is set (the Python side
 *     probes torch once to set it, and keeps torch's path where neither form matches);
 *   * ``_squared_distance`` in scenes.py is unfused (separate tensor ops): ``sq_dist``.
 * Comparisons with NaN are false and min/max propagate NaN, as torch's do.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define T2D_MAX_DIM 3
#define T2D_MAX_SLOTS 64
#define T2D_CANDIDATES 16
#define T2D_HEAD 4
/* the most threads a step is split across */
#define T2D_MAX_TEAM 64

enum { RUNNING = 0, SUCCESS = 1, COLLISION = 2, OUT_OF_ARENA = 3, TIMEOUT = 4 };

static inline float norm(const float *x, int d, int fused) {
    float acc = 0.0f + x[0] * x[0];
    for (int i = 1; i < d; i++) acc = fused ? fmaf(x[i], x[i], acc) : acc + x[i] * x[i];
    return sqrtf(acc);
}

static inline float clamp_f(float x, float lo, float hi) {
    if (x != x) return x;
    return x < lo ? lo : (x > hi ? hi : x);
}

/* torch.clamp_min(x, lo) */
static inline float clamp_min_f(float x, float lo) { return (x != x) ? x : (x < lo ? lo : x); }

/* torch.amin's running min: NaN wins */
static inline float min_nan(float acc, float x) {
    if (acc != acc || x != x) return NAN;
    return x < acc ? x : acc;
}

/* c ? a : b as a bitwise blend: a vectorised loop keeps it a blend of registers (a ternary
 * whose sides are stores becomes masked stores, microcoded on some x86 CPUs). */
static inline float select_f(int c, float a, float b) {
    uint32_t ua, ub;
    memcpy(&ua, &a, sizeof ua);
    memcpy(&ub, &b, sizeof ub);
    const uint32_t mask = 0u - (uint32_t)(c != 0), bits = (ua & mask) | (ub & ~mask);
    float out;
    memcpy(&out, &bits, sizeof out);
    return out;
}

/* The spawns' uniform draws (``envs.scenes.CounterStream``, whose torch form is the
 * reference): draw i of a stream at counter c is splitmix64's output for the state
 * key + golden * (c + i + 1), its top 24 bits scaled to [0, 1) (exact in float32). A draw is a
 * function of (key, counter) alone, so a batch of draws is one pass, in any order. */
static inline uint64_t t2d_mix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

int64_t toy2d_uniform_f32(uint64_t key, uint64_t counter, int64_t count, float *out) {
    for (int64_t i = 0; i < count; i++) {
        const uint64_t z = t2d_mix64(key + 0x9E3779B97F4A7C15ULL * (counter + (uint64_t)i + 1u));
        out[i] = (float)(z >> 40) * 0x1p-24f;
    }
    return 0;
}

/* max_steps - t for the (n,) int32 step counts t: ``MAX_STEPS - t`` in torch, which wraps on
 * overflow as two's complement (hence the unsigned arithmetic). */
int64_t toy2d_horizon_i32(int64_t n, int32_t max_steps, const int32_t *t, int32_t *out) {
    for (int64_t k = 0; k < n; k++) out[k] = (int32_t)((uint32_t)max_steps - (uint32_t)t[k]);
    return 0;
}

/* The norm torch computes for rows of d floats (for the probe that sets ``fused``). */
int64_t toy2d_norms_f32(int64_t n, int d, int fused, const float *x, float *out) {
    if (d < 1 || d > 8) return -1;
    for (int64_t k = 0; k < n; k++) out[k] = norm(x + k * d, d, fused);
    return 0;
}

#define INLINE __attribute__((always_inline))

/* Optional outputs of a step beyond physics_step's (each NULL when not wanted): the
 * observation of the next state (observe's, for the rows of a perception-free world), the
 * gymnasium flags of the reasons (done = reason != RUNNING, truncated = TIMEOUT, terminated =
 * done and not truncated) and the envs that ended, ascending (ended, with their number in
 * ended_count; per thread, compacted by the caller). */
typedef struct {
    float *obs, *obs_copy; /* obs_copy: a second copy of the observation (or NULL) */
    uint8_t *done, *terminated, *truncated;
    int64_t *ended;
    int64_t ended_count;
    const uint8_t *idle; /* envs left out of the running minimum of h_hard (or NULL: none) */
    int64_t kept;        /* the envs not idle, and their smallest h_hard (amin: NaN wins) */
    float h_min;
} StepExtras;

/* observe() of one env from its (next) state; o points at its row. */
static inline INLINE void observe_env(float *o, int m, int d, const float *p, const float *v,
                                      const float *g, const float *op, const float *ov,
                                      const float *orad, const uint8_t *omask,
                                      float robot_radius) {
    for (int i = 0; i < d; i++) {
        o[i] = p[i];
        o[d + i] = v[i];
        o[2 * d + i] = g[i] - p[i];
    }
    o += 3 * d;
    for (int j = 0; j < m; j++) {
        const float on = omask[j] ? 1.0f : 0.0f;
        for (int i = 0; i < d; i++) {
            o[i] = (op[j * d + i] - p[i]) * on;
            o[d + i] = ov[j * d + i];
        }
        o[2 * d] = omask[j] ? orad[j] + robot_radius : 0.0f;
        o[2 * d + 1] = on;
        o += 2 * d + 2;
    }
}

/* physics_step for envs [start, end). Inputs (N, D), (N, M, D), (N, M), (N,), arena (D,);
 * outputs fresh tensors of the same shapes; reason int64, collision / out as bytes. Inlined
 * with a constant d (physics_range_3), so that the axis loops unroll; D = 2 runs
 * physics_lanes_2, the same operations in SIMD lanes. */
static inline INLINE void physics_range(int64_t start, int64_t end, int d, int m, int fused,
                          const float *position, const float *velocity, const float *goal,
                          const float *opos, const float *ovel, const float *orad,
                          const uint8_t *omask, const int32_t *t, const float *action,
                          const float *arena_low, const float *arena_high, float robot_radius,
                          float dt, float half_dt2, float accel_limit, int32_t max_steps,
                          float goal_radius, float *position_out, float *velocity_out,
                          float *opos_out, float *ovel_out, int32_t *t_out, float *reward,
                          int64_t *reason, uint8_t *collision_out, uint8_t *out_out,
                          float *h_min_out, int64_t *counts, StepExtras *x) {
    int64_t tally[5] = {0, 0, 0, 0, 0};
    const int64_t width = 3 * d + (2 * d + 2) * m;
    int64_t ended = 0, kept = 0;
    float kept_min = INFINITY;
    const uint8_t *idle = x->idle;
    for (int64_t k = start; k < end; k++) {
        const float *p = position + k * d, *v = velocity + k * d, *g = goal + k * d;
        float a[T2D_MAX_DIM], diff[T2D_MAX_DIM], np_[T2D_MAX_DIM];
        for (int i = 0; i < d; i++) {
            const float u = action[k * d + i]; /* as_action's nan_to_num: non-finite -> 0 */
            a[i] = clamp_f(isfinite(u) ? u : 0.0f, -accel_limit, accel_limit);
            diff[i] = g[i] - p[i];
        }
        float dist_before = norm(diff, d, fused);
        uint8_t out = 0;
        for (int i = 0; i < d; i++) {
            np_[i] = (p[i] + v[i] * dt) + a[i] * half_dt2;
            position_out[k * d + i] = np_[i];
            velocity_out[k * d + i] = v[i] + a[i] * dt;
            diff[i] = g[i] - np_[i];
            out |= (np_[i] < arena_low[i]) | (np_[i] > arena_high[i]);
        }
        int32_t tk = t[k] + 1;
        t_out[k] = tk;
        uint8_t collision = 0;
        float h_min = INFINITY;
        for (int j = 0; j < m; j++) {
            const int64_t s = (k * m + j) * d;
            const float r = orad[k * m + j];
            float rel[T2D_MAX_DIM];
            for (int i = 0; i < d; i++) {
                const float lo = arena_low[i] + r, hi = arena_high[i] - r;
                const float w = ovel[s + i];
                float moved = opos[s + i] + w * dt;
                const int above = (moved > hi) & (w > 0.0f);
                const int below = (moved < lo) & (w < 0.0f);
                moved = above ? 2.0f * hi - moved : (below ? 2.0f * lo - moved : moved);
                opos_out[s + i] = moved;
                ovel_out[s + i] = (above | below) ? -w : w;
                rel[i] = np_[i] - moved;
            }
            if (omask[k * m + j]) { /* a padding slot's h_hard is +inf, whatever its numbers */
                const float clearance = r + robot_radius;
                const float gap = norm(rel, d, fused);
                const float h = gap * gap - clearance * clearance;
                collision |= h < 0.0f;
                h_min = min_nan(h_min, h);
            }
        }
        const float dist = norm(diff, d, fused);
        const uint8_t success = dist <= goal_radius;
        int64_t code = RUNNING;
        if (tk >= max_steps) code = TIMEOUT;
        if (success) code = SUCCESS;
        if (out) code = OUT_OF_ARENA;
        if (collision) code = COLLISION;
        reason[k] = code;
        tally[code]++;
        collision_out[k] = collision;
        out_out[k] = out;
        if (h_min_out) h_min_out[k] = h_min;
        if (!idle || !idle[k]) {
            kept++;
            kept_min = min_nan(kept_min, h_min);
        }
        reward[k] = ((dist_before - dist) + (success ? 1.0f : 0.0f)) -
                    ((collision | out) ? 1.0f : 0.0f);
        if (x->obs) {
            observe_env(x->obs + k * width, m, d, np_, velocity_out + k * d, g,
                        opos_out + k * m * d, ovel_out + k * m * d, orad + k * m,
                        omask + k * m, robot_radius);
            if (x->obs_copy)
                memcpy(x->obs_copy + k * width, x->obs + k * width, sizeof(float) * width);
        }
        if (x->done) {
            x->done[k] = code != RUNNING;
            x->truncated[k] = code == TIMEOUT;
            x->terminated[k] = code != RUNNING && code != TIMEOUT;
            if (code != RUNNING) x->ended[start + ended++] = k;
        }
    }
    for (int c = 0; c < 5; c++) counts[c] = tally[c];
    x->ended_count = ended;
    x->kept = kept;
    x->h_min = kept_min;
}

#define PHYSICS_ARGS \
    m, fused, position, velocity, goal, opos, ovel, orad, omask, t, action, arena_low, \
        arena_high, robot_radius, dt, half_dt2, accel_limit, max_steps, goal_radius, \
        position_out, velocity_out, opos_out, ovel_out, t_out, reward, reason, collision_out, \
        out_out, h_min_out, counts, x
#define PHYSICS_PARAMS \
    int m, int fused, const float *position, const float *velocity, const float *goal, \
        const float *opos, const float *ovel, const float *orad, const uint8_t *omask, \
        const int32_t *t, const float *action, const float *arena_low, \
        const float *arena_high, float robot_radius, float dt, float half_dt2, \
        float accel_limit, int32_t max_steps, float goal_radius, float *position_out, \
        float *velocity_out, float *opos_out, float *ovel_out, int32_t *t_out, float *reward, \
        int64_t *reason, uint8_t *collision_out, uint8_t *out_out, float *h_min_out, \
        int64_t *counts, StepExtras *x

static void physics_range_3(int64_t start, int64_t end, PHYSICS_PARAMS) {
    physics_range(start, end, 3, PHYSICS_ARGS);
}

/* ``norm`` of (x0, x1). */
static inline float norm_2(float x0, float x1, int fused) {
    const float acc = 0.0f + x0 * x0;
    return sqrtf(fused ? fmaf(x1, x1, acc) : acc + x1 * x1);
}

/* physics_range for D = 2, PL envs at a time, in passes over the block that the compiler
 * runs in SIMD lanes (loops of one operation sequence each, written without branches): the
 * robots' motion; the obstacles' motion and wall reflection, one loop over the block's
 * coordinates; the barriers, one loop over the envs per slot; the reasons, rewards and flags;
 * then per env the counts, the running minimum, the ended envs and the observation. Every
 * value is computed by the same float operations in the same order as in physics_range (a
 * select computes both sides and keeps one), so the answers are the same bit for bit. */
/* at most PL envs and PQ (env, slot) pairs per block: long enough runs per pass for the
 * hardware prefetchers when the batch streams from memory (blocks of 32 envs ran 10 % slower
 * than the scalar loop at 65,536 envs), small enough for the stack */
#define PL 256
#define PQ 1536
static inline INLINE void physics_lanes_2(int64_t start, int64_t end, PHYSICS_PARAMS) {
    int64_t tally[5] = {0, 0, 0, 0, 0};
    const int64_t width = 6 + 6 * (int64_t)m;
    int64_t ended = 0, kept = 0;
    float kept_min = INFINITY;
    const uint8_t *idle = x->idle;
    const float lo0 = arena_low[0], lo1 = arena_low[1], hi0 = arena_high[0], hi1 = arena_high[1];
    const int block = m > 0 && PQ / m < PL ? PQ / m : PL; /* m <= T2D_MAX_SLOTS: >= 24 */
    float box_lo[2 * PQ], box_hi[2 * PQ], rel[2 * PQ], hq[PQ];
    for (int64_t k0 = start; k0 < end; k0 += block) {
        const int lanes = end - k0 < block ? (int)(end - k0) : block;
        float np0[PL], np1[PL], before[PL], dist[PL], h_min[PL];
        uint8_t outside[PL], hit[PL];
        const float *P = position + 2 * k0, *V = velocity + 2 * k0, *G = goal + 2 * k0,
                    *A = action + 2 * k0;
        float *PO = position_out + 2 * k0, *VO = velocity_out + 2 * k0;
#pragma GCC ivdep
        for (int l = 0; l < lanes; l++) {
            const float u0 = A[2 * l], u1 = A[2 * l + 1]; /* non-finite -> 0, then clamped */
            const float a0 = clamp_f(isfinite(u0) ? u0 : 0.0f, -accel_limit, accel_limit);
            const float a1 = clamp_f(isfinite(u1) ? u1 : 0.0f, -accel_limit, accel_limit);
            const float p0 = P[2 * l], p1 = P[2 * l + 1], v0 = V[2 * l], v1 = V[2 * l + 1];
            const float g0 = G[2 * l], g1 = G[2 * l + 1];
            before[l] = norm_2(g0 - p0, g1 - p1, fused);
            const float n0 = (p0 + v0 * dt) + a0 * half_dt2;
            const float n1 = (p1 + v1 * dt) + a1 * half_dt2;
            PO[2 * l] = n0;
            PO[2 * l + 1] = n1;
            VO[2 * l] = v0 + a0 * dt;
            VO[2 * l + 1] = v1 + a1 * dt;
            np0[l] = n0;
            np1[l] = n1;
            outside[l] = (n0 < lo0) | (n0 > hi0) | (n1 < lo1) | (n1 > hi1);
            dist[l] = norm_2(g0 - n0, g1 - n1, fused);
            t_out[k0 + l] = t[k0 + l] + 1;
        }
        const int64_t q0 = k0 * m;
        const int pairs = lanes * m;
        const float *OP = opos + 2 * q0, *OV = ovel + 2 * q0, *R = orad + q0;
        const uint8_t *MK = omask + q0;
        float *OPO = opos_out + 2 * q0, *OVO = ovel_out + 2 * q0;
#pragma GCC ivdep
        for (int q = 0; q < pairs; q++) { /* each coordinate's reflection box */
            const float r = R[q];
            box_lo[2 * q] = lo0 + r;
            box_lo[2 * q + 1] = lo1 + r;
            box_hi[2 * q] = hi0 - r;
            box_hi[2 * q + 1] = hi1 - r;
        }
#pragma GCC ivdep
        for (int e = 0; e < 2 * pairs; e++) {
            const float lo = box_lo[e], hi = box_hi[e], w = OV[e];
            const float moved = OP[e] + w * dt;
            const float up = 2.0f * hi - moved, down = 2.0f * lo - moved;
            const int above = (moved > hi) & (w > 0.0f);
            const int below = (moved < lo) & (w < 0.0f);
            OPO[e] = select_f(above, up, select_f(below, down, moved));
            OVO[e] = select_f(above | below, -w, w);
        }
        /* the barriers: each robot coordinate beside its obstacles' (``rel``), one h per
         * (env, slot) pair, +inf in padding slots (min_nan then leaves them out, as
         * physics_range skips them), then each env's minimum, slot by slot */
        for (int l = 0; l < lanes; l++)
            for (int j = 0; j < m; j++) {
                rel[2 * (l * m + j)] = np0[l] - OPO[2 * (l * m + j)];
                rel[2 * (l * m + j) + 1] = np1[l] - OPO[2 * (l * m + j) + 1];
            }
#pragma GCC ivdep
        for (int q = 0; q < pairs; q++) {
            const float clearance = R[q] + robot_radius;
            const float gap = norm_2(rel[2 * q], rel[2 * q + 1], fused);
            const float h = gap * gap - clearance * clearance;
            hq[q] = select_f(MK[q] != 0, h, INFINITY);
        }
        for (int l = 0; l < lanes; l++) {
            float acc = INFINITY;
            int any = 0;
            for (int j = 0; j < m; j++) {
                const float h = hq[l * m + j];
                any |= h < 0.0f;
                acc = min_nan(acc, h);
            }
            h_min[l] = acc;
            hit[l] = (uint8_t)any;
        }
        int64_t *RS = reason + k0;
        float *RW = reward + k0;
        uint8_t *CO = collision_out + k0, *OO = out_out + k0;
        const int32_t *TK = t_out + k0;
#pragma GCC ivdep
        for (int l = 0; l < lanes; l++) {
            const int success = dist[l] <= goal_radius;
            const int out = outside[l], collision = hit[l];
            int64_t code = TK[l] >= max_steps ? TIMEOUT : RUNNING;
            code = success ? SUCCESS : code;
            code = out ? OUT_OF_ARENA : code;
            code = collision ? COLLISION : code;
            RS[l] = code;
            CO[l] = (uint8_t)collision;
            OO[l] = (uint8_t)out;
            RW[l] = ((before[l] - dist[l]) + (success ? 1.0f : 0.0f)) -
                    ((collision | out) ? 1.0f : 0.0f);
        }
        if (h_min_out) memcpy(h_min_out + k0, h_min, sizeof(float) * lanes);
        if (x->done) {
            uint8_t *DN = x->done + k0, *TE = x->terminated + k0, *TR = x->truncated + k0;
#pragma GCC ivdep
            for (int l = 0; l < lanes; l++) {
                const int64_t code = RS[l];
                DN[l] = code != RUNNING;
                TR[l] = code == TIMEOUT;
                TE[l] = code != RUNNING && code != TIMEOUT;
            }
        }
        for (int l = 0; l < lanes; l++) {
            const int64_t k = k0 + l, code = RS[l];
            tally[code]++;
            if (!idle || !idle[k]) {
                kept++;
                kept_min = min_nan(kept_min, h_min[l]);
            }
            if (x->done && code != RUNNING) x->ended[start + ended++] = k;
            if (x->obs) {
                const float np_[2] = {np0[l], np1[l]};
                observe_env(x->obs + k * width, m, 2, np_, VO + 2 * l, G + 2 * l,
                            OPO + 2 * l * m, OVO + 2 * l * m, R + l * m, MK + l * m,
                            robot_radius);
                if (x->obs_copy)
                    memcpy(x->obs_copy + k * width, x->obs + k * width, sizeof(float) * width);
            }
        }
    }
    for (int c = 0; c < 5; c++) counts[c] = tally[c];
    x->ended_count = ended;
    x->kept = kept;
    x->h_min = kept_min;
}

static void physics_lanes_2_any(int64_t start, int64_t end, PHYSICS_PARAMS) {
    physics_lanes_2(start, end, PHYSICS_ARGS);
}

/* The default Toy2D world (D = 2, M = 6) with both constant: the slot loops unroll. */
static void physics_lanes_2_6(int64_t start, int64_t end, PHYSICS_PARAMS) {
    (void)m;
    physics_lanes_2(start, end, 6, fused, position, velocity, goal, opos, ovel, orad, omask, t,
                    action, arena_low, arena_high, robot_radius, dt, half_dt2, accel_limit,
                    max_steps, goal_radius, position_out, velocity_out, opos_out, ovel_out,
                    t_out, reward, reason, collision_out, out_out, h_min_out, counts, x);
}

/* One step of envs [start, end): physics_step, with the extras (StepExtras) where their
 * pointers are not NULL. counts: (threads, 5) the envs per TerminationReason code, per
 * thread; ended: the ended envs, ascending, their number returned (or -1 for dimensions the
 * kernel does not hold). */
int64_t toy2d_physics_f32(int64_t start, int64_t end, int threads, int m, int d, int fused,
                          const float *position, const float *velocity, const float *goal,
                          const float *opos, const float *ovel, const float *orad,
                          const uint8_t *omask, const int32_t *t, const float *action,
                          const float *arena_low, const float *arena_high, double robot_radius,
                          double dt, double half_dt2, double accel_limit, int32_t max_steps,
                          double goal_radius, float *position_out, float *velocity_out,
                          float *opos_out, float *ovel_out, int32_t *t_out, float *reward,
                          int64_t *reason, uint8_t *collision_out, uint8_t *out_out,
                          float *h_min_out, int64_t *counts, float *obs, float *obs_copy,
                          uint8_t *done, uint8_t *terminated, uint8_t *truncated,
                          int64_t *ended, const uint8_t *idle, double *h_summary) {
    if (d < 2 || d > T2D_MAX_DIM || m < 0 || m > T2D_MAX_SLOTS) return -1;
    if (done && (!terminated || !truncated || !ended)) return -1;
    const int team_max = threads > 1 ? threads : 1;
    memset(counts, 0, sizeof(int64_t) * 5 * team_max);
    const float robot = (float)robot_radius, dtf = (float)dt, h2 = (float)half_dt2,
                limit = (float)accel_limit, goal_r = (float)goal_radius;
    void (*range)(int64_t, int64_t, PHYSICS_PARAMS) =
        d == 2 ? (m == 6 ? physics_lanes_2_6 : physics_lanes_2_any) : physics_range_3;
#define CALL_RANGE(lo, hi, counts_, x_)                                                       \
    range(lo, hi, m, fused, position, velocity, goal, opos, ovel, orad, omask, t, action,     \
          arena_low, arena_high, robot, dtf, h2, limit, max_steps, goal_r, position_out,      \
          velocity_out, opos_out, ovel_out, t_out, reward, reason, collision_out, out_out,    \
          h_min_out, counts_, x_)
    StepExtras extras[T2D_MAX_TEAM];
    int64_t bounds[T2D_MAX_TEAM + 1];
    int team = 1;
    for (int q = 0; q < T2D_MAX_TEAM; q++)
        extras[q] = (StepExtras){obs, obs_copy, done, terminated, truncated, ended, 0, idle, 0,
                                 INFINITY};
    bounds[0] = start;
    bounds[1] = end;
#ifdef _OPENMP
    if (threads > 1) {
        const int64_t total = end - start;
        int want = threads < T2D_MAX_TEAM ? threads : T2D_MAX_TEAM;
#pragma omp parallel num_threads(want)
        {
            const int64_t size = omp_get_num_threads(), me = omp_get_thread_num();
            const int64_t lo = start + total * me / size, hi = start + total * (me + 1) / size;
            if (me == 0) team = (int)size;
            CALL_RANGE(lo, hi, counts + 5 * me, &extras[me]);
        }
        for (int q = 0; q <= team; q++) bounds[q] = start + total * q / team;
    } else
#endif
    {
        (void)threads;
        CALL_RANGE(start, end, counts, &extras[0]);
    }
#undef CALL_RANGE
    int64_t total_ended = 0, kept = 0;
    float h_min = INFINITY;
    for (int q = 0; q < team; q++) { /* each thread wrote its ended envs from its lo on */
        kept += extras[q].kept;
        h_min = min_nan(h_min, extras[q].h_min);
        if (ended && total_ended != bounds[q] - start)
            memmove(ended + start + total_ended, ended + bounds[q],
                    sizeof(int64_t) * extras[q].ended_count);
        total_ended += extras[q].ended_count;
    }
    if (h_summary) { /* (envs kept, their amin of h_hard) */
        h_summary[0] = (double)kept;
        h_summary[1] = (double)h_min;
    }
    return total_ended;
}

/* observe() for envs [start, end), or for the rows rows[start..end) when rows is not NULL;
 * row k of the output is written at obs + out_row(k) * width (out_rows NULL: k itself). */
static inline INLINE void observe_range(int64_t start, int64_t end, int m, int d,
                                        const int64_t *rows, const int64_t *out_rows,
                                        const float *position, const float *velocity,
                                        const float *goal, const float *opos,
                                        const float *ovel, const float *orad,
                                        const uint8_t *omask, float robot_radius, float *obs) {
    const int64_t width = 3 * d + (2 * d + 2) * m;
    for (int64_t q = start; q < end; q++) {
        const int64_t k = rows ? rows[q] : q;
        observe_env(obs + (out_rows ? out_rows[q] : q) * width, m, d, position + k * d,
                    velocity + k * d, goal + k * d, opos + k * m * d, ovel + k * m * d,
                    orad + k * m, omask + k * m, robot_radius);
    }
}

static void observe_range_2(int64_t start, int64_t end, int m, const int64_t *rows,
                            const int64_t *out_rows, const float *position,
                            const float *velocity, const float *goal, const float *opos,
                            const float *ovel, const float *orad, const uint8_t *omask,
                            float robot_radius, float *obs) {
    observe_range(start, end, m, 2, rows, out_rows, position, velocity, goal, opos, ovel, orad,
                  omask, robot_radius, obs);
}

static void observe_range_3(int64_t start, int64_t end, int m, const int64_t *rows,
                            const int64_t *out_rows, const float *position,
                            const float *velocity, const float *goal, const float *opos,
                            const float *ovel, const float *orad, const uint8_t *omask,
                            float robot_radius, float *obs) {
    observe_range(start, end, m, 3, rows, out_rows, position, velocity, goal, opos, ovel, orad,
                  omask, robot_radius, obs);
}

static void observe_dispatch(int64_t start, int64_t end, int m, int d, const int64_t *rows,
                             const int64_t *out_rows, const float *position,
                             const float *velocity, const float *goal, const float *opos,
                             const float *ovel, const float *orad, const uint8_t *omask,
                             float robot_radius, float *obs) {
    (d == 2 ? observe_range_2 : observe_range_3)(start, end, m, rows, out_rows, position,
                                                 velocity, goal, opos, ovel, orad, omask,
                                                 robot_radius, obs);
}

int64_t toy2d_observe_f32(int64_t start, int64_t end, int threads, int m, int d,
                          const int64_t *rows, const int64_t *out_rows, const float *position,
                          const float *velocity, const float *goal, const float *opos,
                          const float *ovel, const float *orad, const uint8_t *omask,
                          double robot_radius, float *obs) {
    if (d < 2 || d > T2D_MAX_DIM || m < 0 || m > T2D_MAX_SLOTS) return -1;
    const float rr = (float)robot_radius;
#ifdef _OPENMP
    if (threads > 1) {
        const int64_t total = end - start;
#pragma omp parallel num_threads(threads)
        {
            const int64_t team = omp_get_num_threads(), me = omp_get_thread_num();
            const int64_t lo = start + total * me / team, hi = start + total * (me + 1) / team;
            observe_dispatch(lo, hi, m, d, rows, out_rows, position, velocity, goal, opos,
                             ovel, orad, omask, rr, obs);
        }
        return 0;
    }
#endif
    (void)threads;
    observe_dispatch(start, end, m, d, rows, out_rows, position, velocity, goal, opos, ovel,
                     orad, omask, rr, obs);
    return 0;
}

/* The scenes' constants, as sample_layouts rounds them (toy2d_layouts_f32); the Python side
 * fills them (``envs.native_step.layout_consts``). */
typedef struct {
    float spawn_low, spawn_span;   /* -half, (half - -half) */
    float along_low, along_span;   /* 0.4, (0.6 - 0.4) */
    float offset_low, offset_span; /* -0.25, (0.25 - -0.25) */
    float static_low, static_span; /* static_radius */
    float moving_low, moving_span; /* moving_radius */
    float speed_low, speed_span;   /* moving_speed */
    float fast_low, fast_span;     /* fast_moving_speed */
    float min_goal_sq;             /* min_goal_distance ** 2 */
    float arena2, arena;           /* 2 * (half_width - 0.3), half_width - 0.3 */
    float robot_radius, clearance, moving_clearance;
    int32_t fused;                 /* the norm's form (see norm) */
} LayoutConsts;

static inline float sq_dist(const float *a, const float *b, int d) {
    float diff = a[0] - b[0];
    float total = diff * diff;
    for (int i = 1; i < d; i++) {
        diff = a[i] - b[i];
        total = total + diff * diff;
    }
    return total;
}

/* Where a layout's draws come from (``Draws``): the tensors torch drew (``arrays``), or the
 * world's counter stream itself (``key``, ``counter``), each draw made where it is used, at
 * its flat position in the stream (``scenes.draw_spawns`` with ``uniforms``, whose order is:
 * the seven uniform fields of ``SpawnDraws``, then per slot T2D_HEADING_TRIES heading
 * candidates of d draws, the speeds (n, M), and one draw for each of the three counts). A
 * ``single`` spawn uses 40 of its ~440 draws, so it makes only those. */
#define T2D_HEADING_TRIES 16
enum { F_START, F_GOAL, F_ALONG, F_OFFSET, F_STATIC_R, F_MOVING_R, F_CANDS, F_HEADING, F_SPEED,
       F_MULTI, F_MOVING, F_STATIC, F_FIELDS };

typedef struct {
    int stream;
    /* arrays: the seven uniform fields and the speeds (n, M) by field, the headings
     * (n, M, D) and the counts */
    const float *u[F_FIELDS];
    const float *heading;
    const int64_t *count[3];
    /* stream: the key, the counter the call's draws start at, each field's offset */
    uint64_t key, counter;
    uint64_t offset[F_FIELDS + 1];
} Draws;

static inline float stream_uniform(const Draws *s, int field, int64_t i) {
    const uint64_t z = t2d_mix64(s->key + 0x9E3779B97F4A7C15ULL *
                                              (s->counter + s->offset[field] + (uint64_t)i + 1u));
    return (float)(z >> 40) * 0x1p-24f;
}

static inline float draw_u(const Draws *s, int field, int64_t i) {
    return s->stream ? stream_uniform(s, field, i) : s->u[field][i];
}

/* A count in [low, low + span): torch's randint in the arrays; from a stream draw u (24 bits),
 * low + (bits(u) * span) >> 24 (``scenes._counts``). */
static inline int64_t draw_count(const Draws *s, int which, int64_t q, int64_t low,
                                 int64_t span) {
    if (!s->stream) return s->count[which][q];
    const int64_t bits = (int64_t)(stream_uniform(s, F_MULTI + which, q) * 0x1p24f);
    return low + ((bits * span) >> 24);
}

/* The heading of slot s (flat q * M + j): torch's normal draw in the arrays; from the stream,
 * the first of T2D_HEADING_TRIES points 2u - 1 of the cube inside the unit ball (not at its
 * centre), else the first (``scenes._ball_heading``): a uniform direction. */
static inline void draw_heading(const Draws *s, int64_t slot, int d, float *h) {
    if (!s->stream) {
        for (int i = 0; i < d; i++) h[i] = s->heading[slot * d + i];
        return;
    }
    int pick = -1;
    for (int q = 0; q < T2D_HEADING_TRIES && pick < 0; q++) {
        float r2 = 0.0f;
        for (int i = 0; i < d; i++) {
            h[i] = 2.0f * stream_uniform(s, F_HEADING, (slot * T2D_HEADING_TRIES + q) * d + i)
                   - 1.0f;
            r2 = i == 0 ? h[0] * h[0] : r2 + h[i] * h[i];
        }
        if ((r2 <= 1.0f) & (r2 > 0.0f)) pick = q;
    }
    if (pick < 0)
        for (int i = 0; i < d; i++)
            h[i] = 2.0f * stream_uniform(s, F_HEADING, slot * T2D_HEADING_TRIES * d + i) - 1.0f;
}

/* scenes._place for one slot: the first of the 16 candidates clear of start and goal (the
 * first candidate when none is); returns whether one is, its position in pos. */
static int place_slot(const Draws *src, int64_t slot, float radius, const float *start,
                      const float *goal, int d, float start_gap, const LayoutConsts *c,
                      float *pos) {
    const float clear_r = radius + c->robot_radius;
    const float start_r = clear_r + start_gap, goal_r = clear_r + c->clearance;
    const float start_sq = start_r * start_r, goal_sq = goal_r * goal_r;
    const int64_t base = slot * T2D_CANDIDATES * d;
    int first = -1;
    for (int q = 0; q < T2D_CANDIDATES && first < 0; q++) {
        float cand[T2D_MAX_DIM];
        for (int i = 0; i < d; i++)
            cand[i] = draw_u(src, F_CANDS, base + q * d + i) * c->arena2 - c->arena;
        const float to_start = sq_dist(cand, start, d), to_goal = sq_dist(cand, goal, d);
        if ((to_goal >= goal_sq) & (to_start >= start_sq)) first = q;
    }
    const int q = first < 0 ? 0 : first;
    for (int i = 0; i < d; i++)
        pos[i] = draw_u(src, F_CANDS, base + q * d + i) * c->arena2 - c->arena;
    return first >= 0;
}

/* sample_layouts after its draws (src), for n respawned envs, written in place
 * (``Toy2DWorld._place``) into row rows[q] of the world's (N, ...) tensors, with the derived
 * clearance radii and reflection boxes when clearance is not NULL, and the scene id and a
 * zero step count (scene_out, t_out); the scene of env q is scene_ids[q], or scene where
 * scene_ids is NULL. Scene ids: 0 open, 1 single, 2 multi, 3 dynamic, 4 dynamic_fast.
 * Returns how many of the rows have a moving obstacle outside dynamic_fast (the spawns the
 * backup certificate checks). */
static int64_t layouts(
    int64_t n, int m, int d, const LayoutConsts *c, const int64_t *rows,
    const int64_t *scene_ids, int64_t scene, const Draws *src, float *position,
    float *velocity, float *goal_out, float *opos, float *ovel, float *orad, uint8_t *omask,
    float *clearance, float *box_low, float *box_high, const float *arena_low,
    const float *arena_high, int64_t *scene_out, int32_t *t_out) {
    const int fused = c->fused;
    int64_t moving_rows = 0;
    for (int64_t q = 0; q < n; q++) {
        const int64_t k = rows[q], sid = scene_ids ? scene_ids[q] : scene;
        const int single = sid == 1, multi = sid == 2, fast = sid == 4, dyn = sid == 3 || fast;
        float start[T2D_MAX_DIM], goal[T2D_MAX_DIM];
        for (int i = 0; i < d; i++)
            start[i] = c->spawn_low + c->spawn_span * draw_u(src, F_START, q * d + i);
        /* the goal: the first candidate far enough from the start, else the farthest */
        int pick = -1, far = 0;
        float far_sq = 0.0f;
        float cands[T2D_CANDIDATES][T2D_MAX_DIM];
        for (int s = 0; s < T2D_CANDIDATES; s++) {
            for (int i = 0; i < d; i++)
                cands[s][i] = c->spawn_low +
                              c->spawn_span * draw_u(src, F_GOAL, (q * T2D_CANDIDATES + s) * d + i);
            const float sq = sq_dist(cands[s], start, d);
            if (pick < 0 && sq >= c->min_goal_sq) pick = s;
            if (s == 0 || sq > far_sq) { /* argmax: the first largest */
                far_sq = sq;
                far = s;
            }
        }
        if (pick < 0) pick = far;
        for (int i = 0; i < d; i++) goal[i] = cands[pick][i];
        /* slot 0 of single and multi: near the start-goal line (scenes._perpendicular) */
        float line[T2D_MAX_DIM], perp[T2D_MAX_DIM], near[T2D_MAX_DIM];
        for (int i = 0; i < d; i++) line[i] = goal[i] - start[i];
        if (d == 2) {
            perp[0] = -line[1];
            perp[1] = line[0];
        } else { /* torch.linalg.cross(line, e_z) */
            perp[0] = line[1] * 1.0f - line[2] * 0.0f;
            perp[1] = line[2] * 0.0f - line[0] * 1.0f;
            perp[2] = line[0] * 0.0f - line[1] * 0.0f;
        }
        const float perp_len = clamp_min_f(norm(perp, d, fused), 1e-6f);
        const float along = c->along_low + c->along_span * draw_u(src, F_ALONG, q);
        const float offset = c->offset_low + c->offset_span * draw_u(src, F_OFFSET, q);
        for (int i = 0; i < d; i++)
            near[i] = (start[i] + along * line[i]) + offset * (perp[i] / perp_len);
        scene_out[k] = sid;
        t_out[k] = 0;
        for (int i = 0; i < d; i++) {
            position[k * d + i] = start[i];
            velocity[k * d + i] = 0.0f;
            goal_out[k * d + i] = goal[i];
        }
        /* the counts, drawn for every env (the arrays hold them so), used where they apply */
        const int64_t multi_count = multi ? draw_count(src, 0, q, 3, m - 2) : 0;
        const int64_t moving_count = dyn ? draw_count(src, 1, q, 1, 3) : 0;
        const int64_t static_count = dyn ? draw_count(src, 2, q, 0, 3) : 0;
        int has_moving = 0;
        for (int j = 0; j < m; j++) {
            const int64_t s = q * m + j, w = k * m + j;
            const int moving = dyn && j < moving_count;
            float pos[T2D_MAX_DIM] = {0.0f, 0.0f, 0.0f}, vel[T2D_MAX_DIM] = {0.0f, 0.0f, 0.0f};
            float radius = 0.0f;
            int on = 0;
            if (j == 0 && (single || multi)) {
                on = 1;
                for (int i = 0; i < d; i++) pos[i] = near[i];
                radius = c->static_low + c->static_span * draw_u(src, F_STATIC_R, s);
            } else if (multi && j < multi_count) {
                radius = c->static_low + c->static_span * draw_u(src, F_STATIC_R, s);
                on = place_slot(src, s, radius, start, goal, d, c->clearance, c, pos);
            } else if (moving) {
                radius = c->moving_low + c->moving_span * draw_u(src, F_MOVING_R, s);
                on = place_slot(src, s, radius, start, goal, d, c->moving_clearance, c, pos);
            } else if (dyn && j >= 3 && j < 3 + static_count) {
                radius = c->static_low + c->static_span * draw_u(src, F_STATIC_R, s);
                on = place_slot(src, s, radius, start, goal, d, c->clearance, c, pos);
            }
            if (on && moving) {
                float h[T2D_MAX_DIM];
                draw_heading(src, s, d, h);
                const float h_len = clamp_min_f(norm(h, d, fused), 1e-6f);
                const float u = draw_u(src, F_SPEED, s);
                const float speed = fast ? c->fast_low + c->fast_span * u
                                         : c->speed_low + c->speed_span * u;
                for (int i = 0; i < d; i++) {
                    vel[i] = (h[i] / h_len) * speed;
                    has_moving |= vel[i] != 0.0f;
                }
            }
            if (!on) {
                radius = 0.0f;
                for (int i = 0; i < d; i++) pos[i] = 0.0f;
            }
            for (int i = 0; i < d; i++) {
                opos[w * d + i] = pos[i];
                ovel[w * d + i] = vel[i];
            }
            orad[w] = radius;
            omask[w] = (uint8_t)on;
            if (clearance) {
                clearance[w] = on ? radius + c->robot_radius : 0.0f;
                for (int i = 0; i < d; i++) {
                    box_low[w * d + i] = arena_low[i] + radius;
                    box_high[w * d + i] = arena_high[i] - radius;
                }
            }
        }
        moving_rows += has_moving && !fast;
    }
    return moving_rows;
}

/* The layouts of draws torch made (``SpawnDraws``: the seven uniform fields, the normal
 * headings, the speeds, the counts), as ``layouts`` (-1 for dimensions it does not hold). */
int64_t toy2d_layouts_f32(
    int64_t n, int m, int d, const LayoutConsts *c, const int64_t *rows,
    const int64_t *scene_ids, const float *u_start, const float *u_goal, const float *u_along,
    const float *u_offset, const float *u_static_r, const float *u_moving_r,
    const float *raw_cands, const float *heading_raw, const float *u_speed,
    const int64_t *multi_count, const int64_t *moving_count, const int64_t *static_count,
    float *position, float *velocity, float *goal_out, float *opos, float *ovel, float *orad,
    uint8_t *omask, float *clearance, float *box_low, float *box_high, const float *arena_low,
    const float *arena_high, int64_t *scene_out, int32_t *t_out) {
    if (d < 2 || d > T2D_MAX_DIM || m < 1 || m > T2D_MAX_SLOTS) return -1;
    Draws src = {0, {0}, heading_raw, {multi_count, moving_count, static_count}, 0, 0, {0}};
    const float *fields[7] = {u_start, u_goal, u_along, u_offset, u_static_r, u_moving_r,
                              raw_cands};
    for (int f = 0; f < 7; f++) src.u[f] = fields[f];
    src.u[F_SPEED] = u_speed;
    return layouts(n, m, d, c, rows, scene_ids, 0, &src, position, velocity, goal_out, opos,
                   ovel, orad, omask, clearance, box_low, box_high, arena_low, arena_high,
                   scene_out, t_out);
}

/* The draws of a spawn of n envs in a stream, per env (``scenes.spawn_draw_count``). */
static void stream_offsets(int64_t n, int m, int d, uint64_t *offset) {
    const int64_t sizes[F_FIELDS] = {
        n * d, n * T2D_CANDIDATES * d, n, n, n * m, n * m, n * m * T2D_CANDIDATES * d,
        n * m * T2D_HEADING_TRIES * d, n * m, n, n, n};
    offset[0] = 0;
    for (int f = 0; f < F_FIELDS; f++) offset[f + 1] = offset[f] + (uint64_t)sizes[f];
}

/* The layouts of n spawns drawn from the counter stream (key, counter): ``draw_spawns`` with
 * the stream's uniforms, then ``layouts_from_draws``, without the draws ever held. Returns
 * as ``layouts``; the stream's draws of the call number ``stream_offsets``'s total. */
/* layouts() of the spawn draws of stream (key, counter), made where the layout uses them; with
 * obs (not NULL) the new rows are then observed into it, each at its own row (observe()). */
int64_t toy2d_spawn_f32(
    int64_t n, int m, int d, const LayoutConsts *c, uint64_t key, uint64_t counter,
    const int64_t *rows, const int64_t *scene_ids, int64_t scene, float *position,
    float *velocity, float *goal_out, float *opos, float *ovel, float *orad, uint8_t *omask,
    float *clearance, float *box_low, float *box_high, const float *arena_low,
    const float *arena_high, int64_t *scene_out, int32_t *t_out, float *obs,
    double robot_radius) {
    if (d < 2 || d > T2D_MAX_DIM || m < 1 || m > T2D_MAX_SLOTS) return -1;
    Draws src = {1, {0}, 0, {0}, key, counter, {0}};
    stream_offsets(n, m, d, src.offset);
    const int64_t moving = layouts(n, m, d, c, rows, scene_ids, scene, &src, position, velocity,
                                   goal_out, opos, ovel, orad, omask, clearance, box_low,
                                   box_high, arena_low, arena_high, scene_out, t_out);
    if (obs)
        observe_dispatch(0, n, m, d, rows, rows, position, velocity, goal_out, opos, ovel, orad,
                         omask, (float)robot_radius, obs);
    return moving;
}

int64_t toy2d_spawn_draws(int64_t n, int m, int d) {
    uint64_t offset[F_FIELDS + 1];
    stream_offsets(n, m, d, offset);
    return (int64_t)offset[F_FIELDS];
}
