"""Scenario configuration: one typed, immutable object read from a TOML file.

Every number of the docking scenario (mass, inertia, limits, ports, gates, ranges, reward weights) comes
from here, so a copied and edited TOML file flies everything on a new scenario. Each table is a typed record
(rpod.scenario.tables) read by the one reader (rpod.scenario.reader): bad input raises :class:`ConfigError`
naming the file and the dotted key.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from rpod.common.paths import DEFAULT_CONFIG
from rpod.scenario.reader import ConfigError, read_only, read_table
from rpod.scenario.tables import (
    BaselineTable,
    ConstraintsTable,
    Dispersions,
    GuidanceTable,
    Range,
    ScenarioFile,
    TargetTable,
)

__all__ = ["DEFAULT_CONFIG", "ConfigError", "Constraints", "Dispersions", "Penalty", "Range",
           "Scenario", "load_scenario", "scenario_from_table"]

# Sections that describe how a controller is made or scored, not the plant it flies: they are not hashed, so
# a policy file still loads when they change ([constraints] scores runs and shapes the training reward, the
# way [train] shapes training).
_NON_SCENARIO_SECTIONS = ("train", "baseline", "guidance", "constraints", "rta", "dispersions")


@dataclass(frozen=True)
class Penalty:
    """Reward penalty of one constraint per step (rpod.dynamics.constraints.penalty): weight * s^2 inside the band,
    weight * (2 s - 1) beyond, s = max(0, (band - (h - margin)) / band) (band and margin in h's units), at
    most `cap` (reward units; the optional key penalty_max, absent: no cap). The optional margin
    (penalty_margin_<unit>, default 0) moves the penalty's boundary inside the constraint, which itself
    stays where the table puts it for every measurement."""

    weight: float
    band: float
    cap: float = math.inf
    margin: float = 0.0   # the penalty sees h - margin: training aims this far inside (key penalty_margin_<unit>)


@dataclass(frozen=True)
class Constraints:
    """Path constraints ([constraints]; rpod.dynamics.constraints evaluates them). Angles in degrees, SI otherwise."""

    speed_v0: float             # m/s
    speed_k: float              # 1/s
    corridor_range: float       # m
    corridor_half_angle_deg: float
    corridor_radius_at_port: float  # m
    fov_range: float            # m
    fov_min_range: float        # m
    fov_half_angle_deg: float
    plume_range: float          # m
    plume_max_force: float      # N
    penalty: dict[str, Penalty]  # by constraint name (speed, corridor, fov, plume)

    @property
    def any_penalty(self) -> bool:
        return any(p.weight > 0 for p in self.penalty.values())


_PENALTY_UNIT = {"speed": "m_s", "corridor": "m", "fov": "deg", "plume": "N"}  # of each band and margin key


def _constraints(t: ConstraintsTable | None) -> Constraints | None:
    """The path constraints of [constraints]; a file without the table has none."""
    if t is None:
        return None
    penalty = {}
    for name, unit in _PENALTY_UNIT.items():
        sub = getattr(t, name)
        penalty[name] = Penalty(sub.penalty_weight, getattr(sub, f"penalty_band_{unit}"), sub.penalty_max,
                                getattr(sub, f"penalty_margin_{unit}"))
    return Constraints(
        speed_v0=t.speed.v0_m_s, speed_k=t.speed.k_1_s,
        corridor_range=t.corridor.range_m, corridor_half_angle_deg=t.corridor.half_angle_deg,
        corridor_radius_at_port=t.corridor.radius_at_port_m,
        fov_range=t.fov.range_m, fov_min_range=t.fov.min_range_m, fov_half_angle_deg=t.fov.half_angle_deg,
        plume_range=t.plume.range_m, plume_max_force=t.plume.max_force_N,
        penalty=penalty,
    )


@dataclass(frozen=True, eq=False)  # identity hash: usable as a cache key
class Scenario:
    """The docking scenario. Arrays are read-only float64; angles in the names' units.

    Derived quantities (action limits, reference quaternions, docked CoM) are computed once per object:
    the plant and the reward read them every step."""

    name: str
    path: str
    hash: str
    # time
    dt: float
    substeps: int
    train_episode_s: float
    test_episode_s: float
    # chaser
    mass: float
    inertia: np.ndarray
    inertia_inv: np.ndarray
    force_limit: np.ndarray
    torque_limit: np.ndarray
    port_body: np.ndarray
    # target
    port_target: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    r_col: float
    # docking gates
    dock_pos_tol: float
    dock_vx: tuple[float, float]
    dock_vyz_tol: float
    dock_euler_deg: np.ndarray
    dock_euler_tol_deg: float
    dock_rate_tol_deg_s: float
    # initial conditions
    nominal_r: np.ndarray
    nominal_v: np.ndarray
    nominal_euler_deg: np.ndarray
    nominal_omega_deg_s: np.ndarray
    ranges: dict[str, Range]
    # reward
    M: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    c: float
    d: float
    gamma1: float
    gamma2: float
    d_quality: float  # fraction of the docking bonus scaled by the final state's quality (ours; 0: the paper's)
    # LQR reference design
    lqr_origin_offset: np.ndarray
    lqr_q_pos: np.ndarray
    lqr_q_vel: np.ndarray
    lqr_r_acc: np.ndarray
    lqr_design_time_s: float
    # path constraints (None: the file has no [constraints] table)
    constraints: Constraints | None
    # [baseline] typed; [train] and [rta] kept raw (rpod.train.hyperparams and rpod.control.rta read them)
    baseline: BaselineTable | None = field(repr=False)  # None: the file has no [baseline]
    guidance: GuidanceTable | None = field(repr=False)  # None: the file has no [guidance]
    train: dict = field(repr=False)
    table: dict = field(repr=False)  # the whole parsed TOML (stored in checkpoints)
    # [dispersions] (None: the file has none)
    dispersions: Dispersions | None = None

    @cached_property
    def action_limit(self) -> np.ndarray:
        """[F limits (N), L limits (N*m)] per component: the +/-1 action scale."""
        return read_only(np.concatenate([self.force_limit, self.torque_limit]))

    @cached_property
    def q_des(self) -> np.ndarray:
        """Docked attitude quaternion (scalar-first Hamilton, B->I)."""
        from rpod.dynamics.rotations import quat_from_euler321

        return read_only(quat_from_euler321(np.deg2rad(self.dock_euler_deg)))

    @cached_property
    def q_nominal(self) -> np.ndarray:
        from rpod.dynamics.rotations import quat_from_euler321

        return read_only(quat_from_euler321(np.deg2rad(self.nominal_euler_deg)))

    @cached_property
    def q_ref(self) -> np.ndarray:
        """Hemisphere reference: the plant keeps q with q . q_ref >= 0 (docs/architecture.md, hemisphere rule)."""
        s = self.q_nominal + self.q_des
        return read_only(s / np.linalg.norm(s))

    @cached_property
    def r_dock_com(self) -> np.ndarray:
        """Centre-of-mass position at which the ports coincide in the docked attitude."""
        from rpod.dynamics.rotations import quat_to_matrix

        return read_only(self.port_target - quat_to_matrix(self.q_des) @ self.port_body)

    @cached_property
    def chaser_axis_body(self) -> np.ndarray:
        """Unit chaser docking axis in B: from the CoM towards the port (r_c / |r_c|)."""
        return read_only(self.port_body / np.linalg.norm(self.port_body))

    @cached_property
    def target_axis(self) -> np.ndarray:
        """Unit docking axis out of the target port, in I: docked, the chaser axis faces it, -R(q_des) r_c/|r_c|.
        The approach direction (chaser towards target) is its negative."""
        from rpod.dynamics.rotations import quat_to_matrix

        return read_only(-(quat_to_matrix(self.q_des) @ self.chaser_axis_body))

    @property
    def test_steps(self) -> int:
        return int(round(self.test_episode_s / self.dt))

    @property
    def train_steps(self) -> int:
        return int(round(self.train_episode_s / self.dt))


def _hash_table(table: dict) -> str:
    scenario_part = {k: v for k, v in table.items() if k not in _NON_SCENARIO_SECTIONS}
    blob = json.dumps(scenario_part, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _collision_box(t: TargetTable) -> tuple[np.ndarray, np.ndarray, float]:
    """The target's keep-out box (low and high corners, in I) and r_col, the distance from the target port
    to its farthest corner."""
    box_lo = read_only([t.collision_box_x_m[0], -t.collision_box_y_m / 2, -t.collision_box_z_m / 2])
    box_hi = read_only([t.collision_box_x_m[1], t.collision_box_y_m / 2, t.collision_box_z_m / 2])
    corners = np.array([[x, y, z] for x in (box_lo[0], box_hi[0]) for y in (box_lo[1], box_hi[1])
                        for z in (box_lo[2], box_hi[2])])
    return box_lo, box_hi, float(np.max(np.linalg.norm(corners - t.port_m, axis=1)))


def scenario_from_table(table: dict, path: str = "<memory>") -> Scenario:
    """Validate a parsed TOML table (`path` names it in errors) and build the immutable :class:`Scenario`."""
    f = read_table(ScenarioFile, table, "", str(path))
    ch, dk, nm, rw, lq = f.chaser, f.dock, f.nominal, f.reward, f.lqr
    box_lo, box_hi, r_col = _collision_box(f.target)
    return Scenario(
        name=f.name, path=str(path), hash=_hash_table(table),
        dt=f.time.dt_s, substeps=f.time.substeps,
        train_episode_s=f.time.train_episode_s, test_episode_s=f.time.test_episode_s,
        mass=ch.mass_kg, inertia=ch.inertia_kgm2, inertia_inv=read_only(np.linalg.inv(ch.inertia_kgm2)),
        force_limit=ch.force_limit_N, torque_limit=ch.torque_limit_Nm, port_body=ch.port_body_m,
        port_target=f.target.port_m, box_lo=box_lo, box_hi=box_hi, r_col=r_col,
        dock_pos_tol=dk.port_pos_tol_m, dock_vx=dk.port_vx_m_s, dock_vyz_tol=dk.port_vyz_tol_m_s,
        dock_euler_deg=dk.euler321_deg, dock_euler_tol_deg=dk.euler_tol_deg, dock_rate_tol_deg_s=dk.rate_tol_deg_s,
        nominal_r=nm.r_m, nominal_v=nm.v_m_s, nominal_euler_deg=nm.euler321_deg, nominal_omega_deg_s=nm.omega_deg_s,
        ranges={"test": f.ranges.test, "train": f.ranges.train},
        M=rw.M, Q=rw.Q, P=rw.P, c=rw.c, d=rw.d, gamma1=rw.gamma1, gamma2=rw.gamma2, d_quality=rw.d_quality,
        lqr_origin_offset=lq.origin_offset_m, lqr_q_pos=lq.q_pos, lqr_q_vel=lq.q_vel, lqr_r_acc=lq.r_acc,
        lqr_design_time_s=lq.design_time_s,
        constraints=_constraints(f.constraints),
        baseline=f.baseline, guidance=f.guidance, train=f.train, table=table,
        dispersions=f.dispersions,
    )


def _read_toml(p: Path) -> dict:
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {p}: {exc.strerror}") from exc
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file (a scenario is UTF-8 TOML)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc


def merge_tables(base: dict, override: dict) -> dict:
    """`base` with `override` laid over it: tables merge key by key, any other value replaces."""
    out = dict(base)
    for key, val in override.items():
        out[key] = merge_tables(base[key], val) if isinstance(val, dict) and isinstance(base.get(key), dict) else val
    return out


def read_scenario_table(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """The table of a scenario file. A top-level `extends = "other.toml"` (relative to the file) reads that
    file first and lays this one over it (merge_tables), so a variant states only what it changes."""
    p = Path(path)
    table = _read_toml(p)
    base = table.pop("extends", None)
    if base is None:
        return table
    if not isinstance(base, str):
        raise ConfigError(f"{p}: 'extends' must be a file name, got {base!r}")
    base_path = (p.parent / base).resolve()
    if base_path in _seen or base_path == p.resolve():
        raise ConfigError(f"{p}: 'extends' loops back to {base_path}")
    return merge_tables(read_scenario_table(base_path, _seen + (p.resolve(),)), table)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file (the paper's: DEFAULT_CONFIG, configs/apollo.toml)."""
    return scenario_from_table(read_scenario_table(path), str(path))
