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
 * with a constant d (physics_range_2, _3), so that the axis loops unroll. */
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
    int64_t ended = 0;
    for (int64_t k = start; k < end; k++) {
        const float *p = position + k * d, *v = velocity + k * d, *g = goal + k * d;
        float a[T2D_MAX_DIM], diff[T2D_MAX_DIM], np_[T2D_MAX_DIM];
        for (int i = 0; i < d; i++) {
            a[i] = clamp_f(action[k * d + i], -accel_limit, accel_limit);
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
        h_min_out[k] = h_min;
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

static void physics_range_2(int64_t start, int64_t end, PHYSICS_PARAMS) {
    physics_range(start, end, 2, PHYSICS_ARGS);
}

static void physics_range_3(int64_t start, int64_t end, PHYSICS_PARAMS) {
    physics_range(start, end, 3, PHYSICS_ARGS);
}

/* The default Toy2D world (D = 2, M = 6) with both constant: the slot loops unroll. */
static void physics_range_2_6(int64_t start, int64_t end, PHYSICS_PARAMS) {
    (void)m;
    physics_range(start, end, 2, 6, fused, position, velocity, goal, opos, ovel, orad, omask, t,
                  action, arena_low, arena_high, robot_radius, dt, half_dt2, accel_limit,
                  max_steps, goal_radius, position_out, velocity_out, opos_out, ovel_out, t_out,
                  reward, reason, collision_out, out_out, h_min_out, counts, x);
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
                          uint8_t *done,
                          uint8_t *terminated, uint8_t *truncated, int64_t *ended) {
    if (d < 2 || d > T2D_MAX_DIM || m < 0 || m > T2D_MAX_SLOTS) return -1;
    if (done && (!terminated || !truncated || !ended)) return -1;
    const int team_max = threads > 1 ? threads : 1;
    memset(counts, 0, sizeof(int64_t) * 5 * team_max);
    const float robot = (float)robot_radius, dtf = (float)dt, h2 = (float)half_dt2,
                limit = (float)accel_limit, goal_r = (float)goal_radius;
    void (*range)(int64_t, int64_t, PHYSICS_PARAMS) =
        d == 2 ? (m == 6 ? physics_range_2_6 : physics_range_2) : physics_range_3;
#define CALL_RANGE(lo, hi, counts_, x_)                                                       \
    range(lo, hi, m, fused, position, velocity, goal, opos, ovel, orad, omask, t, action,     \
          arena_low, arena_high, robot, dtf, h2, limit, max_steps, goal_r, position_out,      \
          velocity_out, opos_out, ovel_out, t_out, reward, reason, collision_out, out_out,    \
          h_min_out, counts_, x_)
    StepExtras extras[T2D_MAX_TEAM];
    int64_t bounds[T2D_MAX_TEAM + 1];
    int team = 1;
    for (int q = 0; q < T2D_MAX_TEAM; q++)
        extras[q] = (StepExtras){obs, obs_copy, done, terminated, truncated, ended, 0};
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
    int64_t total_ended = 0;
    for (int q = 0; q < team; q++) { /* each thread wrote its ended envs from its lo on */
        if (ended && total_ended != bounds[q] - start)
            memmove(ended + start + total_ended, ended + bounds[q],
                    sizeof(int64_t) * extras[q].ended_count);
        total_ended += extras[q].ended_count;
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

/* scenes._place for one slot: the first of the 16 candidates clear of start and goal (the
 * first candidate when none is); returns whether one is, its position in pos. */
static int place_slot(const float *raw, float radius, const float *start, const float *goal,
                      int d, float start_gap, const LayoutConsts *c, float *pos) {
    const float clear_r = radius + c->robot_radius;
    const float start_r = clear_r + start_gap, goal_r = clear_r + c->clearance;
    const float start_sq = start_r * start_r, goal_sq = goal_r * goal_r;
    int first = -1;
    for (int q = 0; q < T2D_CANDIDATES && first < 0; q++) {
        float cand[T2D_MAX_DIM];
        for (int i = 0; i < d; i++) cand[i] = raw[q * d + i] * c->arena2 - c->arena;
        const float to_start = sq_dist(cand, start, d), to_goal = sq_dist(cand, goal, d);
        if ((to_goal >= goal_sq) & (to_start >= start_sq)) first = q;
    }
    const int q = first < 0 ? 0 : first;
    for (int i = 0; i < d; i++) pos[i] = raw[q * d + i] * c->arena2 - c->arena;
    return first >= 0;
}

/* sample_layouts after its draws (the u_* and raw tensors, as drawn there), for n respawned
 * envs, written in place (``Toy2DWorld._place``) into row rows[q] of the world's (N, ...)
 * tensors, with the derived clearance radii and reflection boxes when clearance is not NULL,
 * and the scene id and a zero step count (scene_out, t_out).
 * Scene ids: 0 open, 1 single, 2 multi, 3 dynamic, 4 dynamic_fast. Returns how many of the
 * rows have a moving obstacle outside dynamic_fast (the spawns the backup certificate
 * checks), or -1 for dimensions it does not hold. */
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
    const int fused = c->fused;
    int64_t moving_rows = 0;
    for (int64_t q = 0; q < n; q++) {
        const int64_t k = rows[q], sid = scene_ids[q];
        const int single = sid == 1, multi = sid == 2, fast = sid == 4, dyn = sid == 3 || fast;
        float start[T2D_MAX_DIM], goal[T2D_MAX_DIM];
        for (int i = 0; i < d; i++) start[i] = c->spawn_low + c->spawn_span * u_start[q * d + i];
        /* the goal: the first candidate far enough from the start, else the farthest */
        int pick = -1, far = 0;
        float far_sq = 0.0f;
        for (int s = 0; s < T2D_CANDIDATES; s++) {
            float cand[T2D_MAX_DIM];
            for (int i = 0; i < d; i++)
                cand[i] = c->spawn_low + c->spawn_span * u_goal[(q * T2D_CANDIDATES + s) * d + i];
            const float sq = sq_dist(cand, start, d);
            if (pick < 0 && sq >= c->min_goal_sq) pick = s;
            if (s == 0 || sq > far_sq) { /* argmax: the first largest */
                far_sq = sq;
                far = s;
            }
        }
        if (pick < 0) pick = far;
        for (int i = 0; i < d; i++)
            goal[i] = c->spawn_low + c->spawn_span * u_goal[(q * T2D_CANDIDATES + pick) * d + i];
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
        const float along = c->along_low + c->along_span * u_along[q];
        const float offset = c->offset_low + c->offset_span * u_offset[q];
        for (int i = 0; i < d; i++)
            near[i] = (start[i] + along * line[i]) + offset * (perp[i] / perp_len);
        scene_out[k] = sid;
        t_out[k] = 0;
        for (int i = 0; i < d; i++) {
            position[k * d + i] = start[i];
            velocity[k * d + i] = 0.0f;
            goal_out[k * d + i] = goal[i];
        }
        int has_moving = 0;
        for (int j = 0; j < m; j++) {
            const int64_t s = q * m + j, w = k * m + j;
            const float static_r = c->static_low + c->static_span * u_static_r[s];
            const float moving_r = c->moving_low + c->moving_span * u_moving_r[s];
            const float *raw = raw_cands + s * T2D_CANDIDATES * d;
            const int moving = dyn && j < moving_count[q];
            float pos[T2D_MAX_DIM] = {0.0f, 0.0f, 0.0f}, vel[T2D_MAX_DIM] = {0.0f, 0.0f, 0.0f};
            float radius = 0.0f;
            int on = 0;
            if (j == 0 && (single || multi)) {
                on = 1;
                for (int i = 0; i < d; i++) pos[i] = near[i];
                radius = static_r;
            } else if (multi && j < multi_count[q]) {
                on = place_slot(raw, static_r, start, goal, d, c->clearance, c, pos);
                radius = static_r;
            } else if (moving) {
                on = place_slot(raw, moving_r, start, goal, d, c->moving_clearance, c, pos);
                radius = moving_r;
            } else if (dyn && j >= 3 && j < 3 + static_count[q]) {
                on = place_slot(raw, static_r, start, goal, d, c->clearance, c, pos);
                radius = static_r;
            }
            if (on && moving) {
                const float *h = heading_raw + s * d;
                const float h_len = clamp_min_f(norm(h, d, fused), 1e-6f);
                const float speed = fast ? c->fast_low + c->fast_span * u_speed[s]
                                         : c->speed_low + c->speed_span * u_speed[s];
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
