/*
 * rpod_rta.c: run-time assurance (RTA) around a generated policy. Hand-written, part of the rpod C runtime;
 * `rpod codegen --rta SCENARIO.toml` copies it beside the policy with rpod_rta.h and the generated
 * rpod_rta_config.h, which gives every number of the scenario (SI units, provenance there) and the
 * arithmetic (rpod_rta_real_t: binary32 by default, binary64 with --rta-precision double).
 *
 * Specification: rpod/control/rta.py (same steps, same order); its requirements RTA-REQ-nn are traced to
 * the functions below (@req), tests/sil/test_rta_c.py checks that every requirement is implemented.
 *
 * Worst-case cost per call: one policy step, two filter evaluations (policy, then backup when it flies),
 * each at most RPOD_RTA_FILTER_SWEEPS Dykstra sweeps of 1 ball + at most N_HS_MAX half-space + 1 box
 * projections, one backup evaluation, one state prediction and the backup's rollout (at most
 * RPOD_RTA_ROLLOUT_STEPS periods); no loop runs longer than a compile-time constant.
 */
#include "rpod_rta.h"

#include <stddef.h>
#include <stdint.h>

typedef rpod_rta_real_t rta_real; /* the RTA's arithmetic (rpod_rta_config.h) */

/* A constant in the RTA's arithmetic: every use below is a small dyadic number, 1e-12 or 1e9, which the
 * conversion gives exactly as the literal with an f suffix would in binary32. */
#define RTA_LIT(x) ((rta_real)(x))

/* ---------------------------------------------------------------- scenario constants (rpod_rta_config.h) */
static const rta_real k_dt = RPOD_RTA_DT;                        /* control period, s */
static const rta_real k_mass = RPOD_RTA_MASS;                    /* chaser mass, kg */
static const rta_real k_f_max[3] = RPOD_RTA_F_MAX;               /* force limits, N (I) */
static const rta_real k_l_max[3] = RPOD_RTA_L_MAX;               /* torque limits, N*m (I) */
static const rta_real k_port_body[3] = RPOD_RTA_PORT_BODY;       /* chaser port r_c in B, m */
static const rta_real k_port_target[3] = RPOD_RTA_PORT_TARGET;   /* target port r_t in I, m */
static const rta_real k_n_axis[3] = RPOD_RTA_N_AXIS;             /* target docking axis n (unit, I) */
static const rta_real k_e[2][3] = RPOD_RTA_E_AXES;               /* unit axes across n */
static const rta_real k_inertia[3][3] = RPOD_RTA_INERTIA;        /* J, kg*m^2 (B) */
static const rta_real k_inertia_inv[3][3] = RPOD_RTA_INERTIA_INV; /* J^-1 */
static const rta_real k_box_lo[3] = RPOD_RTA_BOX_LO;             /* keep-out box, m (I) */
static const rta_real k_box_hi[3] = RPOD_RTA_BOX_HI;

/* [constraints] */
static const rta_real k_speed_v0 = RPOD_RTA_SPEED_V0;                 /* m/s */
static const rta_real k_speed_k = RPOD_RTA_SPEED_K;                   /* 1/s */
static const rta_real k_corridor_r0 = RPOD_RTA_CORRIDOR_R0;           /* cone radius in the port plane, m */
static const rta_real k_corridor_tan = RPOD_RTA_CORRIDOR_TAN;         /* tan(half angle) */
static const rta_real k_fov_min_range = RPOD_RTA_FOV_MIN_RANGE;       /* m */
static const rta_real k_plume_activation = RPOD_RTA_PLUME_ACTIVATION; /* m: plume range + activation buffer */
static const rta_real k_plume_max = RPOD_RTA_PLUME_MAX;               /* max braking force, N */

/* [rta] */
static const rta_real k_speed_decay = RPOD_RTA_SPEED_DECAY;
static const rta_real k_corridor_decay = RPOD_RTA_CORRIDOR_DECAY;
static const rta_real k_lookahead = RPOD_RTA_LOOKAHEAD;                     /* s */
static const rta_real k_corridor_activation = RPOD_RTA_CORRIDOR_ACTIVATION; /* m */
static const rta_real k_tighten_speed = RPOD_RTA_TIGHTEN_SPEED;             /* m/s */
static const rta_real k_tighten_corridor = RPOD_RTA_TIGHTEN_CORRIDOR;       /* m */
static const rta_real k_tighten_plume = RPOD_RTA_TIGHTEN_PLUME;             /* N */
static const rta_real k_handback_min_range = RPOD_RTA_HANDBACK_MIN_RANGE;   /* m: no hand-back closer */
static const rta_real k_recover_rate = RPOD_RTA_RECOVER_RATE;         /* rad/s, port within k_recover_fov_range */
static const rta_real k_recover_rate_far = RPOD_RTA_RECOVER_RATE_FAR; /* rad/s, farther out */
static const rta_real k_recover_range = RPOD_RTA_RECOVER_RANGE;       /* m: line-of-sight bound out to here */
static const rta_real k_recover_fov_range = RPOD_RTA_RECOVER_FOV_RANGE; /* m: full bound out to here */
static const rta_real k_recover_cos_fov = RPOD_RTA_RECOVER_COS_FOV;     /* cos(recover_fov_deg) */
static const rta_real k_rollout_cos_fov = RPOD_RTA_ROLLOUT_COS_FOV;     /* cos(rollout_fov_deg) */
static const rta_real k_recover_corridor_range = RPOD_RTA_RECOVER_CORRIDOR_RANGE; /* m */
static const rta_real k_corridor_range = RPOD_RTA_CORRIDOR_RANGE; /* m: the corridor constraint's range */
static const rta_real k_fov_range = RPOD_RTA_FOV_RANGE;           /* m: the field-of-view constraint's outer range */

/* backup ([baseline], rpod.control.baseline) */
static const rta_real k_gain[3][2] = RPOD_RTA_GAIN;        /* per axis [K_pos (1/s^2), K_vel (1/s)] */
static const rta_real k_origin[3] = RPOD_RTA_ORIGIN;       /* LQR origin (CoM), m (I) */
static const rta_real k_steer_limit = RPOD_RTA_STEER_LIMIT; /* m */
static const rta_real k_r_des_rc[3] = RPOD_RTA_R_DES_RC;   /* R(q_des) r_c, m */
static const rta_real k_q_des[4] = RPOD_RTA_Q_DES;         /* docked attitude */
static const rta_real k_angle = RPOD_RTA_K_ANGLE;          /* rate command per rad of error, 1/s */
static const rta_real k_rate = RPOD_RTA_K_RATE;            /* acceleration per rad/s of rate error, 1/s */
static const rta_real k_max_rate = RPOD_RTA_MAX_RATE;      /* rate command limit, rad/s */

#define N_HS_MAX 5 /* 4 corridor + 1 plume half-spaces */

/* The largest magnitude of a measured or estimated state component (SI units) taken as a state (rpod.control.rta
 * STATE_MAX): far beyond any state of a docking, small enough that no product of the checks overflows. */
#define RTA_STATE_MAX RTA_LIT(1.0e9)

/* The explicit recoverable set E ([rta] explicit_*): one box per band of port distance, band b holding
 * k_band_range[b - 1] <= d < k_band_range[b] (m). */
static const rta_real k_band_range[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_RANGE;        /* m */
static const rta_real k_band_rate[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_RATE;          /* rad/s */
static const rta_real k_band_speed_fraction[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_SPEED_FRACTION;
static const rta_real k_band_cone_tan[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_CONE_TAN;
static const rta_real k_band_closing_min[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_CLOSING_MIN;       /* m/s */
static const rta_real k_band_closing_max[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_CLOSING_MAX;       /* m/s */
static const rta_real k_band_lateral_speed[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_LATERAL_SPEED;   /* m/s */
static const rta_real k_band_cos_half_attitude[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_COS_HALF_ATTITUDE;
static const rta_real k_band_cos_los[RPOD_RTA_EXPLICIT_BANDS] = RPOD_RTA_BAND_COS_LOS;

/* ---------------------------------------------------------------- arithmetic without libm */

#if RPOD_RTA_REAL_IS_DOUBLE
#define RTA_HALF_PI 1.5707963267948966 /* pi / 2 */

/** Square root of x >= 0 (0 for x <= 0): initial guess from the exponent bits (relative error < 6.1 %),
 * then RPOD_RTA_SQRT_ITERATIONS Newton steps (the error squares each step: < 1e-16 after 4), subnormals
 * scaled by 2^1000 first. Measured against libm over 10^6 random and edge values: <= 1 ulp
 * (tests/sil/test_rta_c.py).
 * @req RTA-REQ-17
 */
static rta_real rta_sqrt(rta_real x)
{
    union { double d; uint64_t u; } b;
    rta_real y;
    rta_real scale = 1.0;
    int i;
    if (!(x > 0.0)) {
        return 0.0;
    }
    if (x < 1.0e-290) {
        x *= 1.0715086071862673e301;   /* 2^1000 */
        scale = 3.0549363634996047e-151;   /* 2^-500 */
    }
    b.d = x;
    b.u = (b.u >> 1) + 0x1FF8000000000000u;
    y = b.d;
    for (i = 0; i < RPOD_RTA_SQRT_ITERATIONS; ++i) {
        y = 0.5 * (y + x / y);
    }
    return y * scale;
}
#else
#define RTA_HALF_PI 1.5707963705062866f /* pi / 2 rounded to binary32 */

/** Square root of x >= 0 (0 for x <= 0) in binary32: initial guess from the exponent bits (relative error
 * < 6.1 %), then RPOD_RTA_SQRT_ITERATIONS Newton steps (the error squares each step: < 2e-10 after 3),
 * subnormals scaled by 2^64 first.
 * @req RTA-REQ-17
 */
static rta_real rta_sqrt(rta_real x)
{
    union { float d; uint32_t u; } b;
    rta_real y;
    rta_real scale = 1.0f;
    int i;
    if (!(x > 0.0f)) {
        return 0.0f;
    }
    if (x < 1.0e-30f) {
        x *= 1.8446744e19f;   /* 2^64 */
        scale = 2.3283064e-10f;   /* 2^-32 */
    }
    b.d = x;
    b.u = (b.u >> 1) + 0x1FC00000u;
    y = b.d;
    for (i = 0; i < RPOD_RTA_SQRT_ITERATIONS; ++i) {
        y = 0.5f * (y + x / y);
    }
    return y * scale;
}
#endif

/** atan(t) for 0 <= t <= 1: two argument halvings atan(t) = 2 atan(t / (1 + sqrt(1 + t^2))) bring t below
 * tan(pi/16) = 0.199, then RPOD_RTA_ATAN_TERMS terms of the odd Taylor series (remainder
 * < t^(2 n + 1) / (2 n + 1) for n terms: < 2e-9 for the 5 of binary32, < 2e-19 for the 12 of binary64).
 * @req RTA-REQ-17
 */
static rta_real rta_atan01(rta_real t)
{
    rta_real t2;
    rta_real s;
    rta_real p;
    int k;
    t = t / (RTA_LIT(1.0) + rta_sqrt(RTA_LIT(1.0) + t * t));
    t = t / (RTA_LIT(1.0) + rta_sqrt(RTA_LIT(1.0) + t * t));
    t2 = t * t;
    s = RTA_LIT(0.0);
    p = t;
    for (k = 0; k < RPOD_RTA_ATAN_TERMS; ++k) {
        int32_t odd = (2 * k) + 1;
        rta_real term = p / (rta_real)odd;
        s = ((k & 1) == 0) ? (s + term) : (s - term);
        p *= t2;
    }
    return RTA_LIT(4.0) * s;
}

/** atan2(y, x) for y >= 0, x >= 0, not both 0 (0 then).
 * @req RTA-REQ-13 RTA-REQ-17
 */
static rta_real rta_atan2_q1(rta_real y, rta_real x)
{
    if (!(y > RTA_LIT(0.0)) && !(x > RTA_LIT(0.0))) {
        return RTA_LIT(0.0);
    }
    if (y <= x) {
        return rta_atan01(y / x);
    }
    return RTA_HALF_PI - rta_atan01(x / y);
}

/** v limited to [lo, hi].
 * @req RTA-REQ-05 RTA-REQ-13
 */
static rta_real clampd(rta_real v, rta_real lo, rta_real hi)
{
    return (v < lo) ? lo : ((v > hi) ? hi : v);
}

/** The dot product a . b.
 * @req RTA-REQ-02 RTA-REQ-03 RTA-REQ-07
 */
static rta_real dot3(const rta_real a[3], const rta_real b[3])
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/** The Euclidean norm |a| (rta_sqrt).
 * @req RTA-REQ-02 RTA-REQ-07
 */
static rta_real norm3(const rta_real a[3])
{
    return rta_sqrt(dot3(a, a));
}

/** c = a x b (c may alias a or b).
 * @req RTA-REQ-10 RTA-REQ-13
 */
static void cross3(const rta_real a[3], const rta_real b[3], rta_real c[3])
{
    rta_real c0 = a[1] * b[2] - a[2] * b[1];
    rta_real c1 = a[2] * b[0] - a[0] * b[2];
    rta_real c2 = a[0] * b[1] - a[1] * b[0];
    c[0] = c0;
    c[1] = c1;
    c[2] = c2;
}

/** R(q) v (sign = +1) or R(q)^T v (sign = -1), q scalar-first: v + w t + u x t with t = 2 u x v.
 * @req RTA-REQ-03 RTA-REQ-07 RTA-REQ-13
 */
static void rotate(const rta_real q[4], rta_real sign, const rta_real v[3], rta_real out[3])
{
    rta_real u[3];
    rta_real t[3];
    rta_real c[3];
    int i;
    u[0] = sign * q[1];
    u[1] = sign * q[2];
    u[2] = sign * q[3];
    cross3(u, v, t);
    for (i = 0; i < 3; ++i) {
        t[i] = RTA_LIT(2.0) * t[i];
    }
    cross3(u, t, c);
    for (i = 0; i < 3; ++i) {
        out[i] = v[i] + q[0] * t[i] + c[i];
    }
}

/** Port position relative to the target port r_p and port velocity v_p = v + R (w x r_c), m and m/s (I).
 * @req RTA-REQ-02 RTA-REQ-03 RTA-REQ-07
 */
static void port_state(const rta_real x[13], rta_real r_p[3], rta_real v_p[3])
{
    rta_real rc[3];
    rta_real wr_b[3];
    rta_real wr[3];
    int i;
    rotate(&x[6], RTA_LIT(1.0), k_port_body, rc);
    cross3(&x[10], k_port_body, wr_b);
    rotate(&x[6], RTA_LIT(1.0), wr_b, wr);
    for (i = 0; i < 3; ++i) {
        r_p[i] = x[i] + rc[i] - k_port_target[i];
        v_p[i] = x[3 + i] + wr[i];
    }
}

/* ---------------------------------------------------------------- filter */

/* The filter's constraints in force space: the speed ball |F - c| <= r and half-spaces a . F <= b. */
typedef struct {
    rta_real ball_c[3];
    rta_real ball_r;
    rta_real a[N_HS_MAX][3];
    rta_real b[N_HS_MAX];
    int32_t bit[N_HS_MAX];
    int32_t n_hs;
} sets_t;

typedef struct {
    rta_real force[3];
    int32_t feasible;
    int32_t changed;
    int32_t active;
    int32_t predicted;
} filter_t;

/** The exact sets and their tightened versions at x; returns 0 if the tightened speed ball is empty.
 * @req RTA-REQ-02 RTA-REQ-03 RTA-REQ-04
 */
static int32_t filter_sets(const rta_real x[13], sets_t *exact, sets_t *tight)
{
    rta_real r_p[3];
    rta_real v_p[3];
    rta_real pp[3];
    rta_real p0[3];
    rta_real now[3];
    rta_real fmax_norm;
    rta_real d;
    rta_real d_next;
    rta_real h_s;
    rta_real s_max;
    rta_real m_dt = k_mass / k_dt;
    int32_t ok = 1;
    int i;
    port_state(x, r_p, v_p);
    fmax_norm = norm3(k_f_max);
    for (i = 0; i < 3; ++i) {
        pp[i] = r_p[i] + v_p[i] * k_dt;
    }
    d = norm3(r_p);
    d_next = norm3(pp) - fmax_norm * k_dt * k_dt / (RTA_LIT(2.0) * k_mass);
    h_s = k_speed_v0 + k_speed_k * d - norm3(&x[3]);
    s_max = k_speed_v0 + k_speed_k * d_next - (RTA_LIT(1.0) - k_speed_decay) * h_s;
    for (i = 0; i < 3; ++i) {
        exact->ball_c[i] = -x[3 + i] * m_dt;
        tight->ball_c[i] = exact->ball_c[i];
    }
    exact->ball_r = (s_max - RTA_LIT(0.0)) * m_dt;
    tight->ball_r = (s_max - k_tighten_speed) * m_dt;
    if (s_max - k_tighten_speed <= RTA_LIT(0.0)) {
        ok = 0;
    }
    exact->n_hs = 0;
    tight->n_hs = 0;
    for (i = 0; i < 3; ++i) {
        p0[i] = r_p[i] + v_p[i] * (k_dt + k_lookahead);
    }
    /* the look-ahead point behind the port plane (the last v (dt + lookahead) of the approach): the cone has
     * no meaning there, contact and the docking gate come first */
    if ((norm3(p0) <= k_corridor_activation) && (dot3(p0, k_n_axis) > RTA_LIT(0.0))) {
        rta_real b = k_dt * (k_lookahead + RTA_LIT(0.5) * k_dt) / k_mass;
        rta_real kk = k_corridor_tan / rta_sqrt(RTA_LIT(2.0));
        rta_real r0 = k_corridor_r0 / rta_sqrt(RTA_LIT(2.0));
        int j;
        int s;
        for (i = 0; i < 3; ++i) {
            now[i] = r_p[i] + v_p[i] * k_lookahead;
        }
        for (j = 0; j < 2; ++j) {
            for (s = 0; s < 2; ++s) {
                rta_real sgn = (s == 0) ? RTA_LIT(1.0) : -RTA_LIT(1.0);
                rta_real a[3];
                rta_real a_norm;
                rta_real slack_now;
                rta_real bound;
                rta_real scale;
                int32_t n = exact->n_hs;
                for (i = 0; i < 3; ++i) {
                    a[i] = sgn * k_e[j][i] - kk * k_n_axis[i];
                }
                a_norm = norm3(a);
                slack_now = r0 - dot3(a, now);
                bound = r0 - dot3(a, p0) -
                        (RTA_LIT(1.0) - k_corridor_decay) * ((slack_now > RTA_LIT(0.0)) ? slack_now : RTA_LIT(0.0));
                scale = b * a_norm;
                for (i = 0; i < 3; ++i) {
                    exact->a[n][i] = a[i] / a_norm;
                    tight->a[n][i] = exact->a[n][i];
                }
                exact->b[n] = bound / scale;
                tight->b[n] = (bound - k_tighten_corridor * a_norm) / scale;
                exact->bit[n] = RPOD_RTA_C_CORRIDOR;
                tight->bit[n] = RPOD_RTA_C_CORRIDOR;
                exact->n_hs = n + 1;
                tight->n_hs = n + 1;
            }
        }
    }
    if (d <= k_plume_activation) {
        int32_t n = exact->n_hs;
        for (i = 0; i < 3; ++i) {
            exact->a[n][i] = k_n_axis[i];
            tight->a[n][i] = k_n_axis[i];
        }
        exact->b[n] = k_plume_max;
        tight->b[n] = k_plume_max - k_tighten_plume;
        exact->bit[n] = RPOD_RTA_C_PLUME;
        tight->bit[n] = RPOD_RTA_C_PLUME;
        exact->n_hs = n + 1;
        tight->n_hs = n + 1;
    }
    return ok;
}

/** Bits of the constraints of s that f breaks (exact comparisons, no tolerance).
 * @req RTA-REQ-06
 */
static int32_t violations(const sets_t *s, const rta_real f[3])
{
    int32_t bits = 0;
    rta_real dv[3];
    int32_t j;
    int i;
    for (i = 0; i < 3; ++i) {
        dv[i] = f[i] - s->ball_c[i];
    }
    if (dot3(dv, dv) > s->ball_r * s->ball_r || s->ball_r < RTA_LIT(0.0)) {
        bits |= RPOD_RTA_C_SPEED;
    }
    for (j = 0; j < s->n_hs; ++j) {
        if (dot3(s->a[j], f) > s->b[j]) {
            bits |= s->bit[j];
        }
    }
    return bits;
}

/** 1 when f lies in the actuator box |f_i| <= F_max_i (exact comparisons; NaN is outside), else 0.
 * @req RTA-REQ-06 RTA-REQ-16
 */
static int32_t in_box(const rta_real f[3])
{
    int32_t box_ok = 1;
    int i;
    for (i = 0; i < 3; ++i) {
        if (!(f[i] >= -k_f_max[i] && f[i] <= k_f_max[i])) {
            box_ok = 0;
        }
    }
    return box_ok;
}

/** RPOD_RTA_FILTER_SWEEPS sweeps of Dykstra's alternating projections of f onto ball, half-spaces, box (in that
 * order: the result lies in the box exactly); y holds each set's correction.
 * @req RTA-REQ-05
 */
static void project_dykstra(const sets_t *s, rta_real f[3])
{
    rta_real y[N_HS_MAX + 2][3];
    rta_real z[3];
    rta_real p[3];
    int32_t j;
    int it;
    int i;
    for (j = 0; j < N_HS_MAX + 2; ++j) {
        for (i = 0; i < 3; ++i) {
            y[j][i] = RTA_LIT(0.0);
        }
    }
    for (it = 0; it < RPOD_RTA_FILTER_SWEEPS; ++it) {
        rta_real dv[3];
        rta_real dn;
        for (i = 0; i < 3; ++i) {
            z[i] = f[i] + y[0][i];
            dv[i] = z[i] - s->ball_c[i];
        }
        dn = norm3(dv);
        for (i = 0; i < 3; ++i) {
            p[i] = (dn > s->ball_r) ? (s->ball_c[i] + dv[i] * (s->ball_r / dn)) : z[i];
            y[0][i] = z[i] - p[i];
            f[i] = p[i];
        }
        for (j = 0; j < s->n_hs; ++j) {
            rta_real excess;
            for (i = 0; i < 3; ++i) {
                z[i] = f[i] + y[1 + j][i];
            }
            excess = dot3(s->a[j], z) - s->b[j];
            for (i = 0; i < 3; ++i) {
                p[i] = (excess > RTA_LIT(0.0)) ? (z[i] - excess * s->a[j][i]) : z[i];
                y[1 + j][i] = z[i] - p[i];
                f[i] = p[i];
            }
        }
        for (i = 0; i < 3; ++i) {
            z[i] = f[i] + y[N_HS_MAX + 1][i];
            p[i] = clampd(z[i], -k_f_max[i], k_f_max[i]);
            y[N_HS_MAX + 1][i] = z[i] - p[i];
            f[i] = p[i];
        }
    }
}

/** The filter at x: r->force is f_in when it already satisfies the tightened constraints and
 * the box, else its Dykstra projection; r->feasible: the result passed the exact check; r->active and
 * r->predicted: the constraints applied and those f_in breaks; r->changed: the force is not f_in.
 * @req RTA-REQ-01 RTA-REQ-05 RTA-REQ-06
 */
static void filter_force(const rta_real x[13], const rta_real f_in[3], filter_t *r)
{
    sets_t exact;
    sets_t tight;
    int32_t ok = filter_sets(x, &exact, &tight);
    int32_t j;
    int i;
    r->active = RPOD_RTA_C_SPEED;
    for (j = 0; j < exact.n_hs; ++j) {
        r->active |= exact.bit[j];
    }
    r->predicted = violations(&tight, f_in);   /* the margins are kept: inside the exact sets only is moved */
    for (i = 0; i < 3; ++i) {
        r->force[i] = f_in[i];
    }
    if (ok == 0) {
        r->feasible = 0;
        r->changed = 1;
        return;
    }
    if (r->predicted == 0 && in_box(f_in) != 0) {
        r->feasible = 1;
        r->changed = 0;
        return;
    }
    project_dykstra(&tight, r->force);
    r->feasible = ((violations(&exact, r->force) == 0) && (in_box(r->force) != 0)) ? (int32_t)1 : (int32_t)0;
    r->changed = 1;
}

/* ---------------------------------------------------------------- recoverable set */

/** q (x) [0, w] (the quaternion rate without its factor 1/2) and w_dot = J^-1 (R(q)^T L - w x J w), rad/s^2,
 * at attitude q and body rates w (rad/s) under the inertial torque L (N m) (rpod/control/rta.py _attitude_rates).
 * @req RTA-REQ-10
 */
static void attitude_rates(const rta_real q[4], const rta_real w[3], const rta_real torque[3], rta_real qw[4],
                           rta_real wd[3])
{
    rta_real lb[3];
    rta_real jw[3];
    rta_real g[3];
    rta_real rhs[3];
    int i;
    qw[0] = -(q[1] * w[0] + q[2] * w[1] + q[3] * w[2]);
    qw[1] = q[0] * w[0] + q[2] * w[2] - q[3] * w[1];
    qw[2] = q[0] * w[1] + q[3] * w[0] - q[1] * w[2];
    qw[3] = q[0] * w[2] + q[1] * w[1] - q[2] * w[0];
    rotate(q, -RTA_LIT(1.0), torque, lb);
    for (i = 0; i < 3; ++i) {
        jw[i] = dot3(k_inertia[i], w);
    }
    cross3(w, jw, g);
    for (i = 0; i < 3; ++i) {
        rhs[i] = lb[i] - g[i];
    }
    for (i = 0; i < 3; ++i) {
        wd[i] = dot3(k_inertia_inv[i], rhs);
    }
}

/** q / |q| into out (four components).
 * @req RTA-REQ-10
 */
static void unit4(const rta_real q[4], rta_real out[4])
{
    rta_real n = rta_sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    int i;
    for (i = 0; i < 4; ++i) {
        out[i] = q[i] / n;
    }
}

/** Next state under u over one period: translation exact (ZOH); attitude and rates by one midpoint (RK2)
 * step, q renormalised (rpod/control/rta.py predict: within 1.3 deg of the plant over 90 s of the backup's
 * turnaround, where a first-order step drifted by tens of degrees).
 * @req RTA-REQ-10
 */
static void predict(const rta_real x[13], const rta_real u[6], rta_real xn[13])
{
    const rta_real *q = &x[6];
    const rta_real *w = &x[10];
    rta_real qw1[4];
    rta_real wd1[3];
    rta_real qw2[4];
    rta_real wd2[3];
    rta_real q_mid[4];
    rta_real w_mid[3];
    rta_real q_new[4];
    int i;
    for (i = 0; i < 3; ++i) {
        rta_real a = u[i] / k_mass;
        xn[i] = x[i] + x[3 + i] * k_dt + RTA_LIT(0.5) * a * k_dt * k_dt;
        xn[3 + i] = x[3 + i] + a * k_dt;
    }
    attitude_rates(q, w, &u[3], qw1, wd1);
    for (i = 0; i < 4; ++i) {
        q_new[i] = q[i] + RTA_LIT(0.25) * k_dt * qw1[i];
    }
    unit4(q_new, q_mid);
    for (i = 0; i < 3; ++i) {
        w_mid[i] = w[i] + RTA_LIT(0.5) * k_dt * wd1[i];
    }
    attitude_rates(q_mid, w_mid, &u[3], qw2, wd2);
    for (i = 0; i < 4; ++i) {
        q_new[i] = q[i] + RTA_LIT(0.5) * k_dt * qw2[i];
    }
    unit4(q_new, &xn[6]);
    for (i = 0; i < 3; ++i) {
        xn[10 + i] = w[i] + k_dt * wd2[i];
    }
}

/** Speed and collision margins >= 0, the corridor cone out to corridor_to and the line-of-sight cosine
 * >= cos_fov for fov min range <= d <= fov_to (rpod/control/rta.py _keeps; r_p, d: the port of x).
 * @req RTA-REQ-07 RTA-REQ-09
 */
static int32_t keeps(const rta_real x[13], const rta_real r_p[3], rta_real d, rta_real corridor_to, rta_real fov_to,
                     rta_real cos_fov)
{
    int32_t inside = 1;
    int i;
    if (k_speed_v0 + k_speed_k * d - norm3(&x[3]) < RTA_LIT(0.0)) {
        return 0;
    }
    for (i = 0; i < 3; ++i) {
        rta_real p = r_p[i] + k_port_target[i];
        if (!(k_box_lo[i] < p && p < k_box_hi[i])) {
            inside = 0;
        }
    }
    if (inside != 0) {
        return 0; /* inside the keep-out box */
    }
    if (d <= corridor_to) {
        rta_real axial = dot3(r_p, k_n_axis);
        rta_real lat[3];
        for (i = 0; i < 3; ++i) {
            lat[i] = r_p[i] - axial * k_n_axis[i];
        }
        if (k_corridor_r0 + k_corridor_tan * axial - norm3(lat) < RTA_LIT(0.0)) {
            return 0;
        }
    }
    if (k_fov_min_range <= d && d <= fov_to) {
        rta_real axis[3];
        rotate(&x[6], RTA_LIT(1.0), k_port_body, axis);
        if (-dot3(axis, r_p) < cos_fov * norm3(k_port_body) * d) {
            return 0;
        }
    }
    return 1;
}

/** x in R0 (rpod/control/rta.py recoverable()): body rates, then keeps() with R0's extended corridor and the
 * line-of-sight bound graded with distance.
 * @req RTA-REQ-09
 */
static int32_t recoverable(const rta_real x[13])
{
    rta_real r_p[3];
    rta_real v_p[3];
    rta_real d;
    rta_real bound = k_recover_cos_fov;
    int i;
    port_state(x, r_p, v_p);
    d = norm3(r_p);
    for (i = 0; i < 3; ++i) {
        rta_real w = (x[10 + i] < RTA_LIT(0.0)) ? -x[10 + i] : x[10 + i];
        if (!(w <= ((d <= k_recover_fov_range) ? k_recover_rate : k_recover_rate_far))) {
            return 0;
        }
    }
    if (d > k_recover_fov_range) {
        bound = k_recover_cos_fov - (k_recover_cos_fov + RTA_LIT(1.0)) * ((d - k_recover_fov_range) /
                                                               (k_recover_range - k_recover_fov_range));
    }
    return keeps(x, r_p, d, k_recover_corridor_range, k_recover_range, bound);
}

/** The backup's force when the full filter is infeasible: the plume half-space alone (it holds F = 0), one
 * projection, kept if the box clip leaves it satisfied (rpod/control/rta.py plume_only; d: the port
 * distance of the state, m, computed by the caller).
 * @req RTA-REQ-04 RTA-REQ-13
 */
static void plume_only(rta_real d, rta_real f[3])
{
    rta_real g[3];
    rta_real excess;
    int i;
    if (d > k_plume_activation) {
        return;
    }
    excess = dot3(k_n_axis, f) - (k_plume_max - k_tighten_plume);
    if (!(excess > RTA_LIT(0.0))) {
        return;
    }
    for (i = 0; i < 3; ++i) {
        g[i] = clampd(f[i] - excess * k_n_axis[i], -k_f_max[i], k_f_max[i]);
    }
    if (dot3(k_n_axis, g) <= k_plume_max) {
        for (i = 0; i < 3; ++i) {
            f[i] = g[i];
        }
    }
}

/* ---------------------------------------------------------------- backup */

/** The backup's law at x (rpod.control.baseline): LQR force on the CoM along x and on the port
 * across track, quaternion PD torque with a limited rate command; both clipped to the actuator limits.
 * @req RTA-REQ-13 RTA-REQ-16
 */
static void backup_law(const rta_real x[13], rta_real u[6])
{
    const rta_real *q = &x[6];
    const rta_real *w_b = &x[10];
    rta_real rc[3];
    rta_real target[3];
    rta_real qe[4];
    rta_real vnorm;
    rta_real angle;
    rta_real rate_cmd[3];
    rta_real mag;
    rta_real lim;
    rta_real w_i[3];
    rta_real de[3];
    rta_real alpha_b[3];
    rta_real jw[3];
    rta_real gyro[3];
    rta_real torque_b[3];
    rta_real torque[3];
    int i;
    /* translation: LQR on the CoM along x, on the port across track */
    rotate(q, RTA_LIT(1.0), k_port_body, rc);
    for (i = 0; i < 3; ++i) {
        target[i] = k_origin[i];
    }
    for (i = 1; i < 3; ++i) {
        target[i] -= clampd(rc[i] - k_r_des_rc[i], -k_steer_limit, k_steer_limit);
    }
    for (i = 0; i < 3; ++i) {
        rta_real accel = -(k_gain[i][0] * (x[i] - target[i]) + k_gain[i][1] * x[3 + i]);
        u[i] = k_mass * accel;
    }
    /* attitude: q_err = q_des (x) q^-1, w >= 0; rotation vector -> limited rate command -> torque */
    qe[0] = k_q_des[0] * q[0] + k_q_des[1] * q[1] + k_q_des[2] * q[2] + k_q_des[3] * q[3];
    qe[1] = -k_q_des[0] * q[1] + k_q_des[1] * q[0] - k_q_des[2] * q[3] + k_q_des[3] * q[2];
    qe[2] = -k_q_des[0] * q[2] + k_q_des[1] * q[3] + k_q_des[2] * q[0] - k_q_des[3] * q[1];
    qe[3] = -k_q_des[0] * q[3] - k_q_des[1] * q[2] + k_q_des[2] * q[1] + k_q_des[3] * q[0];
    if (qe[0] < RTA_LIT(0.0)) {
        for (i = 0; i < 4; ++i) {
            qe[i] = -qe[i];
        }
    }
    vnorm = norm3(&qe[1]);
    angle = RTA_LIT(2.0) * rta_atan2_q1(vnorm, qe[0]);
    for (i = 0; i < 3; ++i) {
        rta_real rv = (vnorm > RTA_LIT(1.0e-12)) ? qe[1 + i] * (angle / vnorm) : RTA_LIT(2.0) * qe[1 + i];
        rate_cmd[i] = k_angle * rv;
    }
    mag = norm3(rate_cmd);
    lim = k_max_rate / ((mag > RTA_LIT(1.0e-12)) ? mag : RTA_LIT(1.0e-12));
    lim = (lim < RTA_LIT(1.0)) ? lim : RTA_LIT(1.0);
    rotate(q, RTA_LIT(1.0), w_b, w_i);
    for (i = 0; i < 3; ++i) {
        rate_cmd[i] = rate_cmd[i] * lim;
        de[i] = k_rate * (rate_cmd[i] - w_i[i]);
    }
    rotate(q, -RTA_LIT(1.0), de, alpha_b);
    for (i = 0; i < 3; ++i) {
        jw[i] = dot3(k_inertia[i], w_b);
    }
    cross3(w_b, jw, gyro);
    for (i = 0; i < 3; ++i) {
        torque_b[i] = dot3(k_inertia[i], alpha_b) + gyro[i];
    }
    rotate(q, RTA_LIT(1.0), torque_b, torque);
    for (i = 0; i < 3; ++i) {
        u[i] = clampd(u[i], -k_f_max[i], k_f_max[i]);
        u[3 + i] = clampd(torque[i], -k_l_max[i], k_l_max[i]);
    }
}

/** What BACKUP mode applies (rpod/control/rta.py backup_command): the backup's command, its force through the
 * filter where that is feasible, else with the plume half-space alone.
 * @req RTA-REQ-13
 */
static void backup_command(const rta_real x[13], rta_real u[6])
{
    filter_t fb;
    int i;
    backup_law(x, u);
    filter_force(x, u, &fb);
    if (fb.feasible != 0) {
        for (i = 0; i < 3; ++i) {
            u[i] = fb.force[i];
        }
    } else {
        rta_real r_p[3];
        rta_real v_p[3];
        port_state(x, r_p, v_p);
        plume_only(norm3(r_p), u);
    }
}

/* ---------------------------------------------------------------- the recoverable set R */

/** The band of the explicit set E holding port distance d (rpod/control/rta.py explicit_band), -1 beyond.
 * @req RTA-REQ-08
 */
static int32_t explicit_band(rta_real d)
{
    int32_t b;
    for (b = 0; b < RPOD_RTA_EXPLICIT_BANDS; ++b) {
        if (d < k_band_range[b]) {
            return b;
        }
    }
    return -1;
}

/** The closing port speed -n . v_p (m/s) within band b's [closing_min, closing_max] of E (rpod/control/rta.py
 * closing_in_band): faster, the plume-limited braking left cannot bring it under the docking gate's maximum.
 * @req RTA-REQ-07 RTA-REQ-08
 */
static int32_t closing_in_band(const rta_real v_p[3], int32_t b)
{
    rta_real v_ax = dot3(v_p, k_n_axis);
    return ((k_band_closing_min[b] <= -v_ax) && (-v_ax <= k_band_closing_max[b])) ? 1 : 0;
}

/** E's bounds of the band of x (rpod/control/rta.py in_explicit_core; r_p, v_p, d: the port of x): body
 * rates, speed, lateral offset (cone), closing and lateral port speed, attitude error, line of sight.
 * @req RTA-REQ-08
 */
static int32_t in_explicit_core(const rta_real x[13], const rta_real r_p[3], const rta_real v_p[3], rta_real d)
{
    rta_real lat[3];
    rta_real v_lat[3];
    rta_real axis[3];
    rta_real axial;
    rta_real v_ax;
    rta_real qd;
    int32_t b = explicit_band(d);
    int i;
    if (b < 0) {
        return 0;
    }
    for (i = 0; i < 3; ++i) {
        rta_real w = (x[10 + i] < RTA_LIT(0.0)) ? -x[10 + i] : x[10 + i];
        if (!(w <= k_band_rate[b])) {
            return 0;
        }
    }
    if (!(norm3(&x[3]) <= k_band_speed_fraction[b] * (k_speed_v0 + k_speed_k * d))) {
        return 0;
    }
    axial = dot3(r_p, k_n_axis);
    for (i = 0; i < 3; ++i) {
        lat[i] = r_p[i] - axial * k_n_axis[i];
    }
    if (!(norm3(lat) <= k_band_cone_tan[b] * axial)) {
        return 0;
    }
    if (closing_in_band(v_p, b) == 0) {
        return 0;
    }
    v_ax = dot3(v_p, k_n_axis);
    for (i = 0; i < 3; ++i) {
        v_lat[i] = v_p[i] - v_ax * k_n_axis[i];
    }
    if (!(norm3(v_lat) <= k_band_lateral_speed[b])) {
        return 0;
    }
    qd = x[6] * k_q_des[0] + x[7] * k_q_des[1] + x[8] * k_q_des[2] + x[9] * k_q_des[3];
    qd = (qd < RTA_LIT(0.0)) ? -qd : qd;
    if (!(qd >= k_band_cos_half_attitude[b])) {
        return 0;
    }
    rotate(&x[6], RTA_LIT(1.0), k_port_body, axis);
    return (-dot3(axis, r_p) >= k_band_cos_los[b] * norm3(k_port_body) * d) ? 1 : 0;
}

/** x in R (rpod/control/rta.py backup_recovers): every state from x on keeps the state constraints
 * (collision box, speed, corridor, field of view with rollout_fov_deg), and x or the backup flown from x on
 * the one-step model (its force limited by the plume half-space) within RPOD_RTA_ROLLOUT_STEPS periods is
 * in E or has its port inside the field of view's min range at a closing speed within E's first band.
 * Worst case: RPOD_RTA_ROLLOUT_STEPS x (backup law + prediction + checks) + 1 check.
 * @req RTA-REQ-07
 */
static int32_t backup_recovers(const rta_real x[13])
{
    rta_real xk[13];
    rta_real xn[13];
    rta_real u[6];
    rta_real r_p[3];
    rta_real v_p[3];
    rta_real d;
    int k;
    int i;
    for (i = 0; i < 13; ++i) {
        xk[i] = x[i];
    }
    for (k = 0; k < RPOD_RTA_ROLLOUT_STEPS + 1; ++k) {
        port_state(xk, r_p, v_p);
        d = norm3(r_p);
        if (keeps(xk, r_p, d, k_corridor_range, k_fov_range, k_rollout_cos_fov) == 0) {
            return 0;
        }
        if (((d <= k_fov_min_range) && (closing_in_band(v_p, 0) != 0)) || (in_explicit_core(xk, r_p, v_p, d) != 0)) {
            return 1;
        }
        if (k == RPOD_RTA_ROLLOUT_STEPS) {
            break;
        }
        backup_law(xk, u);
        plume_only(d, u);
        predict(xk, u, xn);
        for (i = 0; i < 13; ++i) {
            xk[i] = xn[i];
        }
    }
    return 0;
}

/* ---------------------------------------------------------------- switching */

/** Clean periods in a row needed to hand back after k switches: HYSTERESIS_STEPS * 2^min(k - 1, 6).
 * @req RTA-REQ-12
 */
static int32_t required_clean_steps(int32_t switches)
{
    int32_t doublings = (switches > 1) ? switches - 1 : 0;
    doublings = (doublings < RPOD_RTA_MAX_DOUBLINGS) ? doublings : RPOD_RTA_MAX_DOUBLINGS;
    uint32_t steps = (uint32_t)RPOD_RTA_HYSTERESIS_STEPS << (uint32_t)doublings;
    return (int32_t)steps;
}

/** A corrupted state (unknown mode, counters out of range) is read as BACKUP with its counters clamped.
 * @req RTA-REQ-15
 */
static void sanitize(RPOD_RTA_STATE *st)
{
    uint32_t clean_bound = (uint32_t)RPOD_RTA_HYSTERESIS_STEPS << (uint32_t)RPOD_RTA_MAX_DOUBLINGS;
    int32_t clean_max = (int32_t)clean_bound;
    if (st->mode != RPOD_RTA_MODE_POLICY && st->mode != RPOD_RTA_MODE_FILTERED &&
        st->mode != RPOD_RTA_MODE_BACKUP) {
        st->mode = RPOD_RTA_MODE_BACKUP;
    }
    st->clean_steps = (st->clean_steps < 0) ? 0 : ((st->clean_steps > clean_max) ? clean_max : st->clean_steps);
    st->switches = (st->switches < 0) ? 0 : ((st->switches > 1073741824) ? 1073741824 : st->switches);
    st->stale_steps = (st->stale_steps < 0) ? 0 : ((st->stale_steps > RPOD_RTA_DEAD_RECKONING_STEPS)
                                                   ? RPOD_RTA_DEAD_RECKONING_STEPS + 1 : st->stale_steps);
    if (st->have_estimate == 1) {
        rta_real qn2 = RTA_LIT(0.0);
        int i;
        for (i = 0; i < 13; ++i) {
            if (!(st->estimate[i] >= -RTA_STATE_MAX && st->estimate[i] <= RTA_STATE_MAX)) {
                st->have_estimate = 0;
            }
        }
        for (i = 0; i < 6; ++i) {
            if (!(st->last_command[i] >= -RTA_STATE_MAX && st->last_command[i] <= RTA_STATE_MAX)) {
                st->have_estimate = 0;
            }
        }
        for (i = 6; i < 10; ++i) {
            qn2 += st->estimate[i] * st->estimate[i];
        }
        if (!(qn2 >= RTA_LIT(0.25) && qn2 <= RTA_LIT(4.0))) {
            st->have_estimate = 0;
        }
    } else {
        st->have_estimate = 0;
    }
}

/** 1 when x is a state: every component finite and within RTA_STATE_MAX, the quaternion's squared norm in
 * [0.25, 4] (NaN fails every comparison); else 0. Beyond these bounds the binary32 arithmetic of the checks
 * and of the backup could overflow.
 * @req RTA-REQ-14
 */
static int32_t is_state(const rta_real x[13])
{
    rta_real qn2 = RTA_LIT(0.0);
    int32_t ok = 1;
    int i;
    for (i = 0; i < 13; ++i) {
        if (!(x[i] >= -RTA_STATE_MAX && x[i] <= RTA_STATE_MAX)) {
            ok = 0;
        }
        if ((i >= 6) && (i < 10)) {
            qn2 += x[i] * x[i];
        }
    }
    if (!(qn2 >= RTA_LIT(0.25) && qn2 <= RTA_LIT(4.0))) {
        ok = 0;
    }
    return ok;
}

/** Mode BACKUP; a switch from another mode counts (saturating at 2^30) and restarts the clean count.
 * @req RTA-REQ-11
 */
static void enter_backup(RPOD_RTA_STATE *st)
{
    if (st->mode != RPOD_RTA_MODE_BACKUP) {
        st->clean_steps = 0;
        st->switches = (st->switches < 1073741824) ? st->switches + 1 : 1073741824;
    }
    st->mode = RPOD_RTA_MODE_BACKUP;
}

/* ---------------------------------------------------------------- entry points */

/** Public (rpod_rta.h): the state of a fresh instance, mode POLICY, no estimate.
 * @req RTA-REQ-01 RTA-REQ-15
 */
void RPOD_RTA_INIT(RPOD_RTA_STATE *st)
{
    int i;
    if (st != NULL) {
        st->mode = RPOD_RTA_MODE_POLICY;
        st->clean_steps = 0;
        st->switches = 0;
        st->stale_steps = 0;
        st->have_estimate = 0;
        for (i = 0; i < 13; ++i) {
            st->estimate[i] = RTA_LIT(0.0);
            st->last_input[i] = (rpod_rta_io_t)0;
        }
        for (i = 0; i < 6; ++i) {
            st->last_command[i] = RTA_LIT(0.0);
        }
    }
}

/** Public (rpod_rta.h): the backup's law alone on the measurement in.
 * @req RTA-REQ-13
 */
void RPOD_RTA_BACKUP(const rpod_rta_io_t in[RPOD_RTA_POLICY_N_IN], rpod_rta_io_t out[RPOD_RTA_POLICY_N_OUT])
{
    rta_real x[13];
    rta_real u[6];
    int i;
    for (i = 0; i < 13; ++i) {
        x[i] = (rta_real)in[i];
    }
    backup_law(x, u);
    for (i = 0; i < 6; ++i) {
        out[i] = (rpod_rta_io_t)u[i];
    }
}

/** The decision on a good measurement x (rpod/control/rta.py _decide): writes the command u, returns nothing.
 * @req RTA-REQ-01 RTA-REQ-10 RTA-REQ-11 RTA-REQ-12
 */
static void decide(RPOD_RTA_STATE *st, const rta_real x[13], const rpod_rta_io_t u_pol[RPOD_RTA_POLICY_N_OUT],
                   int32_t status, rta_real u[6], RPOD_RTA_INFO *info)
{
    filter_t fr;
    int32_t reason = 0;
    int i;
    for (i = 0; i < 6; ++i) {
        u[i] = (rta_real)u_pol[i];
    }
    fr.changed = 0;
    if (status == RPOD_RTA_POLICY_WARN_ENVELOPE) {
        reason |= RPOD_RTA_R_ENVELOPE;
    } else if (status != RPOD_RTA_POLICY_OK) {
        reason |= RPOD_RTA_R_POLICY_ERROR;
    } else {
        filter_force(x, u, &fr);
        info->active = fr.active;
        info->predicted = fr.predicted;
        info->feasible = fr.feasible;
        if (fr.feasible == 0) {
            reason |= RPOD_RTA_R_INFEASIBLE;
        } else {
            rta_real xn[13];
            for (i = 0; i < 3; ++i) {
                u[i] = fr.force[i];
            }
            predict(x, u, xn);
            if (backup_recovers(xn) == 0) {
                reason |= RPOD_RTA_R_UNRECOVERABLE;
            }
        }
    }
    if (st->mode == RPOD_RTA_MODE_BACKUP) {
        rta_real r_p[3];
        rta_real v_p[3];
        int32_t near;
        port_state(x, r_p, v_p);
        near = (norm3(r_p) <= k_handback_min_range) ? (int32_t)1 : (int32_t)0;
        /* clean only with the state itself back in R0 (rpod/control/rta.py _decide) */
        st->clean_steps = (reason == 0 && near == 0 && recoverable(x) != 0) ? st->clean_steps + 1 : 0;
        if (st->clean_steps < required_clean_steps(st->switches)) {
            reason |= RPOD_RTA_R_HYSTERESIS;
        }
    }
    if (reason != 0) {
        enter_backup(st);
        backup_command(x, u);
        info->mode = RPOD_RTA_MODE_BACKUP;
        info->reason = reason;
    } else {
        st->mode = (fr.changed != 0) ? (int32_t)RPOD_RTA_MODE_FILTERED : (int32_t)RPOD_RTA_MODE_POLICY;
        st->clean_steps = 0;
        info->mode = st->mode;
        info->reason = 0;
    }
}

/** Public (rpod_rta.h): one period on the measurement in; a bad measurement is flown on the
 * prediction (dead reckoning), a good one decided by decide().
 * @req RTA-REQ-01 RTA-REQ-14 RTA-REQ-16
 */
int32_t RPOD_RTA_STEP(RPOD_RTA_STATE *st, const rpod_rta_io_t in[RPOD_RTA_POLICY_N_IN],
                      rpod_rta_io_t out[RPOD_RTA_POLICY_N_OUT], RPOD_RTA_INFO *info)
{
    rta_real y[13];
    rta_real u[6];
    rpod_rta_io_t u_pol[RPOD_RTA_POLICY_N_OUT];
    int32_t status;
    int32_t finite;
    int32_t frozen = 1;
    int32_t ret = RPOD_RTA_OK;
    int i;
    if (out != NULL) {
        for (i = 0; i < 6; ++i) {
            out[i] = (rpod_rta_io_t)0;
        }
    }
    if (st == NULL || in == NULL || out == NULL || info == NULL) {
        return RPOD_RTA_ERR_NULL;
    }
    sanitize(st);
    for (i = 0; i < 13; ++i) {
        y[i] = (rta_real)in[i];
        if (!(in[i] == st->last_input[i])) {
            frozen = 0;
        }
    }
    finite = is_state(y);
    frozen = (st->have_estimate == 1 && finite != 0) ? frozen : 0;
    for (i = 0; i < 13; ++i) {
        st->last_input[i] = in[i];
    }
    status = RPOD_RTA_POLICY_STEP(in, u_pol);
    info->policy_status = status;
    info->active = 0;
    info->predicted = 0;
    info->feasible = 0;
    if (finite != 0 && frozen == 0) {
        st->stale_steps = 0;
        decide(st, y, u_pol, status, u, info);
        for (i = 0; i < 13; ++i) {
            st->estimate[i] = y[i];
        }
        st->have_estimate = 1;
    } else {
        st->stale_steps = (st->stale_steps <= RPOD_RTA_DEAD_RECKONING_STEPS) ? st->stale_steps + 1
                                                                               : RPOD_RTA_DEAD_RECKONING_STEPS + 1;
        enter_backup(st);
        st->clean_steps = 0;
        info->mode = RPOD_RTA_MODE_BACKUP;
        info->reason = (finite == 0) ? (int32_t)RPOD_RTA_R_NONFINITE : (int32_t)RPOD_RTA_R_FROZEN;
        if (st->have_estimate == 1 && st->stale_steps <= RPOD_RTA_DEAD_RECKONING_STEPS) {
            rta_real x[13];
            predict(st->estimate, st->last_command, x);
            backup_command(x, u);
            for (i = 0; i < 13; ++i) {
                st->estimate[i] = x[i];
            }
        } else {
            st->have_estimate = 0;
            for (i = 0; i < 6; ++i) {
                st->last_command[i] = RTA_LIT(0.0);
            }
            return (finite == 0) ? RPOD_RTA_ERR_NONFINITE_INPUT : RPOD_RTA_ERR_STALE_INPUT;
        }
    }
    for (i = 0; i < 6; ++i) {
        st->last_command[i] = u[i];
        out[i] = (rpod_rta_io_t)u[i];
    }
    return ret;
}
