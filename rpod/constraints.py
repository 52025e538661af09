"""Path constraints of the docking scenario as margins h >= 0 in physical units ([constraints] in the config).

A run violates a constraint if h < 0 at any step. Every function takes one state (13,) or a batch (N, 13),
numpy float64 or torch (rpod.backend), like rpod.plant. A constraint that only applies inside a range of
port distances d = |r_p| returns +inf outside it ("not active"). Geometry: docs/constraints.png
(rpod.constraint_figure).

* collision (m): signed distance of the chaser port point to the target's keep-out box, > 0 outside
  (the box is [target] collision_box_*; h < 0 exactly where rpod.plant.collided() is true).
* speed (m/s): v0 + k d - |v| with v the centre-of-mass velocity (affine in the force over one step).
* corridor (m): inside d <= corridor range, radius of the approach cone at the port's axial distance minus
  the port's lateral offset. The cone is about the target docking axis n_t (out of the target port), its
  radius is radius_at_port in the port plane and grows with tan(half angle) along n_t.
* fov (deg): inside min_range <= d <= range, half angle minus the angle between the chaser docking axis
  R r_c/|r_c| and the line of sight from the chaser port to the target port (-r_p).
* plume (N): inside d <= plume range, max_force minus the braking force -F . a (a = -n_t, the approach
  direction): with the paper's force commanded in I, a braking force along the approach axis is produced by
  jets whose exhaust points at the target. Depends on the command u (F, saturated, in I).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rpod import backend as B
from rpod.config import Constraints, Scenario
from rpod.plant import port_position_inertial, port_state
from rpod.rotations import cross, quat_rotate

NAMES = ("collision", "speed", "corridor", "fov", "plume")
UNITS = {"collision": "m", "speed": "m/s", "corridor": "m", "fov": "deg", "plume": "N"}
STATE_CONSTRAINTS = NAMES[:-1]  # h(x); plume is h(x, u)


class NoConstraintsError(ValueError):
    """The scenario file has no [constraints] table."""


def _cs(sc: Scenario) -> Constraints:
    if sc.constraints is None:
        raise NoConstraintsError(f"scenario '{sc.name}' ({sc.path}) has no [constraints] table")
    return sc.constraints


def _norm(v: Any) -> Any:
    return B.sqrt((v * v).sum(-1))


def _inactive(h: Any, active: Any) -> Any:
    return B.where(active, h, B.const(h, np.inf))


def collision_margin(x: Any, sc: Scenario) -> Any:
    """Signed distance (m) of the chaser port to the keep-out box: > 0 outside, < 0 strictly inside."""
    p = port_position_inertial(x, sc)
    lo, hi = B.const(p, sc.box_lo), B.const(p, sc.box_hi)
    a, b = lo - p, p - hi                       # > 0 on the outer side of each face
    e = B.where(a > b, a, b)                    # per axis: distance outside the slab (< 0 inside it)
    outside = _norm(B.where(e > 0, e, e * 0.0))
    deepest = B.amax(e)                         # < 0 only when inside all three slabs
    return outside + B.where(deepest < 0, deepest, deepest * 0.0)


def speed_margin(x: Any, sc: Scenario) -> Any:
    """v0 + k d - |v_CoM| (m/s), d the port distance."""
    cs = _cs(sc)
    r_p, _ = port_state(x, sc)
    return cs.speed_v0 + cs.speed_k * _norm(r_p) - _norm(x[..., 3:6])


def corridor_margin(x: Any, sc: Scenario) -> Any:
    """Cone radius at the port's axial distance minus its lateral offset (m), while d <= corridor range."""
    cs = _cs(sc)
    r_p, _ = port_state(x, sc)
    n = B.const(r_p, sc.target_axis)
    axial = (r_p * n).sum(-1)
    lateral = _norm(r_p - axial[..., None] * n)
    h = cs.corridor_radius_at_port + math.tan(math.radians(cs.corridor_half_angle_deg)) * axial - lateral
    return _inactive(h, _norm(r_p) <= cs.corridor_range)


def fov_angle_deg(x: Any, sc: Scenario) -> Any:
    """Angle (deg) between the chaser docking axis and the line of sight chaser port -> target port."""
    r_p, _ = port_state(x, sc)
    axis = quat_rotate(x[..., 6:10], B.const(r_p, np.broadcast_to(sc.chaser_axis_body, r_p.shape)))
    los = -r_p
    return B.atan2(_norm(cross(axis, los)), (axis * los).sum(-1)) * (180.0 / math.pi)


def fov_margin(x: Any, sc: Scenario) -> Any:
    """Half angle minus the line-of-sight angle (deg), while min_range <= d <= range."""
    cs = _cs(sc)
    r_p, _ = port_state(x, sc)
    d = _norm(r_p)
    h = cs.fov_half_angle_deg - fov_angle_deg(x, sc)
    return _inactive(h, (d >= cs.fov_min_range) & (d <= cs.fov_range))


def braking_force(u: Any, sc: Scenario) -> Any:
    """Force component (N) against the approach direction: the jets producing it fire at the target."""
    return (u[..., 0:3] * B.const(u, sc.target_axis)).sum(-1)


def plume_margin(x: Any, u: Any, sc: Scenario) -> Any:
    """max_force minus the braking force of the command u (N), while d <= plume range."""
    cs = _cs(sc)
    r_p, _ = port_state(x, sc)
    h = cs.plume_max_force - braking_force(u, sc)
    return _inactive(h, _norm(r_p) <= cs.plume_range)


def state_margins(x: Any, sc: Scenario) -> dict[str, Any]:
    """The constraints of the state alone: {name: h (...,)}."""
    return {"collision": collision_margin(x, sc), "speed": speed_margin(x, sc),
            "corridor": corridor_margin(x, sc), "fov": fov_margin(x, sc)}


def margins(x: Any, u: Any, sc: Scenario) -> dict[str, Any]:
    """Every constraint for a state x and the (saturated) command u applied there: {name: h (...,)}."""
    return {**state_margins(x, sc), "plume": plume_margin(x, u, sc)}


def penalty(h: Any, weight: float, band: float) -> Any:
    """Smooth reward penalty (>= 0): weight * max(0, (band - h) / band)^2; 0 for h >= band or inactive (inf)."""
    s = B.clip((band - h) * (1.0 / band), 0.0, np.inf)  # clip, not where: s * 0 would be NaN for h = inf
    return weight * s * s


def reward_penalty(x: Any, u_sat: Any, x_next: Any, sc: Scenario) -> Any:
    """Sum of the penalties of the speed, corridor, fov (at x_next, where u leads) and plume (x, u) margins.

    Collision keeps the paper's own reward term. Constraints of weight 0 are not evaluated."""
    cs = sc.constraints
    total = x[..., 0] * 0.0
    if cs is None or not cs.any_penalty:
        return total
    funcs = {"speed": lambda: speed_margin(x_next, sc), "corridor": lambda: corridor_margin(x_next, sc),
             "fov": lambda: fov_margin(x_next, sc), "plume": lambda: plume_margin(x, u_sat, sc)}
    for name, h in funcs.items():
        p = cs.penalty[name]
        if p.weight > 0:
            total = total + penalty(h(), p.weight, p.band)
    return total


def trajectory_margins(states: np.ndarray, actions: np.ndarray, sc: Scenario) -> dict[str, np.ndarray]:
    """Margins along saved runs: state constraints on states (runs, T+1, 13) -> (runs, T+1), plume on
    (state, action) pairs -> (runs, T). NaN where a run had ended (NaN rows stay NaN)."""
    x = np.asarray(states, dtype=np.float64)
    u = np.asarray(actions, dtype=np.float64)
    alive_x = ~np.isnan(x[..., 0])
    alive_u = ~np.isnan(u[..., 0])
    xs = np.where(alive_x[..., None], x, 0.0)
    xs[..., 6] = np.where(alive_x, xs[..., 6], 1.0)  # a unit quaternion for the padding, masked below
    out = {k: np.where(alive_x, v, np.nan) for k, v in state_margins(xs, sc).items()}
    us = np.where(alive_u[..., None], u, 0.0)
    out["plume"] = np.where(alive_u, plume_margin(xs[:, :-1], us, sc), np.nan)
    return out


def summarize_margins(m: dict[str, np.ndarray], dt: float) -> dict[str, dict]:
    """Per constraint: runs with a violation, total violation time over all runs (s), worst margin (None if
    the constraint never applied), the runs in which it applied, and its units."""
    out = {}
    for name in NAMES:
        h = m[name]
        viol = h < 0  # NaN and inf compare False
        finite = np.where(np.isfinite(h), h, np.inf)
        worst = float(finite.min()) if finite.size else math.inf
        out[name] = {
            "runs_violated": int(viol.any(-1).sum()),
            "violation_time_s": float(viol.sum() * dt),
            "worst_margin": worst if math.isfinite(worst) else None,
            "runs_active": int(np.isfinite(finite).any(-1).sum()),
            "units": UNITS[name],
        }
    return out
