"""Batched 6-DOF rigid-body plant of the chaser (CSM) relative to the stationary target (LM).

Conventions (docs/architecture.md, "Physics conventions"):

* State x = [r (3), v (3), q (4), omega (3)]: CoM position and velocity in the target-centred inertial
  frame I (m, m/s), attitude quaternion (scalar-first Hamilton, R(q) maps B -> I), body rates (rad/s).
* Control u = [F (3), L (3)] commanded in I (N, N*m), each component saturated at its limit.
  F/m drives v; L_B = R(q)^T L drives omega through Euler's equations
  omega_dot = J^-1 (L_B - omega x J omega); q_dot = 1/2 Omega(q) omega = 1/2 q (x) [0, omega].
* Zero-order hold over dt, integrated by RK4 with `scenario.substeps` substeps; q renormalised after the
  step and kept in the hemisphere q . q_ref >= 0 (sign flips change no physics, see docs/architecture.md).

Every function takes one state (13,) or a batch (N, 13), as numpy float64 (the reference) or torch
tensors (training); one definition of the equations serves both. A batch may fly per-run physical
parameters (PlantParams: mass, inertia, thrust scale and misalignment; numpy), as the fault campaign's
dispersions and actuator faults do; without them every run has the scenario's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rpod.dynamics import backend as B
from rpod.dynamics.rotations import cross, euler321, quat_mul, quat_rotate, quat_rotate_inv
from rpod.scenario.config import Dispersions, Scenario

STATE_NAMES = ("r_x", "r_y", "r_z", "v_x", "v_y", "v_z", "q_w", "q_x", "q_y", "q_z", "w_x", "w_y", "w_z")
STATE_UNITS = ("m", "m", "m", "m/s", "m/s", "m/s", "1", "1", "1", "1", "rad/s", "rad/s", "rad/s")
ACTION_NAMES = ("F_x", "F_y", "F_z", "L_x", "L_y", "L_z")
ACTION_UNITS = ("N", "N", "N", "N*m", "N*m", "N*m")


@dataclass(frozen=True)
class PlantParams:
    """Per-run physical parameters of a numpy batch of n runs; a field left None is the scenario's value."""

    mass: np.ndarray | None = None          # (n,) kg
    inertia: np.ndarray | None = None       # (n, 3, 3) kg m^2, body frame
    inertia_inv: np.ndarray | None = None   # (n, 3, 3) its inverse
    thrust_gain: np.ndarray | None = None   # (n, 3) fraction of the commanded force each I axis delivers
    misalignment: np.ndarray | None = None  # (n, 3, 3) rotation of the delivered force (thrust misalignment)

    def __post_init__(self) -> None:
        if (self.inertia is None) != (self.inertia_inv is None):
            raise ValueError("PlantParams: inertia and inertia_inv go together")

    def take(self, idx: np.ndarray) -> PlantParams:
        """The parameters of runs idx (the runs still flying)."""
        return replace(self, **{k: None if v is None else v[idx] for k, v in vars(self).items()})

    def applied(self, u_sat: np.ndarray) -> np.ndarray:
        """The command the actuators deliver for the saturated command u_sat (n, 6): the force scaled per
        axis, then rotated; the torque as commanded."""
        if self.thrust_gain is None and self.misalignment is None:
            return u_sat
        u = u_sat.copy()
        if self.thrust_gain is not None:
            u[:, 0:3] *= self.thrust_gain
        if self.misalignment is not None:
            u[:, 0:3] = np.einsum("nij,nj->ni", self.misalignment, u[:, 0:3])
        return u


def measured(x: np.ndarray, nav: Dispersions, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """The navigation solution of true states x (n, 13): Gaussian errors of 1-sigma scale * nav's per axis on
    position, velocity and rates, and the attitude turned by a small rotation of 1-sigma scale *
    nav_attitude_deg about each body axis (renormalised)."""
    n = len(x)
    y = x.copy()
    sig = scale * np.array([nav.nav_position_m] * 3 + [nav.nav_velocity_m_s] * 3)
    y[:, 0:6] += rng.normal(size=(n, 6)) * sig
    dth = rng.normal(size=(n, 3)) * (scale * np.radians(nav.nav_attitude_deg))
    q = quat_mul(y[:, 6:10], np.concatenate([np.ones((n, 1)), 0.5 * dth], 1))
    y[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    y[:, 10:13] += rng.normal(size=(n, 3)) * (scale * np.radians(nav.nav_rate_deg_s))
    return y


def _inertia_times(m_nominal: np.ndarray, m_per_run: np.ndarray | None, v: Any) -> Any:
    """The scenario's 3x3 matrix, or the per-run ones (n, 3, 3), times the vectors v (n, 3)."""
    if m_per_run is None:
        return B.matvec(m_nominal, v)
    return np.einsum("nij,nj->ni", m_per_run, v)


def saturate(u: Any, scenario: Scenario) -> Any:
    """Clip each force/torque component to its actuator limit (I frame)."""
    lim = scenario.action_limit
    return B.clip(u, -lim, lim)


def derivative(x: Any, u_sat: Any, scenario: Scenario, params: PlantParams | None = None) -> Any:
    """Continuous-time dynamics x_dot = f(x, u) for an already saturated (and delivered) u; params: per run."""
    v = x[..., 3:6]
    q = x[..., 6:10]
    w = x[..., 10:13]
    force = u_sat[..., 0:3]
    torque_b = quat_rotate_inv(q, u_sat[..., 3:6])
    qw, qv = q[..., 0:1], q[..., 1:4]
    # q_dot = 1/2 q (x) [0, w]: scalar part -1/2 qv.w, vector part 1/2 (qw w + qv x w)
    q_dot = 0.5 * B.concat([-(qv * w).sum(-1, keepdims=True), qw * w + cross(qv, w)])
    p = params or _NOMINAL
    jw = _inertia_times(scenario.inertia, p.inertia, w)
    w_dot = _inertia_times(scenario.inertia_inv, p.inertia_inv, torque_b - cross(w, jw))
    inv_mass = 1.0 / scenario.mass if p.mass is None else (1.0 / p.mass)[:, None]
    return B.concat([v, force * inv_mass, q_dot, w_dot])


_NOMINAL = PlantParams()


def normalize_quat(x: Any, scenario: Scenario) -> Any:
    """Unit-normalise q and put it in the hemisphere q . q_ref >= 0."""
    q = x[..., 6:10]
    q = q / B.sqrt((q * q).sum(-1, keepdims=True))
    dot = (q * B.const(q, scenario.q_ref)).sum(-1, keepdims=True)
    q = B.where(dot < 0, -q, q)
    return B.concat([x[..., 0:6], q, x[..., 10:13]])


def step(x: Any, u: Any, dt: float, scenario: Scenario, params: PlantParams | None = None) -> Any:
    """One zero-order-hold step: saturate u, deliver it (params: per-run thrust scale and misalignment),
    integrate dt seconds (RK4, params: per-run mass and inertia), renormalise q."""
    sc = scenario
    u_sat = saturate(u, sc)
    if params is not None:
        u_sat = params.applied(u_sat)
    h = float(dt) / sc.substeps
    for _ in range(sc.substeps):
        k1 = derivative(x, u_sat, sc, params)
        k2 = derivative(x + (0.5 * h) * k1, u_sat, sc, params)
        k3 = derivative(x + (0.5 * h) * k2, u_sat, sc, params)
        k4 = derivative(x + h * k3, u_sat, sc, params)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return normalize_quat(x, sc)


def _port_body(x: Any, sc: Scenario) -> Any:
    return B.const(x, np.broadcast_to(sc.port_body, x[..., 0:3].shape))


def port_position_inertial(x: Any, scenario: Scenario) -> Any:
    """Chaser docking-port position in I (m): r + R r_c."""
    return x[..., 0:3] + quat_rotate(x[..., 6:10], _port_body(x, scenario))


def port_state(x: Any, scenario: Scenario) -> tuple[Any, Any]:
    """Chaser port relative to the target port, in I: r_p = r + R r_c - r_t, v_p = v + R (w x r_c)."""
    r_p = port_position_inertial(x, scenario) - B.const(x, scenario.port_target)
    v_p = x[..., 3:6] + quat_rotate(x[..., 6:10], cross(x[..., 10:13], _port_body(x, scenario)))
    return r_p, v_p


def _wrap_deg(a: Any) -> Any:
    return (a + 180.0) % 360.0 - 180.0


def gate_margins(x: Any, scenario: Scenario) -> dict[str, Any]:
    """Each docking gate as (value - limit) <= 0 when satisfied, for diagnostics and docked()."""
    sc = scenario
    r_p, v_p = port_state(x, sc)
    phi, theta, psi = euler321(x[..., 6:10])
    target = sc.dock_euler_deg
    rate_deg = B.abs_(x[..., 10:13]) * (180.0 / np.pi)
    vx_mid = 0.5 * (sc.dock_vx[0] + sc.dock_vx[1])
    vx_half = 0.5 * (sc.dock_vx[1] - sc.dock_vx[0])
    euler_err = B.stack([B.abs_(_wrap_deg(phi - target[0])), B.abs_(_wrap_deg(theta - target[1])),
                         B.abs_(_wrap_deg(psi - target[2]))])
    return {
        "r_p": B.amax(B.abs_(r_p)) - sc.dock_pos_tol,
        "v_px": B.abs_(v_p[..., 0] - vx_mid) - vx_half,
        "v_pyz": B.amax(B.abs_(v_p[..., 1:3])) - sc.dock_vyz_tol,
        "euler": B.amax(euler_err) - sc.dock_euler_tol_deg,
        "omega": B.amax(rate_deg) - sc.dock_rate_tol_deg_s,
    }


def docked(x: Any, scenario: Scenario) -> Any:
    """True where every docking gate of the paper holds (port position, velocity, 3-2-1 attitude, rates)."""
    m = gate_margins(x, scenario)
    ok = (m["r_p"] <= 0) & (m["v_px"] <= 0) & (m["v_pyz"] <= 0) & (m["euler"] <= 0) & (m["omega"] <= 0)
    return ok


def in_collision_box(p: Any, scenario: Scenario) -> Any:
    """True where a point p (..., 3) in I is strictly inside the target's collision box."""
    return B.all_((p > B.const(p, scenario.box_lo)) & (p < B.const(p, scenario.box_hi)), -1)


def collided(x: Any, scenario: Scenario) -> Any:
    """True where the chaser port point is strictly inside the target's collision box."""
    return in_collision_box(port_position_inertial(x, scenario), scenario)
