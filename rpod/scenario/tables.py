"""The tables of a scenario file as typed records (rpod.scenario.reader reads each; field = key, same name).

Units are in the key names (SI unless they say deg or deg_s). Scenario (rpod.scenario.config) is assembled
from these; [train] is read by rpod.train.hyperparams.TrainConfig and [rta] (RtaTable) by rpod.control.rta
with the same reader, when they are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from rpod.scenario.reader import InvalidValue, key


def _low_below_high(record: object, name: str) -> None:
    low, high = getattr(record, name)
    if not low < high:
        raise InvalidValue(name, f"must be [low, high] with low < high, got {[low, high]}")


@dataclass(frozen=True, eq=False)
class TimeTable:
    dt_s: float = key(gt=0)
    substeps: int = key(gt=0)
    train_episode_s: float = key(gt=0)
    test_episode_s: float = key(gt=0)


@dataclass(frozen=True, eq=False)
class ChaserTable:
    mass_kg: float = key(gt=0)
    inertia_kgm2: np.ndarray = key(n=(3, 3))
    force_limit_N: np.ndarray = key(n=3, gt=0)
    torque_limit_Nm: np.ndarray = key(n=3, gt=0)
    port_body_m: np.ndarray = key(n=3)

    def __post_init__(self) -> None:
        inertia = self.inertia_kgm2
        if not np.allclose(inertia, inertia.T, rtol=0, atol=1e-9 * np.abs(inertia).max()):
            raise InvalidValue("inertia_kgm2", "must be symmetric")
        eig = np.linalg.eigvalsh(inertia)
        if not np.all(eig > 0):
            raise InvalidValue("inertia_kgm2", f"must be positive definite (eigenvalues {eig})")
        if not eig[0] + eig[1] >= eig[2] * (1 - 1e-12):  # a rigid body's principal moments
            raise InvalidValue("inertia_kgm2", f"violates the triangle inequality (eigenvalues {eig})")
        if not np.linalg.norm(self.port_body_m) > 0:
            raise InvalidValue("port_body_m", "must not be the centre of mass (it defines the docking axis)")


@dataclass(frozen=True, eq=False)
class TargetTable:
    port_m: np.ndarray = key(n=3)
    collision_box_y_m: float = key(gt=0)
    collision_box_z_m: float = key(gt=0)
    collision_box_x_m: tuple[float, float] = key(n=2)

    def __post_init__(self) -> None:
        _low_below_high(self, "collision_box_x_m")


@dataclass(frozen=True, eq=False)
class DockTable:
    port_pos_tol_m: float = key(gt=0)
    port_vx_m_s: tuple[float, float] = key(n=2)
    port_vyz_tol_m_s: float = key(gt=0)
    euler321_deg: np.ndarray = key(n=3)
    euler_tol_deg: float = key(gt=0)
    rate_tol_deg_s: float = key(gt=0)

    def __post_init__(self) -> None:
        _low_below_high(self, "port_vx_m_s")


@dataclass(frozen=True, eq=False)
class NominalTable:
    r_m: np.ndarray = key(n=3)
    v_m_s: np.ndarray = key(n=3)
    euler321_deg: np.ndarray = key(n=3)
    omega_deg_s: np.ndarray = key(n=3)


@dataclass(frozen=True)
class Range:
    """Half-widths of a uniform initial-condition range around the nominal state ([ranges.test|train])."""

    r_m: float = key(ge=0)
    v_m_s: float = key(ge=0)
    euler_deg: float = key(ge=0)
    omega_deg_s: float = key(ge=0)


@dataclass(frozen=True)
class RangesTable:
    test: Range
    train: Range


@dataclass(frozen=True, eq=False)
class RewardTable:
    M: np.ndarray = key(n=3, gt=0)
    Q: np.ndarray = key(n=6, gt=0)
    P: np.ndarray = key(n=6, gt=0)
    c: float = key(ge=0)
    d: float = key(ge=0)
    gamma1: float = key(gt=0, lt=1)
    gamma2: float = key(gt=0, lt=1)
    # fraction of the docking bonus scaled by the final state's quality (ours; absent: 0, the paper's bonus)
    d_quality: float = key(0.0, ge=0, le=1)


@dataclass(frozen=True, eq=False)
class LqrTable:
    origin_offset_m: np.ndarray = key(n=3)
    q_pos: np.ndarray = key(n=3, gt=0)
    q_vel: np.ndarray = key(n=3, ge=0)
    r_acc: np.ndarray = key(n=3, gt=0)
    design_time_s: float = key(gt=0)


# [constraints.*]: the geometry, then the reward penalty, whose band and margin keys carry the unit of the
# constraint's margin h (rpod.scenario.config.Penalty); penalty_max absent: no cap, margin absent: 0.

@dataclass(frozen=True)
class SpeedTable:
    v0_m_s: float = key(gt=0)
    k_1_s: float = key(gt=0)
    penalty_weight: float = key(ge=0)
    penalty_band_m_s: float = key(gt=0)
    penalty_max: float = key(math.inf, gt=0)
    penalty_margin_m_s: float = key(0.0, ge=0)


@dataclass(frozen=True)
class CorridorTable:
    range_m: float = key(gt=0)
    half_angle_deg: float = key(gt=0, lt=90)
    radius_at_port_m: float = key(gt=0)
    penalty_weight: float = key(ge=0)
    penalty_band_m: float = key(gt=0)
    penalty_max: float = key(math.inf, gt=0)
    penalty_margin_m: float = key(0.0, ge=0)


@dataclass(frozen=True)
class FovTable:
    range_m: float = key(gt=0)
    min_range_m: float = key(ge=0)
    half_angle_deg: float = key(gt=0, lt=90)
    penalty_weight: float = key(ge=0)
    penalty_band_deg: float = key(gt=0)
    penalty_max: float = key(math.inf, gt=0)
    penalty_margin_deg: float = key(0.0, ge=0)

    def __post_init__(self) -> None:
        if not self.min_range_m < self.range_m:
            raise InvalidValue("min_range_m", f"must be < range_m, got {self.min_range_m} >= {self.range_m}")


@dataclass(frozen=True)
class PlumeTable:
    range_m: float = key(gt=0)
    max_force_N: float = key(gt=0)
    penalty_weight: float = key(ge=0)
    penalty_band_N: float = key(gt=0)
    penalty_max: float = key(math.inf, gt=0)
    penalty_margin_N: float = key(0.0, ge=0)


@dataclass(frozen=True)
class ConstraintsTable:
    speed: SpeedTable
    corridor: CorridorTable
    fov: FovTable
    plume: PlumeTable


def _scale_range(record: object, name: str) -> None:
    low, high = getattr(record, name)
    if not low <= 1.0 <= high:
        raise InvalidValue(name, f"must be [low, high] with low <= 1 <= high, got {[low, high]}")


@dataclass(frozen=True)
class Dispersions:
    """[dispersions]: the fault campaign's per-run plant dispersions and navigation errors (1-sigma, per
    axis), which the certificate's navigation-error sensitivity uses too."""

    mass_scale: tuple[float, float] = key(n=2, gt=0)      # mass x U[lo, hi] per run
    inertia_scale: tuple[float, float] = key(n=2, gt=0)   # J -> D^1/2 J D^1/2, D = diag U[lo, hi] per run
    thrust_misalignment_deg: float = key(ge=0)            # the force rotated by this about a random axis per run
    nav_position_m: float = key(ge=0)
    nav_velocity_m_s: float = key(ge=0)
    nav_attitude_deg: float = key(ge=0)                   # a rotation about a random axis
    nav_rate_deg_s: float = key(ge=0)

    def __post_init__(self) -> None:
        _scale_range(self, "mass_scale")
        _scale_range(self, "inertia_scale")


@dataclass(frozen=True)
class BaselineTable:
    """[baseline] (rpod.control.baseline): without the cross-track pair the baseline flies the reward's gains."""

    att_bandwidth_rad_s: float = key(gt=0)
    att_damping: float = key(gt=0)
    max_slew_rate_deg_s: float = key(gt=0)
    port_steer_limit_m: float = key(ge=0)
    cross_track_q_pos: float | None = key(None, gt=0)
    cross_track_q_vel: float | None = key(None, ge=0)

    def __post_init__(self) -> None:
        if (self.cross_track_q_pos is None) != (self.cross_track_q_vel is None):
            given = "cross_track_q_pos" if self.cross_track_q_vel is None else "cross_track_q_vel"
            raise InvalidValue(given, "is set alone: give both cross_track_q_pos and cross_track_q_vel, or neither")


@dataclass(frozen=True)
class GuidanceTable:
    """[guidance] (rpod.control.guidance): the fuel-aware guidance law, the imitation expert."""

    closing_speed_m_s: float = key(gt=0)          # along the docking axis, inside the gate's axial window
    aim_distance_m: float = key(ge=0)             # along-axis CoM distance by which the lateral error is nulled
    hold_time_constant_s: float = key(gt=0)       # lateral decay from the aim point on
    velocity_time_constant_s: float = key(gt=0)   # the velocity loop: F = m (v_des - v) / this


class _Bounds(TypedDict):
    """The bounds of key() for one kind of key (typed, so that `key(**bounds)` checks against key's signature)."""

    ge: float
    le: float


_STEPS: _Bounds = {"ge": 1, "le": 1000}  # a bounded loop count of the RTA (the C runs it every period)


@dataclass(frozen=True)
class RtaTable:
    """[rta] (rpod.control.rta, the specification; its meaning per key is in configs/apollo.toml). The check
    against [constraints] (rollout_fov_deg within the field of view) is the RTA's."""

    hysteresis_steps: int = key(**_STEPS)
    handback_min_range_m: float = key(ge=0)
    dead_reckoning_steps: int = key(**_STEPS)
    filter_sweeps: int = key(**_STEPS)
    speed_decay: float = key(gt=0, le=1)
    corridor_decay: float = key(gt=0, le=1)
    corridor_lookahead_s: float = key(ge=0)
    corridor_activation_buffer_m: float = key(ge=0)
    plume_activation_buffer_m: float = key(ge=0)
    tighten_speed_m_s: float = key(ge=0)
    tighten_corridor_m: float = key(ge=0)
    tighten_plume_N: float = key(ge=0)
    recover_rate_deg_s: float = key(ge=0)
    recover_rate_far_deg_s: float = key(ge=0)
    recover_fov_deg: float = key(gt=0, lt=90)
    recover_fov_range_m: float = key(ge=0)
    recover_range_m: float = key(ge=0)
    recover_corridor_range_m: float = key(ge=0)
    recover_rollout_steps: int = key(**_STEPS)
    rollout_fov_deg: float = key(gt=0, lt=90)
    # the explicit recoverable set E: one entry per band of port distance (rpod.control.rta checks the bands)
    explicit_range_m: tuple[float, ...] = key()
    explicit_rate_deg_s: tuple[float, ...] = key(ge=0)
    explicit_speed_fraction: tuple[float, ...] = key(ge=0)
    explicit_cone_tan: tuple[float, ...] = key(ge=0)
    explicit_closing_min_m_s: tuple[float, ...] = key()
    explicit_closing_max_m_s: tuple[float, ...] = key()
    explicit_lateral_speed_m_s: tuple[float, ...] = key(ge=0)
    explicit_attitude_deg: tuple[float, ...] = key(ge=0, le=180)
    explicit_los_deg: tuple[float, ...] = key(ge=0, le=180)

    def __post_init__(self) -> None:
        if not self.recover_fov_range_m < self.recover_range_m:
            raise InvalidValue("recover_fov_range_m", f"must be < recover_range_m, got {self.recover_fov_range_m} "
                                                      f">= {self.recover_range_m}")


@dataclass(frozen=True, eq=False)
class ScenarioFile:
    """The whole file. [train] and [rta] are kept raw here: their consumers read them when they are used."""

    name: str
    time: TimeTable
    chaser: ChaserTable
    target: TargetTable
    dock: DockTable
    nominal: NominalTable
    ranges: RangesTable
    reward: RewardTable
    lqr: LqrTable
    constraints: ConstraintsTable | None = None   # absent: no path constraints
    dispersions: Dispersions | None = None        # absent: the fault campaign has no dispersions case
    baseline: BaselineTable | None = None
    guidance: GuidanceTable | None = None
    train: dict = key(default_factory=dict)       # rpod.train.hyperparams.TrainConfig
    rta: dict = key(default_factory=dict)         # RtaTable, read by rpod.control.rta
