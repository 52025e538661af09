"""Run-time assurance (RTA, simplex architecture): the specification of the generated C.

The requirements are numbered RTA-REQ-nn below; every function of the C (c_runtime/rpod_rta.c) names the
ones it implements in its doxygen comment (@req), and tests/sil/test_rta_c.py checks that every requirement
here is implemented and every one the C cites exists.

RTA-REQ-01 (modes). Each control period the RTA takes the measured state x (13,), the policy's command
u_pol = [F, L] (6,) and the policy's status, and returns the command to apply, in one of three modes:

* POLICY   - the policy's command unchanged (every check passes);
* FILTERED - the policy's torque with the minimal change of its force that satisfies the discrete-time
  barrier conditions of the translational constraints (below), inside the actuator box;
* BACKUP   - the classical baseline's command (rpod.control.baseline: LQR translation + quaternion PD, the
  controller that keeps every constraint from the whole testing range on its own).

Filter (force F in I, N; m the mass, dt the period; exact zero-order-hold translation v+ = v + F dt/m):

* RTA-REQ-02 (speed, relative degree 1): h_s(x+) >= (1 - gamma_s) h_s(x), h_s = v0 + k d - |v|, i.e. the
  ball |v + F dt/m| <= v0 + k d+ - (1 - gamma_s) h_s(x), with d+ the predicted port distance |r_p + v_p dt|
  minus the largest displacement the force can add in one step (|F_max| dt^2 / 2m): conservative in d;
* RTA-REQ-03 (corridor, relative degree 2 in F: a look-ahead barrier): the port position tau seconds after
  the step at the new velocity, P(F) = r_p + v_p (dt + tau) + F dt (tau + dt/2)/m, must lie in the square
  inscribed in the corridor cone at its axial distance, |e_j . P| <= (r0 + tan(a) n . P)/sqrt 2 for the two
  axes e_j across the target axis n (4 half-spaces, affine in F, conservative: the square is inside the
  cone), each with the decay gamma_c. Active once the look-ahead port distance is within range + activation
  buffer and the look-ahead point is in front of the port plane;
* RTA-REQ-04 (plume): inside the plume range + plume_activation_buffer_m (at the current state: a margin
  for navigation error), n . F <= max_force (1 half-space).

RTA-REQ-05 (filter QP). The QP  min |F - F_pol|^2  s.t. ball, half-spaces and box  is solved by Dykstra's
alternating projections with a fixed number of sweeps (FILTER_SWEEPS) onto the sets tightened by the
tighten_* margins; a force already inside them passes unchanged.
RTA-REQ-06 (exact check). The filter's result is checked against the untightened constraints and the
actuator box with exact comparisons: an unverified result is never applied, the RTA switches to the backup.
Worst-case cost: FILTER_SWEEPS x (1 ball + 5 half-space + 1 box projections) (~40 flops and one sqrt each).

RTA-REQ-07 (recoverable set R, where the backup recovers). Every state from x on keeps the state
constraints (path_ok: collision box, speed, corridor, the line of sight within rollout_fov_deg) and x is in
the explicit set E or has its port within the field of view's min range at a closing speed within E's first
band (slow enough for the plume-limited braking to meet the docking gate), or the backup flown on the RTA's
model from x (its force limited by the plume half-space) gets there within recover_rollout_steps periods
(backup_recovers). The rollout is the worst case of a call: at most recover_rollout_steps x (backup law +
prediction + checks).
RTA-REQ-08 (explicit set E). E (in_explicit) is a box per band of port distance ([rta] explicit_*): body
rates, speed as a fraction of the speed limit, lateral offset (a cone), closing and lateral port speed,
attitude error and line of sight, a few dot products. rpod.faults.rta_validation measures E's soundness on
the plant (validate_explicit_set) and rpod.faults.rta_soundness under the recovery dispersions (`rpod
rta-sound`): E is not sound (docs/faults.md).
RTA-REQ-09 (hand-back set R0). The hand-built set R0 (recoverable: body rates, then the state constraints
with R0's extended corridor and the line-of-sight bound graded with distance) decides the hand-back only.

RTA-REQ-10 (prediction). The RTA predicts the next state under the command it would apply (translation
exact, attitude and rates by one midpoint step, the quaternion renormalised: `predict`) and switches to the
backup when that prediction leaves R.

RTA-REQ-11 (switch to the backup). To the backup when the policy's status is not OK (error or
WARN_ENVELOPE), when the filter is infeasible or unverified, or when the predicted next state leaves R; each
switch from another mode counts (saturating) and restarts the clean count.
RTA-REQ-12 (hand-back). Back to the policy path only after hysteresis_steps x 2^min(k - 1, 6) consecutive
periods in which none of these holds and the state itself is in R0 (the backup has finished its turnaround
and slowed the rates: a hand-back mid-recovery let a defective policy undo it) (k: switches so far, so a
policy caught again and again flies less and less), and never with the port within handback_min_range_m
(the backup that took over the final approach finishes it).

RTA-REQ-13 (backup command). BACKUP applies the baseline's law (LQR on the CoM along x and on the port
across track, quaternion PD with a limited rate command, gyroscopic compensation), every component clipped
to the actuator limits, its force through the filter where that is feasible, else with the plume
half-space alone (plume_only).

RTA-REQ-14 (bad measurements). A measurement that is not a state (a NaN/Inf component, one beyond
STATE_MAX = 1e9 in magnitude, or a quaternion whose squared norm is outside [0.25, 4]: in binary32 the checks
and the backup's law overflow on such values and gave NaN commands) or a frozen measurement (bit-identical to
the previous period's) is not used; BACKUP flies on the RTA's own prediction from the last good state and the
commands since (dead reckoning, at most dead_reckoning_steps periods; then zero command and an error status).
RTA-REQ-15 (corrupted state). A caller state with an unknown mode or counters out of range is read as BACKUP
with its counters clamped; an estimate that is not finite, huge or with a quaternion far from unit norm is
dropped (sanitize).

RTA-REQ-16 (interface). The C entry point returns RTA_OK or an error status; a NULL argument returns
ERR_NULL with out zeroed (when it is not NULL); every command it returns lies within the actuator limits.
RTA-REQ-17 (bounded, self-contained arithmetic). Every loop of the C is bounded by a compile-time constant,
no heap, no mutable globals, no libc or libm: its own square root (Newton from the exponent bits) and
arctangent (two argument halvings, a fixed number of Taylor terms), with stated errors.

The Python here is the reference: scalar float64 arithmetic in the same order as the C
(c_runtime/rpod_rta.c with rpod_rta_config.h from export/codegen/emit_rta.py); the C computes in binary32
(the default) or binary64, and the SIL (rpod.sil.rta_c) checks it against the reference: the same decision
on every state, commands within 1e-5 of the actuator limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rpod.control.baseline import BaselineController
from rpod.dynamics.constraints import NoConstraintsError
from rpod.scenario.config import ConfigError, Constraints, Scenario
from rpod.scenario.reader import read_table
from rpod.scenario.tables import RtaTable

MODE_POLICY, MODE_FILTERED, MODE_BACKUP = 0, 1, 2
MODE_NAMES = ("policy", "filtered", "backup")

# constraint bits (info.active: binding in the filter; info.predicted: broken by the policy's command)
C_SPEED, C_CORRIDOR, C_PLUME = 1, 2, 4
# reasons for a backup step (info.reason)
R_POLICY_ERROR, R_ENVELOPE, R_INFEASIBLE, R_UNRECOVERABLE, R_NONFINITE, R_HYSTERESIS = 1, 2, 4, 8, 16, 32
R_FROZEN = 64       # the measurement repeats the previous one bit for bit (a frozen sensor)
RTA_OK, RTA_ERR_NONFINITE_INPUT, RTA_ERR_STALE_INPUT = 0, -1, -2   # <prefix>_rta_step's return values
MAX_DOUBLINGS = 6   # the hysteresis after k switches is hysteresis_steps * 2^min(k - 1, MAX_DOUBLINGS)

POLICY_OK, POLICY_WARN_ENVELOPE = 0, 1  # the generated policy's status codes (export/codegen.py _STATUS)

# the explicit recoverable set E: one bound per band of port distance (lists of equal length)
_EXPLICIT_KEYS = ("explicit_range_m", "explicit_rate_deg_s", "explicit_speed_fraction", "explicit_cone_tan",
                  "explicit_closing_min_m_s", "explicit_closing_max_m_s", "explicit_lateral_speed_m_s",
                  "explicit_attitude_deg", "explicit_los_deg")
MAX_EXPLICIT_BANDS = 32


class RtaConfigError(ConfigError):
    """The scenario's [rta] table is missing or wrong."""


@dataclass(frozen=True)
class RtaConstants:
    """Every number the RTA uses, derived once from the scenario (the C gets them as literals)."""

    dt: float
    mass: float
    f_max: tuple[float, float, float]
    port_body: tuple[float, float, float]
    port_target: tuple[float, float, float]
    n_axis: tuple[float, float, float]        # target docking axis (out of the target port), unit
    e1: tuple[float, float, float]            # unit, across n
    e2: tuple[float, float, float]            # unit, across n and e1
    inertia: tuple[tuple[float, float, float], ...]
    inertia_inv: tuple[tuple[float, float, float], ...]
    box_lo: tuple[float, float, float]
    box_hi: tuple[float, float, float]
    speed_v0: float
    speed_k: float
    corridor_range: float
    corridor_r0: float
    corridor_tan: float
    fov_min_range: float
    plume_range: float
    plume_max: float
    # [rta]
    hysteresis_steps: int
    handback_min_range: float                 # m: no hand-back to the policy with the port closer than this
    dead_reckoning_steps: int                 # periods flown on the predicted state when the measurement is bad
    filter_sweeps: int
    speed_decay: float
    corridor_decay: float
    lookahead: float
    corridor_activation: float                # look-ahead port distance below which the corridor filter applies
    plume_activation: float                   # port distance below which the plume filter applies
    tighten_speed: float
    tighten_corridor: float
    tighten_plume: float
    recover_rate: float                       # rad/s, with the port within recover_fov_range
    recover_rate_far: float                   # rad/s, farther out
    recover_range: float                      # m: line-of-sight bound applies out to this
    recover_fov_range: float                  # m: full bound (recover_fov) out to this, then relaxed linearly
    recover_cos_fov: float
    recover_corridor_range: float             # m: corridor cone (extended) applies out to this
    recover_rollout_steps: int                # periods of the backup rollout that decides R beyond R0
    rollout_cos_fov: float                    # the rollout's line-of-sight bound: cos(rollout_fov_deg)
    fov_range: float = 0.0                    # m: the field-of-view constraint's outer range
    explicit: tuple = ()                      # bands of E (ExplicitBand), by increasing port distance
    q_des: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)   # the docked attitude (E's attitude bound)
    table: dict = field(repr=False, default_factory=dict)


@dataclass(frozen=True)
class ExplicitBand:
    """One band of the explicit recoverable set E: port distance d < range_hi (and >= the previous band's)."""

    range_hi: float            # m
    rate: float                # rad/s, every body rate
    speed_fraction: float      # |v_CoM| <= this x (v0 + k d)
    cone_tan: float            # lateral port offset <= this x axial offset
    closing_min: float         # m/s, closing port speed -n . v_p
    closing_max: float         # m/s
    lateral_speed: float       # m/s, port speed across n
    cos_half_attitude: float   # |q . q_des| >= cos(attitude / 2)
    cos_los: float             # line-of-sight cosine >= this


def _explicit_bands(t: dict) -> tuple:
    """[rta] explicit_* lists -> the bands of E. Raises RtaConfigError."""
    cols = []
    for k in _EXPLICIT_KEYS:
        v = t.get(k)
        if not isinstance(v, list) or not v or not all(isinstance(e, (int, float)) and not isinstance(e, bool)
                                                       and math.isfinite(e) for e in v):
            raise RtaConfigError(f"'rta.{k}' must be a non-empty list of finite numbers")
        cols.append([float(e) for e in v])
    n = len(cols[0])
    if any(len(col) != n for col in cols) or n > MAX_EXPLICIT_BANDS:
        raise RtaConfigError(f"the 'rta.explicit_*' lists must have one entry per band, at most "
                             f"{MAX_EXPLICIT_BANDS} (explicit_range_m has {n})")
    edges = cols[0]
    if not (edges[0] > 0.0 and all(a < b for a, b in zip(edges[:-1], edges[1:]))):
        raise RtaConfigError("'rta.explicit_range_m' must increase from > 0")
    for k, col in zip(_EXPLICIT_KEYS[1:], cols[1:]):
        if k not in ("explicit_closing_min_m_s", "explicit_closing_max_m_s") and min(col) < 0:
            raise RtaConfigError(f"'rta.{k}' must be >= 0")
    if not all(0.0 <= a <= 180.0 for a in cols[7] + cols[8]):
        raise RtaConfigError("'rta.explicit_attitude_deg' and 'rta.explicit_los_deg' must be in [0, 180]")
    return tuple(ExplicitBand(e, math.radians(r), sf, ct, cmin, cmax, ls, math.cos(math.radians(att) / 2.0),
                              math.cos(math.radians(los)))
                 for e, r, sf, ct, cmin, cmax, ls, att, los in zip(*cols))


def braking_limit(sc: Scenario, cs: Constraints, r: RtaTable, d: float) -> float:
    """The fastest closing port speed (m/s) at port distance d from which the braking the plume constraint
    leaves (max_force - tighten_plume, on the nominal mass) still meets the docking gate's maximum closing
    speed at the port plane: sqrt(v_gate^2 + 2 a d)."""
    a = (cs.plume_max_force - r.tighten_plume_N) / sc.mass
    return math.sqrt(sc.dock_vx[1] ** 2 + 2.0 * a * d)


def _check_braking(sc: Scenario, cs: Constraints, r: RtaTable, bands: tuple) -> None:
    """Refuse a band of E inside the plume filter's range whose closing_max the plume-limited braking cannot
    bring under the docking gate from the band's near edge: such a set admits states nothing recovers."""
    near = 0.0
    for b, e in enumerate(bands):
        if near < cs.plume_range + r.plume_activation_buffer_m:
            lim = braking_limit(sc, cs, r, near)
            if e.closing_max > lim:
                raise RtaConfigError(
                    f"{sc.path}: 'rta.explicit_closing_max_m_s' of band {b} ({near:g}-{e.range_hi:g} m) is "
                    f"{e.closing_max:g} m/s, above {lim:.4f} m/s: from {near:g} m the braking the plume limit "
                    f"leaves ({cs.plume_max_force:g} - {r.tighten_plume_N:g} N) cannot bring it under "
                    f"the docking gate's {sc.dock_vx[1]:g} m/s")
        near = e.range_hi


def _perp_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2


def _t4(a) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in a)  # type: ignore[return-value]


def _t3(a: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(v) for v in a)  # type: ignore[return-value]


def rta_constants(sc: Scenario) -> RtaConstants:
    """Read [rta] (and [constraints]) of the scenario. Raises RtaConfigError / NoConstraintsError."""
    cs = sc.constraints
    if cs is None:
        raise NoConstraintsError(f"scenario '{sc.name}' ({sc.path}) has no [constraints] table: the RTA enforces them")
    t = sc.table.get("rta")
    if not isinstance(t, dict):
        raise RtaConfigError(f"scenario '{sc.name}' ({sc.path}) has no [rta] table")
    r = read_table(RtaTable, t, "rta", sc.path, error=RtaConfigError)  # keys, types and bounds
    if r.rollout_fov_deg > cs.fov_half_angle_deg:
        raise RtaConfigError(f"{sc.path}: 'rta.rollout_fov_deg' ({r.rollout_fov_deg}) must not exceed the field "
                             f"of view's half angle ({cs.fov_half_angle_deg} deg): the rollout must keep the "
                             "constraint")
    bands = _explicit_bands(t)
    _check_braking(sc, cs, r, bands)
    n = np.asarray(sc.target_axis, dtype=np.float64)
    e1, e2 = _perp_basis(n)
    return RtaConstants(
        dt=float(sc.dt), mass=float(sc.mass), f_max=_t3(sc.force_limit), port_body=_t3(sc.port_body),
        port_target=_t3(sc.port_target), n_axis=_t3(n), e1=_t3(e1), e2=_t3(e2),
        inertia=tuple(_t3(r) for r in sc.inertia), inertia_inv=tuple(_t3(r) for r in sc.inertia_inv),
        box_lo=_t3(sc.box_lo), box_hi=_t3(sc.box_hi),
        speed_v0=cs.speed_v0, speed_k=cs.speed_k, corridor_range=cs.corridor_range,
        corridor_r0=cs.corridor_radius_at_port, corridor_tan=math.tan(math.radians(cs.corridor_half_angle_deg)),
        fov_min_range=cs.fov_min_range, plume_range=cs.plume_range, plume_max=cs.plume_max_force,
        hysteresis_steps=r.hysteresis_steps, handback_min_range=r.handback_min_range_m,
        dead_reckoning_steps=r.dead_reckoning_steps, filter_sweeps=r.filter_sweeps,
        speed_decay=r.speed_decay, corridor_decay=r.corridor_decay, lookahead=r.corridor_lookahead_s,
        corridor_activation=cs.corridor_range + r.corridor_activation_buffer_m,
        plume_activation=cs.plume_range + r.plume_activation_buffer_m,
        tighten_speed=r.tighten_speed_m_s, tighten_corridor=r.tighten_corridor_m, tighten_plume=r.tighten_plume_N,
        recover_rate=math.radians(r.recover_rate_deg_s), recover_rate_far=math.radians(r.recover_rate_far_deg_s),
        recover_range=r.recover_range_m, recover_fov_range=r.recover_fov_range_m,
        recover_cos_fov=math.cos(math.radians(r.recover_fov_deg)), recover_corridor_range=r.recover_corridor_range_m,
        recover_rollout_steps=r.recover_rollout_steps,
        rollout_cos_fov=math.cos(math.radians(r.rollout_fov_deg)), fov_range=cs.fov_range,
        explicit=bands, q_des=_t4(sc.q_des),
        table=dict(t),  # as the file states it: the generated manifest records it
    )


# ------------------------------------------------------------------------------------------ small vector math
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _norm(a) -> float:
    return math.sqrt(_dot(a, a))


def _rotate(q, v) -> list[float]:
    """R(q) v, the same formula as rpod.dynamics.rotations.quat_rotate."""
    u = q[1:4]
    t = _cross(u, v)
    t = [2.0 * t[0], 2.0 * t[1], 2.0 * t[2]]
    c = _cross(u, t)
    return [v[i] + q[0] * t[i] + c[i] for i in range(3)]


def _port(c: RtaConstants, x) -> tuple[list[float], list[float]]:
    """Port position relative to the target port r_p and the port velocity v_p = v + R (w x r_c), in I."""
    q, w = x[6:10], x[10:13]
    rc = _rotate(q, c.port_body)
    wr = _rotate(q, _cross(w, c.port_body))
    r_p = [x[i] + rc[i] - c.port_target[i] for i in range(3)]
    v_p = [x[3 + i] + wr[i] for i in range(3)]
    return r_p, v_p


# ------------------------------------------------------------------------------------------ filter
@dataclass
class FilterResult:
    force: list[float]
    feasible: bool          # the returned force satisfies every (untightened) filter constraint
    changed: bool           # the policy's force broke a constraint and was replaced
    active: int             # bits of the constraints in force (applying) this step (C_*)
    predicted: int          # bits of the (tightened) constraints the policy's force would break


class _Sets:
    """The filter's constraints in force space: ball |F - ball_c| <= ball_r and half-spaces a . F <= b."""

    def __init__(self) -> None:
        self.ball_c = [0.0, 0.0, 0.0]
        self.ball_r = 0.0
        self.ball_on = False
        self.hs: list[tuple[list[float], float, int]] = []  # (unit normal, bound, constraint bit)


def filter_sets(c: RtaConstants, x) -> tuple[_Sets, _Sets, bool]:
    """The exact constraint sets and their tightened versions at state x; False if the speed ball is empty."""
    r_p, v_p = _port(c, x)
    v = x[3:6]
    m_dt = c.mass / c.dt
    exact, tight = _Sets(), _Sets()
    ok = True
    # speed ball
    fmax_norm = math.sqrt(_dot(c.f_max, c.f_max))
    pp = [r_p[i] + v_p[i] * c.dt for i in range(3)]
    d = _norm(r_p)
    d_next = _norm(pp) - fmax_norm * c.dt * c.dt / (2.0 * c.mass)
    h_s = c.speed_v0 + c.speed_k * d - _norm(v)
    s_max = c.speed_v0 + c.speed_k * d_next - (1.0 - c.speed_decay) * h_s
    centre = [-v[0] * m_dt, -v[1] * m_dt, -v[2] * m_dt]
    for sets, tighten in ((exact, 0.0), (tight, c.tighten_speed)):
        sets.ball_on = True
        sets.ball_c = centre
        sets.ball_r = (s_max - tighten) * m_dt
    if s_max - c.tighten_speed <= 0.0:
        ok = False
    # corridor: 4 half-spaces on the look-ahead port position
    p0 = [r_p[i] + v_p[i] * (c.dt + c.lookahead) for i in range(3)]
    # the look-ahead point behind the port plane (the last v (dt + lookahead) of the approach): the cone has
    # no meaning there, contact and the docking gate come first
    if _norm(p0) <= c.corridor_activation and _dot(p0, c.n_axis) > 0.0:
        b = c.dt * (c.lookahead + 0.5 * c.dt) / c.mass
        now = [r_p[i] + v_p[i] * c.lookahead for i in range(3)]
        k = c.corridor_tan / math.sqrt(2.0)
        r0 = c.corridor_r0 / math.sqrt(2.0)
        for e in (c.e1, c.e2):
            for sgn in (1.0, -1.0):
                a = [sgn * e[i] - k * c.n_axis[i] for i in range(3)]
                a_norm = _norm(a)  # a . P <= r0 is the half-space in the port position
                slack_now = r0 - _dot(a, now)
                bound = r0 - _dot(a, p0) - (1.0 - c.corridor_decay) * max(slack_now, 0.0)
                # in F: (b a) . F <= bound; normalised by |b a|
                unit = [a[i] / a_norm for i in range(3)]
                scale = b * a_norm
                exact.hs.append((unit, bound / scale, C_CORRIDOR))
                tight.hs.append((unit, (bound - c.tighten_corridor * a_norm) / scale, C_CORRIDOR))
    # plume: braking force n . F <= max, inside the range at the current state
    if d <= c.plume_activation:
        exact.hs.append((list(c.n_axis), c.plume_max, C_PLUME))
        tight.hs.append((list(c.n_axis), c.plume_max - c.tighten_plume, C_PLUME))
    return exact, tight, ok


def _violations(s: _Sets, c: RtaConstants, f) -> int:
    bits = 0
    if s.ball_on:
        dv = [f[i] - s.ball_c[i] for i in range(3)]
        if _dot(dv, dv) > s.ball_r * s.ball_r or s.ball_r < 0.0:
            bits |= C_SPEED
    for a, b, bit in s.hs:
        if _dot(a, f) > b:
            bits |= bit
    return bits


def _in_box(c: RtaConstants, f) -> bool:
    return all(-c.f_max[i] <= f[i] <= c.f_max[i] for i in range(3))


def project_dykstra(c: RtaConstants, s: _Sets, f0) -> list[float]:
    """FILTER_SWEEPS sweeps of Dykstra's projection of f0 onto ball ∩ half-spaces ∩ box (tightened sets)."""
    nsets = len(s.hs) + 2
    y = [[0.0, 0.0, 0.0] for _ in range(nsets)]
    f = list(f0)
    for _ in range(c.filter_sweeps):
        # ball
        z = [f[i] + y[0][i] for i in range(3)]
        dv = [z[i] - s.ball_c[i] for i in range(3)]
        dn = _norm(dv)
        if dn > s.ball_r:
            sc = s.ball_r / dn
            p = [s.ball_c[i] + dv[i] * sc for i in range(3)]
        else:
            p = z
        y[0] = [z[i] - p[i] for i in range(3)]
        f = p
        # half-spaces
        for j, (a, b, _) in enumerate(s.hs):
            z = [f[i] + y[1 + j][i] for i in range(3)]
            excess = _dot(a, z) - b
            p = [z[i] - excess * a[i] for i in range(3)] if excess > 0.0 else z
            y[1 + j] = [z[i] - p[i] for i in range(3)]
            f = p
        # box (last: the result is inside the actuator box exactly)
        z = [f[i] + y[-1][i] for i in range(3)]
        p = [min(max(z[i], -c.f_max[i]), c.f_max[i]) for i in range(3)]
        y[-1] = [z[i] - p[i] for i in range(3)]
        f = p
    return f


def filter_force(c: RtaConstants, x, f_pol) -> FilterResult:
    """The minimal change of the policy's force that satisfies the translational barrier conditions."""
    exact, tight, ok = filter_sets(c, x)
    active_set = (C_SPEED if exact.ball_on else 0)
    for _, _, bit in exact.hs:
        active_set |= bit
    broken = _violations(tight, c, f_pol)  # the margins are kept: a force inside the exact sets only is moved
    if not ok:
        return FilterResult(list(f_pol), False, True, active_set, broken)
    if broken == 0 and _in_box(c, f_pol):
        return FilterResult(list(f_pol), True, False, active_set, 0)
    f = project_dykstra(c, tight, f_pol)
    feasible = _violations(exact, c, f) == 0 and _in_box(c, f)
    return FilterResult(f, feasible, True, active_set, broken)


def plume_only(c: RtaConstants, x, f) -> list[float]:
    """The backup's force when the full filter is infeasible: only the plume half-space (always feasible:
    it holds F = 0), by one projection, kept if the box clip leaves it satisfied (exact for an axis-aligned n)."""
    r_p, _ = _port(c, x)
    if _norm(r_p) > c.plume_activation:
        return list(f)
    excess = _dot(c.n_axis, f) - (c.plume_max - c.tighten_plume)
    if not excess > 0.0:
        return list(f)
    g = [min(max(f[i] - excess * c.n_axis[i], -c.f_max[i]), c.f_max[i]) for i in range(3)]
    return g if _dot(c.n_axis, g) <= c.plume_max else list(f)


# ------------------------------------------------------------------------------------------ recoverable set
def _attitude_rates(c: RtaConstants, q, w, torque) -> tuple[list[float], list[float]]:
    """(q (x) [0, w], w_dot) at attitude q, rates w under the inertial torque: the quaternion rate without its
    factor 1/2, and Euler's equations w_dot = J^-1 (R(q)^T L - w x J w)."""
    qw = [-(q[1] * w[0] + q[2] * w[1] + q[3] * w[2]),
          q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
          q[0] * w[1] + q[3] * w[0] - q[1] * w[2],
          q[0] * w[2] + q[1] * w[1] - q[2] * w[0]]
    lb = _rotate([q[0], -q[1], -q[2], -q[3]], torque)
    jw = [_dot(c.inertia[i], w) for i in range(3)]
    g = _cross(w, jw)
    rhs = [lb[i] - g[i] for i in range(3)]
    return qw, [_dot(c.inertia_inv[i], rhs) for i in range(3)]


def _unit(q) -> list[float]:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [v / n for v in q]


def predict(c: RtaConstants, x, u) -> list[float]:
    """Next state under the command u over one period: translation exact (ZOH); attitude and rates by one
    midpoint (RK2) step of q_dot = 1/2 q (x) [0, w] and Euler's equations, q renormalised. Flying the backup
    from the testing range for 90 s against the plant (RK4, 4 substeps), it stays within 1.3 deg of the
    plant's attitude where a first-order step (q and w advanced with the period's initial rates) drifted up
    to 83 deg: the rollouts that decide R rely on it (tests/test_rta.py)."""
    r, v, q, w = x[0:3], x[3:6], x[6:10], x[10:13]
    a = [u[i] / c.mass for i in range(3)]
    r1 = [r[i] + v[i] * c.dt + 0.5 * a[i] * c.dt * c.dt for i in range(3)]
    v1 = [v[i] + a[i] * c.dt for i in range(3)]
    torque = u[3:6]
    qw1, wd1 = _attitude_rates(c, q, w, torque)
    q_mid = _unit([q[i] + 0.25 * c.dt * qw1[i] for i in range(4)])
    w_mid = [w[i] + 0.5 * c.dt * wd1[i] for i in range(3)]
    qw2, wd2 = _attitude_rates(c, q_mid, w_mid, torque)
    q1 = _unit([q[i] + 0.5 * c.dt * qw2[i] for i in range(4)])
    w1 = [w[i] + c.dt * wd2[i] for i in range(3)]
    return r1 + v1 + q1 + w1


def los_cos_bound(c: RtaConstants, d: float) -> float:
    """R's lower bound on the cosine of the line-of-sight angle at port distance d (fov min range <= d <=
    recover_range): cos(recover_fov) out to recover_fov_range, then linear down to -1 (any angle) at
    recover_range, the room the backup needs to finish the turnaround while it approaches."""
    if d <= c.recover_fov_range:
        return c.recover_cos_fov
    return c.recover_cos_fov - (c.recover_cos_fov + 1.0) * ((d - c.recover_fov_range)
                                                            / (c.recover_range - c.recover_fov_range))


def _keeps(c: RtaConstants, x, r_p, d: float, corridor_to: float, fov_to: float, cos_fov: float) -> bool:
    """Speed and collision margins >= 0, the corridor cone out to corridor_to and the line-of-sight cosine
    >= cos_fov while fov min range <= d <= fov_to (r_p, d: the port position and distance of x)."""
    if c.speed_v0 + c.speed_k * d - _norm(x[3:6]) < 0.0:
        return False
    port = [r_p[i] + c.port_target[i] for i in range(3)]
    if all(c.box_lo[i] < port[i] < c.box_hi[i] for i in range(3)):
        return False  # inside the keep-out box
    if d <= corridor_to:
        axial = _dot(r_p, c.n_axis)
        lat = [r_p[i] - axial * c.n_axis[i] for i in range(3)]
        if c.corridor_r0 + c.corridor_tan * axial - _norm(lat) < 0.0:
            return False
    if c.fov_min_range <= d <= fov_to:
        axis = _rotate(x[6:10], c.port_body)
        # cos(angle(axis, -r_p)) = axis . (-r_p) / (|axis| |r_p|) >= cos_fov
        if -_dot(axis, r_p) < cos_fov * _norm(c.port_body) * d:
            return False
    return True


def recoverable(c: RtaConstants, x) -> bool:
    """x in R0: speed and collision margins >= 0, the corridor cone (extended beyond its range) holds out to
    recover_corridor_range, body rates within recover_rate (recover_rate_far beyond recover_fov_range), and
    the line-of-sight cosine >= los_cos_bound(d) while fov min range <= d <= recover_range."""
    r_p, _ = _port(c, x)
    d = _norm(r_p)
    rate = c.recover_rate if d <= c.recover_fov_range else c.recover_rate_far
    if not all(abs(x[10 + i]) <= rate for i in range(3)):
        return False
    return _keeps(c, x, r_p, d, c.recover_corridor_range, c.recover_range, los_cos_bound(c, d))


def path_ok(c: RtaConstants, x) -> bool:
    """The state constraints at x (collision box, speed, corridor, field of view — with rollout_fov_deg, a
    margin for the model and the navigation error), as rpod.dynamics.constraints scores them: the rollout below must
    keep every one."""
    r_p, _ = _port(c, x)
    d = _norm(r_p)
    return _keeps(c, x, r_p, d, c.corridor_range, c.fov_range, c.rollout_cos_fov)


def explicit_band(c: RtaConstants, d: float) -> int:
    """The band of E holding port distance d, -1 beyond the last."""
    for b, band in enumerate(c.explicit):
        if d < band.range_hi:
            return b
    return -1


def closing_in_band(c: RtaConstants, v_p, b: int) -> bool:
    """The closing port speed -n . v_p within band b's [closing_min, closing_max] of E: above closing_max the
    plume-limited braking left cannot bring it under the docking gate's maximum before the port plane."""
    v_ax = _dot(v_p, c.n_axis)
    return c.explicit[b].closing_min <= -v_ax <= c.explicit[b].closing_max


def in_explicit_core(c: RtaConstants, x, r_p, v_p, d: float) -> bool:
    """E's band bounds at x (r_p, v_p, d: its port position, velocity and distance), the state constraints
    (path_ok) not included."""
    b = explicit_band(c, d)
    if b < 0:
        return False
    e = c.explicit[b]
    if not all(abs(x[10 + i]) <= e.rate for i in range(3)):
        return False
    if not _norm(x[3:6]) <= e.speed_fraction * (c.speed_v0 + c.speed_k * d):
        return False
    axial = _dot(r_p, c.n_axis)
    lat = [r_p[i] - axial * c.n_axis[i] for i in range(3)]
    if not _norm(lat) <= e.cone_tan * axial:
        return False
    if not closing_in_band(c, v_p, b):
        return False
    v_ax = _dot(v_p, c.n_axis)
    v_lat = [v_p[i] - v_ax * c.n_axis[i] for i in range(3)]
    if not _norm(v_lat) <= e.lateral_speed:
        return False
    q = x[6:10]
    qd = q[0] * c.q_des[0] + q[1] * c.q_des[1] + q[2] * c.q_des[2] + q[3] * c.q_des[3]
    if not abs(qd) >= e.cos_half_attitude:
        return False
    axis = _rotate(q, c.port_body)
    return -_dot(axis, r_p) >= e.cos_los * _norm(c.port_body) * d


def in_explicit(c: RtaConstants, x) -> bool:
    """x in the explicit recoverable set E: every state constraint (path_ok) and the bounds of its band."""
    r_p, v_p = _port(c, x)
    d = _norm(r_p)
    return (_keeps(c, x, r_p, d, c.corridor_range, c.fov_range, c.rollout_cos_fov)
            and in_explicit_core(c, x, r_p, v_p, d))


def backup_recovers(c: RtaConstants, x, backup) -> bool:
    """x in the recoverable set R: x keeps every state constraint (the field of view with rollout_fov_deg, a
    margin for the model) and is in the explicit set E or has its port within the field of view's min range
    at a closing speed within E's first band (closing_in_band), or the backup, flown on the RTA's one-step
    model (predict) from x with its force limited by the plume half-space (plume_only), keeps them and gets
    there within recover_rollout_steps periods."""
    return rollout(c, x, backup)[0]


def rollout(c: RtaConstants, x, backup) -> tuple[bool, int]:
    """backup_recovers(c, x, backup) and the number of model steps it flew (at most recover_rollout_steps:
    the loop the worst case of a call is made of). Each state from x on must keep the state constraints;
    the first one in E, or with its port within the field of view's min range at a closing speed in E's first
    band, ends it (recoverable)."""
    xk = list(x)
    for k in range(c.recover_rollout_steps + 1):
        r_p, v_p = _port(c, xk)
        d = _norm(r_p)
        if not _keeps(c, xk, r_p, d, c.corridor_range, c.fov_range, c.rollout_cos_fov):
            return False, k
        if (d <= c.fov_min_range and closing_in_band(c, v_p, 0)) or in_explicit_core(c, xk, r_p, v_p, d):
            return True, k
        if k == c.recover_rollout_steps:
            break
        u = [float(v) for v in np.asarray(backup(np.asarray(xk, dtype=np.float64))).reshape(6)]
        u = plume_only(c, xk, u[0:3]) + u[3:6]
        xk = predict(c, xk, u)
    return False, c.recover_rollout_steps


# ------------------------------------------------------------------------------------------ the step
def backup_command(c: RtaConstants, x, backup) -> list[float]:
    """What BACKUP mode applies: the backup's command, its force through the same filter where that is
    feasible, else with the plume half-space alone (plume_only)."""
    out = [float(v) for v in np.asarray(backup(np.asarray(x, dtype=np.float64))).reshape(6)]
    fb = filter_force(c, x, out[0:3])
    if fb.feasible:
        return fb.force + out[3:6]
    return plume_only(c, x, out[0:3]) + out[3:6]


class RtaBackup:
    """BACKUP mode as a batched controller (states (n, 13) -> (n, 6)): the baseline through the filter."""

    name = "rta-backup"

    def __init__(self, sc: Scenario) -> None:
        self.c = rta_constants(sc)
        self.backup = BaselineController(sc)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        return np.array([backup_command(self.c, [float(v) for v in row], self.backup) for row in x])

@dataclass
class RtaState:
    """Caller-owned state (the C struct <prefix>_rta_state): mode and the hysteresis counter."""

    mode: int = MODE_POLICY
    clean_steps: int = 0
    switches: int = 0       # switches to the backup so far (each doubles the hysteresis, up to 2^MAX_DOUBLINGS)
    stale_steps: int = 0    # bad (non-finite or frozen) measurements in a row
    have_estimate: int = 0  # estimate and last_command hold the last period's state and command
    estimate: list = field(default_factory=lambda: [0.0] * 13)
    last_command: list = field(default_factory=lambda: [0.0] * 6)
    last_input: list = field(default_factory=lambda: [0.0] * 13)


@dataclass
class RtaInfo:
    mode: int
    reason: int          # R_* bits of a backup step (0 otherwise)
    active: int          # C_* bits of the constraints the filter applied this step
    predicted: int       # C_* bits the policy's force would break
    policy_status: int
    feasible: bool
    status: int = RTA_OK  # the step's return value (RTA_*)


STATE_MAX = 1e9   # the largest |component| of a measurement or estimate taken as a state (SI units)


def is_state(x) -> bool:
    """x is a state (RTA-REQ-14): every component finite and within STATE_MAX, |q|^2 in [0.25, 4]."""
    if not all(math.isfinite(v) and abs(v) <= STATE_MAX for v in x):
        return False
    return 0.25 <= sum(v * v for v in x[6:10]) <= 4.0


def required_clean_steps(c: RtaConstants, switches: int) -> int:
    """Clean periods in a row needed to hand back after `switches` switches to the backup."""
    return c.hysteresis_steps << min(max(switches - 1, 0), MAX_DOUBLINGS)


SWITCHES_MAX = 1 << 30


def sanitize(c: RtaConstants, st: RtaState) -> None:
    """A corrupted state (an unknown mode, counters out of range) is read as BACKUP with counters clamped."""
    if st.mode not in (MODE_POLICY, MODE_FILTERED, MODE_BACKUP):
        st.mode = MODE_BACKUP
    st.clean_steps = min(max(st.clean_steps, 0), c.hysteresis_steps << MAX_DOUBLINGS)
    st.switches = min(max(st.switches, 0), SWITCHES_MAX)
    st.stale_steps = min(max(st.stale_steps, 0), c.dead_reckoning_steps + 1)
    est_ok = all(math.isfinite(v) and abs(v) <= STATE_MAX for v in st.estimate + st.last_command)
    qn2 = sum(v * v for v in st.estimate[6:10]) if est_ok else 0.0
    if st.have_estimate != 1 or not est_ok or not 0.25 <= qn2 <= 4.0:
        st.have_estimate = 0


def _enter_backup(st: RtaState) -> None:
    if st.mode != MODE_BACKUP:
        st.clean_steps = 0
        st.switches = min(st.switches + 1, SWITCHES_MAX)
    st.mode = MODE_BACKUP


def rta_step(c: RtaConstants, st: RtaState, y, u_pol, policy_status: int, backup) -> tuple[list[float], RtaInfo]:
    """One RTA period. y: the measured state (13,), u_pol: the policy's command for it (6,) and its status,
    backup: x -> (6,). Updates st in place, returns (command (6,), info).

    A measurement that is not finite or repeats the previous one exactly (frozen) is not used: the RTA flies
    BACKUP on its own prediction of the state (dead reckoning from the last good state and the commands
    since) for up to dead_reckoning_steps periods, then commands zero (coast) with an error status."""
    y = [float(v) for v in y]
    u_pol = [float(v) for v in u_pol]
    sanitize(c, st)
    finite = is_state(y)
    frozen = st.have_estimate == 1 and finite and y == st.last_input
    st.last_input = list(y)
    if finite and not frozen:
        st.stale_steps = 0
        out, info = _decide(c, st, y, u_pol, policy_status, backup)
        st.estimate, st.last_command, st.have_estimate = list(y), list(out), 1
        return out, info
    st.stale_steps = min(st.stale_steps + 1, c.dead_reckoning_steps + 1)
    reason = R_NONFINITE if not finite else R_FROZEN
    _enter_backup(st)
    st.clean_steps = 0
    if st.have_estimate == 1 and st.stale_steps <= c.dead_reckoning_steps:
        x = predict(c, st.estimate, st.last_command)
        out = backup_command(c, x, backup)
        st.estimate, st.last_command = x, list(out)
        return out, RtaInfo(MODE_BACKUP, reason, 0, 0, int(policy_status), False)
    st.have_estimate = 0
    status = RTA_ERR_NONFINITE_INPUT if not finite else RTA_ERR_STALE_INPUT
    return [0.0] * 6, RtaInfo(MODE_BACKUP, reason, 0, 0, int(policy_status), False, status)


def _decide(c: RtaConstants, st: RtaState, x, u_pol, policy_status: int, backup) -> tuple[list[float], RtaInfo]:
    """The decision on a good measurement x: policy, filtered or backup."""
    reason = 0
    if policy_status == POLICY_WARN_ENVELOPE:
        reason |= R_ENVELOPE
    elif policy_status != POLICY_OK:
        reason |= R_POLICY_ERROR
    fr = FilterResult(list(u_pol[0:3]), False, False, 0, 0)
    cand = list(u_pol)
    if reason == 0:
        fr = filter_force(c, x, u_pol[0:3])
        if not fr.feasible:
            reason |= R_INFEASIBLE
        else:
            cand = fr.force + u_pol[3:6]
            xn = predict(c, x, cand)
            if not backup_recovers(c, xn, backup):
                reason |= R_UNRECOVERABLE
    if st.mode == MODE_BACKUP:
        near = _norm(_port(c, x)[0]) <= c.handback_min_range
        # clean only once the state itself is back in the hand-built set R0 (the turnaround done, rates low):
        # a hand-back mid-recovery let a defective policy undo it
        clean = reason == 0 and not near and recoverable(c, x)
        st.clean_steps = st.clean_steps + 1 if clean else 0
        if st.clean_steps < required_clean_steps(c, st.switches):
            reason |= R_HYSTERESIS
    if reason != 0:
        _enter_backup(st)
        out = backup_command(c, x, backup)
        return out, RtaInfo(MODE_BACKUP, reason, fr.active, fr.predicted, int(policy_status), fr.feasible)
    st.mode = MODE_FILTERED if fr.changed else MODE_POLICY
    st.clean_steps = 0
    return cand, RtaInfo(st.mode, 0, fr.active, fr.predicted, int(policy_status), True)


class RtaReference:
    """The Python reference RTA around a policy, batched over independent runs (one RtaState per run).

    policy: states (n, 13) -> (commands (n, 6), statuses (n,)) (e.g. the generated C policy via cffi)."""

    def __init__(self, sc: Scenario, policy) -> None:
        self.c = rta_constants(sc)
        self.sc = sc
        self.policy = policy
        self.backup = BaselineController(sc)
        self.states: list[RtaState] = []
        self.last_info: list[RtaInfo] = []

    def reset(self, n: int) -> None:
        self.states = [RtaState() for _ in range(n)]

    def step(self, idx: np.ndarray, x: np.ndarray) -> np.ndarray:
        u_pol, status = self.policy(x)
        out = np.empty((len(idx), 6))
        self.last_info = []
        for k, i in enumerate(idx):
            u, info = rta_step(self.c, self.states[int(i)], x[k], u_pol[k], int(status[k]), self.backup)
            out[k] = u
            self.last_info.append(info)
        return out


def call_loops(c: RtaConstants, x, u_pol, policy_status: int, backup) -> dict:
    """The bounded loops one BACKUP-mode period at the good measurement x runs (the longest path of a call):
    whether the policy's filter runs its Dykstra sweeps, how many rollout steps decide R, whether the backup's
    filter runs its sweeps. For the worst-case measurement (rpod.sil.pil.with_rta.worst_path)."""
    x = [float(v) for v in x]
    u_pol = [float(v) for v in u_pol]
    _, tight, ok = filter_sets(c, x)

    def sweeps(f) -> bool:  # filter_force runs project_dykstra
        return ok and (_violations(tight, c, f) != 0 or not _in_box(c, f))

    out = {"policy_sweeps": False, "rollout_steps": 0, "backup_sweeps": False}
    if policy_status == POLICY_OK:
        fr = filter_force(c, x, u_pol[0:3])
        out["policy_sweeps"] = sweeps(u_pol[0:3])
        if fr.feasible:
            out["rollout_steps"] = rollout(c, predict(c, x, fr.force + u_pol[3:6]), backup)[1]
    ub = [float(v) for v in np.asarray(backup(np.asarray(x, dtype=np.float64))).reshape(6)]
    out["backup_sweeps"] = sweeps(ub[0:3])
    return out
