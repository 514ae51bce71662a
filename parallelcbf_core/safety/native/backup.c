/* The backup gate of DualBarrierCBF for moving obstacles (safety/backup.py), per env, on the CPU.
 *
 * backup.py is the specification: the maneuver library, the checks (S), (M), (R), the search
 * order, the blends and the best effort are its, with the same arithmetic in the same order
 * (float32 for the robot and the static barriers, float64 for the moving obstacles), so that
 * the two make the same decisions; the tests hold them to each other. Here the checks stop at
 * the first violation and the search at the first safe maneuver, and the obstacles' predicted
 * samples are computed once per env and call, as far as some maneuver needs them.
 *
 * Built into the same library as dual_barrier.c (compiled with -ffp-contract=off and without
 * -ffast-math: no FMA, IEEE results).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define B_MAX_SLOTS 128
#define B_MAX_DIRS 26
#define B_CACHE 512 /* predicted samples kept per env; later ones are computed as needed */
#define B_MAX_BLENDS 8
#define B_STATIC_TOL 1e-4f /* backup.STATIC_TOL */

typedef struct {
    float a, dt, half_dt2, half_over_a, half_dt;
    double a64, dt64, dev_robot, eps, growth;
    double slack;      /* backup_slack: acceptance margin above the committed one */
    double burn_speed; /* a sqrt(D) dt: the most a step of burn adds to the speed */
    double half_burn;  /* a sqrt(D) dt^2 / 2: the most the action moves the robot in a step */
    int dodge_steps, nblends;
    float blends[B_MAX_BLENDS];
} GateConsts;

/* One env's data. */
#define B_CACHED_SLOTS 8 /* moving obstacles whose samples are kept; more are computed as needed */
typedef struct {
    int d, w, ms;
    int64_t k;     /* horizon: steps to keep safe */
    double margin;     /* the margin the checks use now: margin_low or margin_acc */
    double margin_low; /* eps + growth k: a committed maneuver is re-verified with it */
    double margin_acc; /* margin_low + slack: what a new acceptance or search needs */
    float static_need; /* (S) at a burn state: h_soft >= this (-STATIC_TOL, + slack with the
                          acceptance margin) */
    /* moving obstacles (float64): offset into the box, velocity, box, clearance radius */
    double y0[B_MAX_SLOTS][3], vel[B_MAX_SLOTS][3], low[B_MAX_SLOTS][3], width[B_MAX_SLOTS][3];
    double inv_width[B_MAX_SLOTS][3], radius[B_MAX_SLOTS], speed[B_MAX_SLOTS];
    double speed_l1[B_MAX_SLOTS]; /* sum of |v_i|: bounds the bend of a reflection in a step */
    int finite[B_MAX_SLOTS][3];
    /* static obstacles (float32) and walls */
    float so[B_MAX_SLOTS][3], sov[B_MAX_SLOTS][3], sr[B_MAX_SLOTS];
    int splanar[B_MAX_SLOTS];
    float lo[3], hi[3];
    /* predicted samples of obstacle w at steps 0 .. cached[w] - 1: position, cell */
    int cached[B_CACHED_SLOTS];
    double pos[B_CACHED_SLOTS][B_CACHE][3], cell[B_CACHED_SLOTS][B_CACHE][3];
} Env;

static inline float bk_min_f(float x, float y) { return y < x ? y : x; }
static inline float bk_max_f(float x, float y) { return y > x ? y : x; }
static inline float bk_sign(float w) { return w > 0.0f ? 1.0f : (w < 0.0f ? -1.0f : 0.0f); }

static inline float bk_braking_distance(float s, const GateConsts *c) {
    return s * s * c->half_over_a + s * c->half_dt;
}

/* backup.fold for one axis: the position offset, and the cell through *cell. */
static inline double bk_fold(double y, double width, double inv_width, int finite,
                             double *cell) {
    double q = floor(y * inv_width);
    double z = y - (finite ? width : 0.0) * q;
    *cell = q;
    return (finite && q - 2.0 * floor(0.5 * q) != 0.0) ? width - z : z;
}

/* Min static braking barrier h_soft (static obstacles and walls) at (p, v), float32 as
 * barriers.barrier_rows; planar slots: no vertical component. */
static float static_soft_min(const GateConsts *c, const Env *e, const float *p, const float *v) {
    const int d = e->d;
    float best = INFINITY;
    for (int j = 0; j < e->ms; j++) {
        float gap_sq = 0.0f;
        for (int i = 0; i < d; i++) {
            float r, w;
            if (i == 2 && e->splanar[j]) {
                r = 0.0f;
                w = 0.0f;
            } else {
                r = p[i] - e->so[j][i];
                w = v[i] - e->sov[j][i];
            }
            float reach = bk_sign(w) * bk_braking_distance(fabsf(w), c);
            float off = bk_min_f(bk_max_f(-r, bk_min_f(reach, 0.0f)), bk_max_f(reach, 0.0f));
            float q = r + off;
            gap_sq = gap_sq + q * q;
        }
        float soft = sqrtf(gap_sq) - e->sr[j] - 1e-3f;
        best = bk_min_f(best, soft);
    }
    for (int i = 0; i < d; i++) {
        float to_high = e->hi[i] - p[i], to_low = p[i] - e->lo[i];
        float up = bk_max_f(v[i], 0.0f), down = bk_max_f(-v[i], 0.0f);
        best = bk_min_f(best, to_high - bk_braking_distance(up, c) - 1e-3f);
        best = bk_min_f(best, to_low - bk_braking_distance(down, c) - 1e-3f);
    }
    return best;
}

/* Screens for (S) along a maneuver: static obstacle j (and each wall) provably keeps
 * h_soft >= 0 for steps <= its entry. From h_soft >= |r| - |offset| - R - eps, the robot moving
 * at most `step` per step and its braking box within sqrt(D) b(vmax); the slack covers the
 * float32 rounding of the exact value. */
typedef struct {
    double obstacle[B_MAX_SLOTS], high[3], low[3];
} StaticScreen;

static void static_screen(const GateConsts *c, const Env *e, const float *p, double vmax,
                          StaticScreen *S) {
    const int d = e->d;
    const double step = vmax * c->dt64 + c->half_burn;
    const double b = vmax * vmax * (0.5 / c->a64) + vmax * (0.5 * c->dt64);
    const double slack = 1e-4 + 1e-3 + (double)e->static_need + (double)B_STATIC_TOL;
    for (int j = 0; j < e->ms; j++) {
        double gap = 0.0;
        for (int i = 0; i < d; i++) {
            if (i == 2 && e->splanar[j]) continue;
            double r = (double)p[i] - (double)e->so[j][i];
            gap = gap + r * r;
        }
        S->obstacle[j] = (sqrt(gap) - sqrt((double)d) * b - (double)e->sr[j] - slack) / step;
    }
    for (int i = 0; i < d; i++) {
        S->high[i] = ((double)e->hi[i] - (double)p[i] - b - slack) / step;
        S->low[i] = ((double)p[i] - (double)e->lo[i] - b - slack) / step;
    }
}

/* static_soft_min >= 0 at step j of a maneuver screened by S: only the barriers the screen
 * does not clear are computed (the same float32 values as static_soft_min). */
static int static_ok_screened(const GateConsts *c, const Env *e, const float *p, const float *v,
                              double j, const StaticScreen *S) {
    const int d = e->d;
    for (int k = 0; k < e->ms; k++) {
        if (j <= S->obstacle[k]) continue;
        float gap_sq = 0.0f;
        for (int i = 0; i < d; i++) {
            float r, w;
            if (i == 2 && e->splanar[k]) {
                r = 0.0f;
                w = 0.0f;
            } else {
                r = p[i] - e->so[k][i];
                w = v[i] - e->sov[k][i];
            }
            float reach = bk_sign(w) * bk_braking_distance(fabsf(w), c);
            float off = bk_min_f(bk_max_f(-r, bk_min_f(reach, 0.0f)), bk_max_f(reach, 0.0f));
            float q = r + off;
            gap_sq = gap_sq + q * q;
        }
        if (sqrtf(gap_sq) - e->sr[k] - 1e-3f < e->static_need) return 0;
    }
    for (int i = 0; i < d; i++) {
        if (j > S->high[i]) {
            float up = bk_max_f(v[i], 0.0f);
            if ((e->hi[i] - p[i]) - bk_braking_distance(up, c) - 1e-3f < e->static_need) return 0;
        }
        if (j > S->low[i]) {
            float down = bk_max_f(-v[i], 0.0f);
            if ((p[i] - e->lo[i]) - bk_braking_distance(down, c) - 1e-3f < e->static_need)
                return 0;
        }
    }
    return 1;
}

/* The static obstacles' and walls' (h_hard, h_soft) minima at the state after u from (p, v),
 * as barriers.next_barriers on the static view (planar slots: no vertical component). */
static void static_next_barriers(const GateConsts *c, const Env *e, const float *p,
                                 const float *v, const float *u, float *hard_out,
                                 float *soft_out) {
    const int d = e->d;
    float p1[3], v1[3];
    for (int i = 0; i < d; i++) {
        p1[i] = p[i] + v[i] * c->dt + u[i] * c->half_dt2;
        v1[i] = v[i] + u[i] * c->dt;
    }
    float hard = INFINITY;
    for (int j = 0; j < e->ms; j++) {
        float dist_sq = 0.0f;
        for (int i = 0; i < d; i++) {
            if (i == 2 && e->splanar[j]) continue;
            float r = p1[i] - (e->so[j][i] + e->sov[j][i] * c->dt);
            dist_sq = dist_sq + r * r;
        }
        hard = bk_min_f(hard, dist_sq - e->sr[j] * e->sr[j]);
    }
    for (int i = 0; i < d; i++) {
        hard = bk_min_f(hard, e->hi[i] - p1[i]);
        hard = bk_min_f(hard, p1[i] - e->lo[i]);
    }
    *hard_out = hard;
    *soft_out = static_soft_min(c, e, p1, v1);
}

/* The checks from here on with the acceptance margin (1) or the committed one (0). */
static inline void use_margin(Env *e, int acceptance, const GateConsts *c) {
    e->margin = acceptance ? e->margin_acc : e->margin_low;
    e->static_need = -B_STATIC_TOL + (acceptance ? (float)c->slack : 0.0f);
}

/* Obstacle w's predicted absolute position and cell per axis, `step` steps from now. */
static inline void predict(const GateConsts *c, const Env *e, int w, int64_t step, double *pos,
                           double *cell) {
    const double t = (double)step * c->dt64;
    for (int i = 0; i < e->d; i++) {
        double y = e->y0[w][i] + e->vel[w][i] * t;
        pos[i] = bk_fold(y, e->width[w][i], e->inv_width[w][i], e->finite[w][i], &cell[i]) +
                 e->low[w][i];
    }
}

/* Obstacle w's sample at `step`: pointers into the cache (filled up to it) or into the
 * scratch arrays given. */
static inline void sample(const GateConsts *c, Env *e, int w, int64_t step, double *pos_scratch,
                          double *cell_scratch, const double **pos, const double **cell) {
    if (w < B_CACHED_SLOTS && step < B_CACHE) {
        while (e->cached[w] <= step) {
            predict(c, e, w, e->cached[w], e->pos[w][e->cached[w]], e->cell[w][e->cached[w]]);
            e->cached[w]++;
        }
        *pos = e->pos[w][step];
        *cell = e->cell[w][step];
        return;
    }
    predict(c, e, w, step, pos_scratch, cell_scratch);
    *pos = pos_scratch;
    *cell = cell_scratch;
}

/* (M) for obstacle w over one step: the robot from p_prev to p_now while the obstacle goes
 * from sample s - 1 to sample s. */
static inline __attribute__((always_inline)) int chord_clear_one(const GateConsts *c, Env *e,
                                                                  int w, int64_t s,
                                                                  const float *p_prev,
                                                                  const float *p_now) {
    double sp[3], sc[3], np_[3], nc[3];
    const double *op, *cp, *on, *cn;
    sample(c, e, w, s - 1, sp, sc, &op, &cp);
    sample(c, e, w, s, np_, nc, &on, &cn);
    double rp[3], rn[3], chord = 0.0, pp = 0.0, nn = 0.0, bend = 0.0;
    for (int i = 0; i < e->d; i++) {
        rp[i] = (double)p_prev[i] - op[i];
        rn[i] = (double)p_now[i] - on[i];
    }
    for (int i = 0; i < e->d; i++)
        if (cn[i] != cp[i]) { /* reflected within the step: the path bends off its chord */
            const double y0 = e->y0[w][i] + e->vel[w][i] * ((double)(s - 1) * c->dt64);
            const double y1 = e->y0[w][i] + e->vel[w][i] * ((double)s * c->dt64);
            const double face = e->width[w][i] * (cn[i] > cp[i] ? cn[i] : cp[i]);
            const double a = fabs(face - y0), b = fabs(y1 - face);
            bend = bend + (a + b > 0.0 ? 2.0 * a * b / (a + b) : 0.0);
        }
    for (int i = 0; i < e->d; i++) {
        double diff = rn[i] - rp[i];
        chord = chord + diff * diff;
    }
    for (int i = 0; i < e->d; i++) pp = pp + rp[i] * rp[i];
    for (int i = 0; i < e->d; i++) nn = nn + rn[i] * rn[i];
    double dev = c->dev_robot + bend;
    double reach = e->radius[w] + e->margin + dev;
    double need = reach * reach + 0.25 * chord;
    return pp >= need && nn >= need;
}

/* The time of obstacle w's face on axis i, counted from now (as backup._breakpoints). */
static inline double face_time(const Env *e, int w, int i, double face) {
    return (face * e->width[w][i] - e->y0[w][i]) / e->vel[w][i];
}

/* (R): the first time (steps from now) in [start, k] at which a moving obstacle's polyline
 * comes within R + m of the rest point p; INFINITY if never. As
 * backup._rest_first_violation. An obstacle that cannot reach p in time is skipped. */
#define B_MAX_SEGMENTS 100000
typedef struct {
    int w;         /* the moving obstacle of the first violation, -1 for a static one */
    double at[3];  /* the robot's position minus the obstacle's then */
} Threat;

static double rest_first_violation(const GateConsts *c, Env *e, const float *p, double start,
                                   Threat *threat) {
    const int d = e->d;
    const double dt = c->dt64;
    const double end = (double)e->k * dt;
    const double t_start = start * dt;
    double best = INFINITY;
    double pr[3];
    for (int i = 0; i < d; i++) pr[i] = (double)p[i];
    for (int w = 0; w < e->w; w++) {
        const double rho = (e->radius[w] + e->margin) * (e->radius[w] + e->margin);
        { /* too far to reach p before the horizon ends (path length <= speed time) */
            double at[3], cell[3], gap = 0.0;
            double t0 = t_start;
            for (int i = 0; i < d; i++) {
                double y = e->y0[w][i] + e->vel[w][i] * t0;
                at[i] = bk_fold(y, e->width[w][i], e->inv_width[w][i], e->finite[w][i],
                                &cell[i]) + e->low[w][i];
                double r = pr[i] - at[i];
                gap = gap + r * r;
            }
            double travel = e->speed[w] * (end - t_start) + e->radius[w] + e->margin + 1e-6;
            if (gap > travel * travel) continue;
        }
        double next_t[3], face[3], step_face[3];
        int active[3];
        for (int i = 0; i < d; i++) {
            const double v = e->vel[w][i];
            active[i] = e->finite[w][i] && v != 0.0;
            next_t[i] = INFINITY;
            if (!active[i]) continue;
            step_face[i] = v > 0 ? 1.0 : -1.0;
            /* the first face after t_start: a guess from the cell there, then exact */
            double q = floor((e->y0[w][i] + v * t_start) * e->inv_width[w][i]);
            face[i] = v > 0 ? q + 1.0 : q;
            while (!(face_time(e, w, i, face[i]) > t_start)) face[i] += step_face[i];
            while (face_time(e, w, i, face[i] - step_face[i]) > t_start) face[i] -= step_face[i];
            next_t[i] = face_time(e, w, i, face[i]);
        }
        double lo = t_start;
        for (int guard = 0; guard < B_MAX_SEGMENTS; guard++) {
            double hi_raw = INFINITY;
            for (int i = 0; i < d; i++)
                if (active[i] && next_t[i] < hi_raw) hi_raw = next_t[i];
            const double seg_hi = hi_raw < end ? hi_raw : end;
            if (lo < seg_hi) {
                const double mid = 0.5 * (lo + seg_hi);
                double q[3], sv[3], vv = 0.0, qv = 0.0, qq = 0.0;
                for (int i = 0; i < d; i++) {
                    double cell_lo, cell_mid;
                    double at = bk_fold(e->y0[w][i] + e->vel[w][i] * lo, e->width[w][i],
                                        e->inv_width[w][i], e->finite[w][i], &cell_lo) +
                                e->low[w][i];
                    bk_fold(e->y0[w][i] + e->vel[w][i] * mid, e->width[w][i],
                            e->inv_width[w][i], e->finite[w][i], &cell_mid);
                    int backwards = e->finite[w][i] && cell_mid - 2.0 * floor(0.5 * cell_mid) != 0.0;
                    sv[i] = backwards ? -e->vel[w][i] : e->vel[w][i];
                    q[i] = pr[i] - at;
                }
                for (int i = 0; i < d; i++) vv = vv + sv[i] * sv[i];
                for (int i = 0; i < d; i++) qv = qv + q[i] * sv[i];
                for (int i = 0; i < d; i++) qq = qq + q[i] * q[i];
                const double disc = qv * qv - vv * (qq - rho);
                const double safe_vv = vv > 0.0 ? vv : 1.0;
                const double root = (qv - sqrt(disc > 0.0 ? disc : 0.0)) / safe_vv;
                const double hit_s =
                    qq < rho ? 0.0
                             : ((disc > 0.0 && root >= 0.0 && vv > 0.0) ? root : INFINITY);
                if (hit_s <= seg_hi - lo) {
                    const double t_hit = lo + hit_s;
                    if (t_hit < best) {
                        best = t_hit;
                        if (threat != NULL) {
                            threat->w = w;
                            for (int i = 0; i < d; i++) threat->at[i] = q[i] - sv[i] * hit_s;
                        }
                    }
                    break; /* this obstacle's later segments come later */
                }
            }
            if (!(hi_raw < end)) break;
            lo = hi_raw;
            for (int i = 0; i < d; i++)
                if (active[i] && next_t[i] == hi_raw) {
                    face[i] += step_face[i];
                    next_t[i] = face_time(e, w, i, face[i]);
                }
        }
    }
    return best / dt;
}

/* The steps after `step` during which obstacle w provably passes (M) (the chord's bound holds
 * at both ends): its distance to the robot at p then, less `close` per step (what the two can
 * close in one), stays above reach + close / 2. */
static inline double screen_from(const GateConsts *c, Env *e, int w, int64_t step,
                                 const float *p, double close, double reach) {
    double sp[3], sc[3], gap = 0.0;
    const double *o, *cell;
    sample(c, e, w, step, sp, sc, &o, &cell);
    for (int i = 0; i < e->d; i++) {
        double r = (double)p[i] - o[i];
        gap = gap + r * r;
    }
    return (sqrt(gap) - reach - 0.5 * close - 1e-6) / close;
}

/* The first violation (steps from now) of maneuver (dir, tau) from (p0, v0) at t0 steps from
 * now; INFINITY if it is safe within the horizon. As backup._check_chunk for one maneuver.
 * An obstacle is not checked in the steps where it provably cannot fail (M): while its
 * distance at t0, less what the two can close per step, keeps the chord's bound. */
static double check_maneuver(const GateConsts *c, Env *e, const float *p0, const float *v0,
                             int t0, const float *dir, int tau, Threat *threat) {
    const int d = e->d;
    float p[3] = {0}, v[3] = {0}, u[3] = {0}, p_prev[3] = {0};
    for (int i = 0; i < d; i++) {
        p[i] = p0[i];
        v[i] = v0[i];
    }
    if (threat != NULL) threat->w = -1;
    int rest = tau == 0;
    for (int i = 0; i < d; i++) rest &= v[i] == 0.0f;
    if (rest) return rest_first_violation(c, e, p, (double)t0, threat);
    const int64_t steps = e->k - t0 > 0 ? e->k - t0 : 0;
    /* the screens: steps j <= clear[w] need no check of obstacle w, and the static ones */
    double clear[B_MAX_SLOTS], close[B_MAX_SLOTS], reach[B_MAX_SLOTS];
    StaticScreen screen;
    {
        double speed = 0.0;
        for (int i = 0; i < d; i++) speed = speed + (double)v[i] * (double)v[i];
        speed = sqrt(speed) + (double)tau * c->burn_speed;
        if (tau > 0) static_screen(c, e, p, speed, &screen);
        for (int w = 0; w < e->w; w++) {
            close[w] = (speed + e->speed[w]) * c->dt64 + c->half_burn;
            reach[w] =
                e->radius[w] + e->margin + c->dev_robot + e->speed_l1[w] * (0.5 * c->dt64);
            clear[w] = screen_from(c, e, w, t0, p, close[w], reach[w]);
        }
    }
    for (int64_t j = 1; j <= steps; j++) {
        const int burning = j <= tau;
        for (int i = 0; i < d; i++) {
            u[i] = burning ? dir[i] * c->a : bk_min_f(bk_max_f(-v[i] / c->dt, -c->a), c->a);
            p_prev[i] = p[i];
        }
        for (int i = 0; i < d; i++) {
            p[i] = p[i] + v[i] * c->dt + u[i] * c->half_dt2;
            v[i] = v[i] + u[i] * c->dt;
        }
        for (int w = 0; w < e->w; w++) {
            if ((double)j <= clear[w]) continue;
            /* past the screen: screen again from the step's start, check it if still near */
            clear[w] = (double)(j - 1) + screen_from(c, e, w, t0 + j - 1, p_prev, close[w],
                                                     reach[w]);
            if ((double)j <= clear[w]) continue;
            if (!chord_clear_one(c, e, w, t0 + j, p_prev, p)) {
                if (threat != NULL) {
                    double sp[3], sc[3];
                    const double *o, *cell;
                    sample(c, e, w, t0 + j, sp, sc, &o, &cell);
                    threat->w = w;
                    for (int i = 0; i < d; i++) threat->at[i] = (double)p[i] - o[i];
                }
                return (double)(t0 + j);
            }
        }
        if (burning && !static_ok_screened(c, e, p, v, (double)j, &screen))
            return (double)(t0 + j);
        if (j >= tau) {
            int stopped = 1;
            for (int i = 0; i < d; i++) stopped &= v[i] == 0.0f;
            if (stopped) return rest_first_violation(c, e, p, (double)(t0 + j), threat);
        }
    }
    return INFINITY;
}

/* (M) for the first step of `u` from the env's state. */
static int first_step_clear(const GateConsts *c, Env *e, const float *p0, const float *v0,
                            const float *u) {
    float p1[3];
    for (int i = 0; i < e->d; i++) p1[i] = p0[i] + v0[i] * c->dt + u[i] * c->half_dt2;
    for (int w = 0; w < e->w; w++)
        if (!chord_clear_one(c, e, w, 1, p0, p1)) return 0;
    return 1;
}

static void directions(int d, float (*dirs)[3]) { /* as backup.directions */
    int k = 0;
    for (int i = 0; i < d; i++)
        for (int s = 0; s < 2; s++) {
            for (int j = 0; j < 3; j++) dirs[k][j] = 0.0f;
            dirs[k][i] = s == 0 ? 1.0f : -1.0f;
            k++;
        }
    int total = d == 2 ? 9 : 27;
    for (int code = 0; code < total; code++) {
        int digits[3], nonzero = 0, rem = code;
        for (int i = d - 1; i >= 0; i--) {
            digits[i] = rem % 3 - 1;
            rem /= 3;
        }
        for (int i = 0; i < d; i++) nonzero += digits[i] != 0;
        if (nonzero <= 1) continue;
        for (int i = 0; i < 3; i++) dirs[k][i] = i < d ? (float)digits[i] : 0.0f;
        k++;
    }
}

/* Maneuver indices, as backup.Library: 0 brake, 1 + g T + (tau - 1) the dodge (dirs[g], tau). */
static inline int maneuver_index(const GateConsts *c, int g, int tau) {
    return tau == 0 ? 0 : 1 + g * c->dodge_steps + (tau - 1);
}

/* The first maneuver safe from (p, v), t0 steps from now, in the order below (its index), or -1
 * where none is. Brake first, then the directions that lead away from the obstacle brake ran
 * into (at the time it did: Threat), the longest dodges first (breadth first: 1.9 tries per
 * env that needs one, on `dynamic` states, against 5.1 depth first); a burn that fails at step
 * j rules out every longer dodge in its direction (they fail there too). backup.first_safe
 * finds the same maneuver. */
static int first_safe(const GateConsts *c, Env *E, const float *p, const float *v, int t0,
                      int ndirs, float (*dirs)[3]) {
    const float zero[3] = {0.0f, 0.0f, 0.0f};
    const int d = E->d;
    Threat threat;
    const double brake = check_maneuver(c, E, p, v, t0, zero, 0, &threat);
    if (isinf(brake)) return 0;
    if (brake <= (double)t0) return -1; /* (S) fails here, or an obstacle is within reach now:
                                           every maneuver fails at its start */
    float score[B_MAX_DIRS];
    int order[B_MAX_DIRS];
    for (int k = 0; k < ndirs; k++) {
        float s = 0.0f, len = 0.0f;
        for (int i = 0; i < d; i++) {
            s = s + (threat.w >= 0 ? dirs[k][i] * (float)threat.at[i] : 0.0f);
            len = len + dirs[k][i] * dirs[k][i];
        }
        score[k] = s / sqrtf(len);
        int pos = k;
        while (pos > 0 && score[order[pos - 1]] < score[k]) {
            order[pos] = order[pos - 1];
            pos--;
        }
        order[pos] = k;
    }
    int limit[B_MAX_DIRS];
    for (int r = 0; r < ndirs; r++) limit[r] = c->dodge_steps + 1;
    for (int tau = c->dodge_steps; tau >= 1; tau--)
        for (int r = 0; r < ndirs; r++) {
            if (tau >= limit[r]) continue;
            double first = check_maneuver(c, E, p, v, t0, dirs[order[r]], tau, NULL);
            if (isinf(first)) return maneuver_index(c, order[r], tau);
            const int step = (int)(first - (double)t0);
            if (step <= tau) limit[r] = step;
        }
    return -1;
}

static int any_safe(const GateConsts *c, Env *E, const float *p, const float *v, int t0,
                    int ndirs, float (*dirs)[3]) {
    return first_safe(c, E, p, v, t0, ndirs, dirs) >= 0;
}

typedef struct {
    const float *position, *velocity, *obstacle_position, *obstacle_velocity, *obstacle_radius;
    const uint8_t *obstacle_mask, *moving, *planar;
    const float *arena_low, *arena_high;
    int arena_stride;
    const float *box_low, *box_high;
    int box_mode; /* 0: none; 1: (D,); 2: (N, D); 3: (N, M, D) */
    const void *horizon; /* NULL: default_horizon for every env */
    int horizon_bytes;   /* 4 (int32) or 8 (int64) */
    int64_t default_horizon, max_horizon;
    const float *nominal;
    /* in: the static layer's answer; out: the filter's, where the gate ran */
    float *action_io, *hard_io, *soft_io;
    uint8_t *intervened_io, *fallback_io;
    uint8_t *changed_out, *uncertified_out;
    /* the memory: the maneuver committed to at the last call (-1: none), and the state its
     * action led to; where this call's state is exactly that one, the commitment is tried
     * first. NULL: no memory. Written: this call's commitment and expected next state. */
    const int32_t *hint_in;
    const float *expect_p, *expect_v;
    const int64_t *expect_k;
    int32_t *hint_out;
    float *next_p_out, *next_v_out;
    int64_t *next_k_out;
} GateBatch;

static inline int64_t horizon_of(const GateBatch *x, int64_t env) {
    if (x->horizon == NULL) return x->default_horizon;
    if (x->horizon_bytes == 4) return ((const int32_t *)x->horizon)[env];
    return ((const int64_t *)x->horizon)[env];
}

/* Load env `e` into E; returns its number of moving obstacles. */
static int load_env(const GateConsts *c, const GateBatch *x, int m, int d, int64_t n,
                    int64_t env, Env *E, int *errors) {
    Env *e = E;
    e->d = d;
    e->w = 0;
    e->ms = 0;
    for (int w = 0; w < B_CACHED_SLOTS; w++) e->cached[w] = 0;
    e->k = horizon_of(x, env);
    if (e->k < 0 || e->k > x->max_horizon) {
        *errors |= 8;
        e->k = 0;
    }
    e->margin_low = c->eps + c->growth * (double)e->k;
    e->margin_acc = e->margin_low + c->slack;
    use_margin(e, 1, c);
    const float *lo = x->arena_low + env * x->arena_stride, *hi = x->arena_high + env * x->arena_stride;
    for (int i = 0; i < d; i++) {
        e->lo[i] = lo[i];
        e->hi[i] = hi[i];
    }
    (void)n;
    for (int j = 0; j < m; j++) {
        const int64_t slot = env * m + j;
        if (!x->obstacle_mask[slot]) continue;
        const float *o = x->obstacle_position + slot * d, *ov = x->obstacle_velocity + slot * d;
        if (x->moving[slot]) {
            int w = e->w++;
            const float *bl = NULL, *bh = NULL;
            if (x->box_mode == 1) {
                bl = x->box_low;
                bh = x->box_high;
            } else if (x->box_mode == 2) {
                bl = x->box_low + env * d;
                bh = x->box_high + env * d;
            } else if (x->box_mode == 3) {
                bl = x->box_low + slot * d;
                bh = x->box_high + slot * d;
            }
            double speed_sq = 0.0;
            if (x->planar != NULL && x->planar[slot]) *errors |= 4;
            for (int i = 0; i < d; i++) {
                double v = (double)ov[i];
                e->vel[w][i] = v;
                speed_sq = speed_sq + v * v;
                if (bl != NULL) {
                    const double width = (double)bh[i] - (double)bl[i];
                    if (!(isfinite(width) && width > 0.0)) *errors |= 1;
                    else if (fabs(v) * c->dt64 >= width) *errors |= 2;
                }
                if (bl != NULL) {
                    e->low[w][i] = (double)bl[i];
                    e->width[w][i] = (double)bh[i] - (double)bl[i];
                    e->finite[w][i] = isfinite(e->width[w][i]);
                } else {
                    e->width[w][i] = INFINITY;
                    e->finite[w][i] = 0;
                }
                if (!e->finite[w][i]) e->low[w][i] = 0.0;
                e->inv_width[w][i] = e->finite[w][i] ? 1.0 / e->width[w][i] : 0.0;
                e->y0[w][i] = (double)o[i] - e->low[w][i];
            }
            e->speed[w] = sqrt(speed_sq);
            double l1 = 0.0;
            for (int i = 0; i < d; i++) l1 = l1 + fabs(e->vel[w][i]);
            e->speed_l1[w] = l1;
            e->radius[w] = (double)x->obstacle_radius[slot];
        } else {
            int s = e->ms++;
            for (int i = 0; i < d; i++) {
                e->so[s][i] = o[i];
                e->sov[s][i] = ov[i];
            }
            e->sr[s] = x->obstacle_radius[slot];
            e->splanar[s] = x->planar != NULL && x->planar[slot];
        }
    }
    return e->w;
}

/* The committed maneuver of the last call where this call's state is exactly the state that
 * call's action led to (position and velocity bit for bit, the horizon one step on); else -1. */
static inline int32_t remembered_d(const GateBatch *x, int64_t env, int d, int64_t k,
                                   const float *p, const float *v) {
    if (x->hint_in == NULL || x->hint_in[env] < 0 || x->expect_k[env] != k) return -1;
    for (int i = 0; i < d; i++)
        if (!(x->expect_p[env * d + i] == p[i]) || !(x->expect_v[env * d + i] == v[i])) return -1;
    return x->hint_in[env];
}

/* This call's commitment (-1: none) and the state its executed action leads to. */
static inline void remember_d(const GateBatch *x, int64_t env, int d, int32_t commit, int64_t k,
                              int rolling, const float *p, const float *v, const float *u,
                              const GateConsts *c) {
    if (x->hint_out == NULL) return;
    x->hint_out[env] = commit;
    for (int i = 0; i < d; i++) {
        x->next_p_out[env * d + i] = p[i] + v[i] * c->dt + u[i] * c->half_dt2;
        x->next_v_out[env * d + i] = v[i] + u[i] * c->dt;
    }
    x->next_k_out[env] = rolling ? k : k - 1;
}

/* The gate for one env (backup.backup_gate), merged into the static layer's answer as
 * DualBarrierCBF._gate does. */
static void gate_env(const GateConsts *c, const GateBatch *x, int m, int d, int64_t n,
                     int64_t env, Env *E, int ndirs, float (*dirs)[3], int *error_bits) {
    const float *p0 = x->position + env * d, *v0 = x->velocity + env * d;
    float *out = x->action_io + env * d;
    float us[3] = {0.0f, 0.0f, 0.0f};
    for (int i = 0; i < d; i++) us[i] = out[i];
    x->changed_out[env] = 0;
    x->uncertified_out[env] = 0;
    if (x->hint_out != NULL) x->hint_out[env] = -1;
    int errors = 0;
    const int w = load_env(c, x, m, d, n, env, E, &errors);
    if (errors) {
        *error_bits |= errors;
        return;
    }
    if (w == 0 || E->k <= 0) return;
    float p1[3] = {0.0f, 0.0f, 0.0f}, v1[3] = {0.0f, 0.0f, 0.0f};
    for (int i = 0; i < d; i++) {
        p1[i] = p0[i] + v0[i] * c->dt + us[i] * c->half_dt2;
        v1[i] = v0[i] + us[i] * c->dt;
    }
    float chosen[3] = {0.0f, 0.0f, 0.0f};
    for (int i = 0; i < d; i++) chosen[i] = us[i];
    int commit = -1;
    use_margin(E, 1, c);
    if (first_step_clear(c, E, p0, v0, us)) commit = first_safe(c, E, p1, v1, 1, ndirs, dirs);
    if (commit < 0) {
        x->changed_out[env] = 1;
        /* the search order: first actions nearer the static action first (stable) */
        float firsts[B_MAX_DIRS + 1][3], dist[B_MAX_DIRS + 1];
        int order[B_MAX_DIRS + 1];
        for (int i = 0; i < d; i++)
            firsts[0][i] = bk_min_f(bk_max_f(-v0[i] / c->dt, -c->a), c->a);
        for (int k = 0; k < ndirs; k++)
            for (int i = 0; i < d; i++) firsts[k + 1][i] = dirs[k][i] * c->a;
        for (int g = 0; g <= ndirs; g++) {
            float s = 0.0f;
            for (int i = 0; i < d; i++) {
                float diff = firsts[g][i] - us[i];
                s = s + diff * diff;
            }
            dist[g] = s;
            int pos = g;
            while (pos > 0 && dist[order[pos - 1]] > s) {
                order[pos] = order[pos - 1];
                pos--;
            }
            order[pos] = g;
        }
        const float zero[3] = {0.0f, 0.0f, 0.0f};
        int found = 0, pick_g = 0, pick_tau = 0, best_g = 0, best_tau = 0;
        /* 1. the committed maneuver, re-verified with the lower margin, where this call
         *    continues the last one exactly */
        const int32_t hint = remembered_d(x, env, d, E->k, p0, v0);
        if (hint >= 0) {
            const int g = hint == 0 ? 0 : 1 + (hint - 1) / c->dodge_steps;
            const int tau = hint == 0 ? 0 : 1 + (hint - 1) % c->dodge_steps;
            use_margin(E, 0, c);
            if (isinf(check_maneuver(c, E, p0, v0, 0, g == 0 ? zero : dirs[g - 1], tau, NULL))) {
                found = 1;
                pick_g = g;
                pick_tau = tau;
            }
        }
        /* 2. the search, with the acceptance margin, then with the lower one */
        double latest = -INFINITY;
        for (int pass = 0; pass < 2 && !found; pass++) {
            use_margin(E, pass == 0, c);
            for (int r = 0; r <= ndirs && !found; r++) {
                const int g = order[r];
                const int taus = g == 0 ? 0 : c->dodge_steps;
                for (int tau = g == 0 ? 0 : 1; tau <= taus; tau++) {
                    double first =
                        check_maneuver(c, E, p0, v0, 0, g == 0 ? zero : dirs[g - 1], tau, NULL);
                    if (isinf(first)) {
                        found = 1;
                        pick_g = g;
                        pick_tau = tau;
                        break;
                    }
                    if (pass == 1 && first > latest) {
                        latest = first;
                        best_g = g;
                        best_tau = tau;
                    }
                }
            }
        }
        use_margin(E, 1, c);
        if (!found) {
            pick_g = best_g;
            pick_tau = best_tau;
            x->uncertified_out[env] = 1;
        }
        const float *dir = pick_g == 0 ? zero : dirs[pick_g - 1];
        float ub[3] = {0.0f, 0.0f, 0.0f};
        for (int i = 0; i < d; i++) ub[i] = pick_tau > 0 ? dir[i] * c->a : firsts[0][i];
        for (int i = 0; i < d; i++) chosen[i] = ub[i];
        int blended = 0;
        for (int b = 0; b < c->nblends && found && !blended; b++) {
            float u[3], q1[3], w1[3];
            for (int i = 0; i < d; i++) u[i] = ub[i] + c->blends[b] * (us[i] - ub[i]);
            if (!first_step_clear(c, E, p0, v0, u)) continue;
            for (int i = 0; i < d; i++) {
                q1[i] = p0[i] + v0[i] * c->dt + u[i] * c->half_dt2;
                w1[i] = v0[i] + u[i] * c->dt;
            }
            /* a new action: its next state must be static-certified (the static layer's
             * answer, u_s, and the backup's own first action are by their own arguments) */
            if (static_soft_min(c, E, q1, w1) < -B_STATIC_TOL) continue;
            const int near[3] = {0, pick_tau > 1 ? pick_tau - 1 : 0, pick_tau};
            for (int t = 0; t < 3 && !blended; t++)
                if (isinf(check_maneuver(c, E, q1, w1, 1, dir, near[t], NULL))) {
                    blended = 1;
                    commit = near[t] == 0 ? 0 : maneuver_index(c, pick_g - 1, near[t]);
                }
            if (blended)
                for (int i = 0; i < d; i++) chosen[i] = u[i];
        }
        if (found && !blended) /* the backup's first action: its tail is the commitment */
            commit = pick_tau <= 1 ? 0 : maneuver_index(c, pick_g - 1, pick_tau - 1);
        x->fallback_io[env] = !blended;
        for (int i = 0; i < d; i++) out[i] = chosen[i];
        static_next_barriers(c, E, p0, v0, chosen, x->hard_io + env, x->soft_io + env);
        /* intervened: the action differs from the nominal, or the nominal is not finite */
        const float *nominal = x->nominal + env * d;
        int differs = 0;
        for (int i = 0; i < d; i++) differs |= !(chosen[i] == nominal[i]);
        x->intervened_io[env] = (uint8_t)differs;
    }
    remember_d(x, env, d, commit, E->k, x->horizon == NULL, p0, v0, chosen, c);
    /* the moving obstacles' hard barrier at the next state of the executed action */
    float pn[3];
    for (int i = 0; i < d; i++) pn[i] = p0[i] + v0[i] * c->dt + chosen[i] * c->half_dt2;
    double hard = INFINITY;
    for (int k = 0; k < E->w; k++) {
        double sp[3], sc[3];
        const double *o1, *c1;
        sample(c, E, k, 1, sp, sc, &o1, &c1);
        double s = 0.0;
        for (int i = 0; i < d; i++) {
            double r = (double)pn[i] - o1[i];
            s = s + r * r;
        }
        s = s - E->radius[k] * E->radius[k];
        if (s < hard) hard = s;
    }
    if ((float)hard < x->hard_io[env]) x->hard_io[env] = (float)hard;
}

static void certify_env(const GateConsts *c, const GateBatch *x, int m, int d, int64_t n,
                        int64_t env, Env *E, int ndirs, float (*dirs)[3], int *error_bits) {
    const float *p0 = x->position + env * d, *v0 = x->velocity + env * d;
    int errors = 0;
    load_env(c, x, m, d, n, env, E, &errors);
    *error_bits |= errors;
    use_margin(E, 0, c); /* the certified set: what a committed maneuver keeps */
    x->changed_out[env] = (uint8_t)(static_soft_min(c, E, p0, v0) >= -B_STATIC_TOL &&
                                    (E->w == 0 || E->k <= 0 ||
                                     any_safe(c, E, p0, v0, 0, ndirs, dirs)));
}

/* 1 if any of the count floats is non-zero (-0.0 counts as zero), 0 if all are zero: the
 * check that lets a batch in which nothing moves skip backup_split_f32. A branch-free OR of
 * the bits without the sign, 4096 values at a time (it vectorises), stopping at the first
 * block with a non-zero one. */
int64_t backup_any_nonzero_f32(int64_t count, const float *values) {
    const uint32_t *bits = (const uint32_t *)values;
    for (int64_t start = 0; start < count; start += 4096) {
        const int64_t end = count - start < 4096 ? count : start + 4096;
        uint32_t any = 0;
        for (int64_t k = start; k < end; k++) any |= bits[k] & 0x7fffffffu;
        if (any) return 1;
    }
    return 0;
}

/* The moving slots (a real slot with a non-zero velocity) and the static layer's mask of a
 * batch, without them (backup.moving_slots, backup.static_view). Serial: cheap, and safe in
 * a forked child. Returns the number of envs with a moving obstacle. */
int64_t backup_split_f32(int64_t n, int m, int d, const float *obstacle_velocity,
                         const uint8_t *obstacle_mask, uint8_t *moving_out,
                         uint8_t *static_mask_out) {
    int64_t gated = 0;
    for (int64_t env = 0; env < n; env++) {
        int any = 0;
        for (int j = 0; j < m; j++) {
            const int64_t slot = env * m + j;
            const float *ov = obstacle_velocity + slot * d;
            int moves = 0;
            for (int i = 0; i < d; i++) moves |= ov[i] != 0.0f;
            const uint8_t mv = (uint8_t)(obstacle_mask[slot] && moves);
            moving_out[slot] = mv;
            static_mask_out[slot] = (uint8_t)(obstacle_mask[slot] && !mv);
            any |= mv;
        }
        gated += any;
    }
    return gated;
}

/* The gate (mode 0) or the certificate (mode 1, into changed_out) for envs [start, end) of a
 * batch (on `threads` OpenMP threads where built with OpenMP). In gate mode the io arrays hold
 * the static layer's answer and are overwritten with the filter's where the gate ran. Returns
 * 0; the bits of the contract errors found (validation.MOTION_ERRORS: 1 an empty or non-finite
 * box, 2 an obstacle that crosses its box in a step, 4 a planar obstacle that moves, 8 a
 * horizon outside [0, max_horizon]); -1 for arguments out of range, -2 without memory. */
int64_t backup_gate_f32(int64_t start, int64_t end, int threads, int m, int d,
                        const float *position, const float *velocity,
                        const float *obstacle_position, const float *obstacle_velocity,
                        const float *obstacle_radius, const uint8_t *obstacle_mask,
                        const uint8_t *moving, const uint8_t *planar, const float *arena_low,
                        const float *arena_high, int arena_stride, const float *box_low,
                        const float *box_high, int box_mode, const void *horizon,
                        int horizon_bytes, int64_t default_horizon, int64_t max_horizon,
                        const float *nominal, double accel_limit, double dt, int dodge_steps,
                        double margin_eps, double margin_growth, const double *blends,
                        int nblends, int mode, float *action_io, uint8_t *intervened_io,
                        uint8_t *fallback_io, float *hard_io, float *soft_io,
                        uint8_t *changed_out, uint8_t *uncertified_out, double slack,
                        const int32_t *hint_in, const float *expect_p, const float *expect_v,
                        const int64_t *expect_k, int32_t *hint_out, float *next_p_out,
                        float *next_v_out, int64_t *next_k_out) {
    if ((d != 2 && d != 3) || m < 0 || m > B_MAX_SLOTS || nblends > B_MAX_BLENDS ||
        dodge_steps < 0)
        return -1;
    GateConsts c;
    c.a = (float)accel_limit;
    c.dt = (float)dt;
    c.half_dt2 = (float)(0.5 * dt * dt);
    c.half_over_a = (float)(0.5 / accel_limit);
    c.half_dt = (float)(0.5 * dt);
    c.a64 = accel_limit;
    c.dt64 = dt;
    c.dev_robot = accel_limit * sqrt((double)d) * dt * dt / 8.0;
    c.burn_speed = accel_limit * sqrt((double)d) * dt;
    c.half_burn = accel_limit * sqrt((double)d) * dt * dt / 2.0;
    c.eps = margin_eps;
    c.growth = margin_growth;
    c.slack = slack;
    c.dodge_steps = dodge_steps;
    c.nblends = nblends;
    for (int b = 0; b < nblends; b++) c.blends[b] = (float)blends[b];
    const GateBatch x = {position,     velocity,        obstacle_position, obstacle_velocity,
                         obstacle_radius, obstacle_mask, moving,            planar,
                         arena_low,    arena_high,      arena_stride,      box_low,
                         box_high,     box_mode,        horizon,           horizon_bytes,
                         default_horizon, max_horizon,  nominal,           action_io,
                         hard_io,      soft_io,         intervened_io,     fallback_io,
                         changed_out,  uncertified_out, hint_in,           expect_p,
                         expect_v,     expect_k,        hint_out,          next_p_out,
                         next_v_out,   next_k_out};
    float dirs[B_MAX_DIRS][3];
    directions(d, dirs);
    const int ndirs = d == 2 ? 8 : 26;
    int team = 1;
#ifdef _OPENMP
    team = threads > 1 ? threads : 1;
#endif
    Env *pool = malloc((size_t)team * sizeof *pool); /* ~300 KB each: not on a stack */
    if (pool == NULL) return -2;
    int error_bits = 0;
#ifdef _OPENMP
#pragma omp parallel for num_threads(team) schedule(dynamic, 64) reduction(| : error_bits)
#endif
    for (int64_t env = start; env < end; env++) {
#ifdef _OPENMP
        Env *E = pool + omp_get_thread_num();
#else
        Env *E = pool;
#endif
        if (mode == 0)
            gate_env(&c, &x, m, d, end, env, E, ndirs, dirs, &error_bits);
        else
            certify_env(&c, &x, m, d, end, env, E, ndirs, dirs, &error_bits);
    }
    free(pool);
    int64_t error = error_bits;
#ifndef _OPENMP
    (void)threads;
#endif
    return error;
}
