"""Fuel-aware guidance: coast in at a closing speed, null the lateral error once, then hold the approach axis.

An expert for imitation (rpod.train.imitation) and a classical comparison beside the baseline. The
baseline's LQR reaches the port with 16-18 kN*s of thrust on the testing range; the L1 optimum of a double
integrator that must arrive at rest across track is a velocity change at the start and one at the aim
point, with a coast between. This law flies that shape as a velocity-tracking feedback, so that it is one
smooth function of the state that a network can learn:

* along the docking axis: the closing speed v_c (inside the docking gate's axial speed window), held from
  the start: the only axial expenditure is |v_c - v_0| (no braking near the target, none of the plume);
* across the axis: v_des = -e_lat / (t_go + t_hold), t_go = max(s - s_aim, 0) / v_c the time until the
  aim distance s_aim along the axis. Along a trajectory that follows it, -e_lat / (t_go + t_hold) is
  constant (e_lat shrinks as fast as t_go): one velocity change at the start, a coast, and from the aim
  point on an exponential decay with time constant t_hold that leaves the port on the axis at rest;
* the velocity loop: a = (v_des - v) / tau_v, F = m a, saturated by the scenario's limits;
* attitude: the baseline's cascade (rpod.control.baseline), whose torque expenditure is already below the
  paper's.

Along the axis "s" is measured on the CoM relative to the docked CoM position, so the large slew at the
start (the port swings 9 m around the CoM) does not move the target.
"""

from __future__ import annotations

import numpy as np

from rpod.control.baseline import BaselineController
from rpod.dynamics.plant import saturate
from rpod.scenario.config import ConfigError, Scenario


class GuidanceController:
    """Batched numpy controller: states (N, 13) or (13,) -> [F (N), L (N*m)] in I, saturated."""

    name = "guidance"

    def __init__(self, scenario: Scenario) -> None:
        cfg = scenario.guidance
        if cfg is None:
            raise ConfigError(f"{scenario.path}: missing table [guidance] (the guidance law's closing speed, "
                              f"aim distance and time constants)")
        lo, hi = scenario.dock_vx
        if not lo < cfg.closing_speed_m_s < hi:
            raise ConfigError(f"{scenario.path}: guidance.closing_speed_m_s = {cfg.closing_speed_m_s} must lie "
                              f"inside the docking gate's axial speed window ({lo}, {hi}) m/s")
        self.sc = scenario
        self.v_c = cfg.closing_speed_m_s
        self.s_aim = cfg.aim_distance_m
        self.t_hold = cfg.hold_time_constant_s
        self.tau_v = cfg.velocity_time_constant_s
        self.axis = np.asarray(scenario.target_axis, dtype=np.float64)  # out of the target port, towards the chaser
        self.attitude = BaselineController(scenario)

    def velocity_command(self, x: np.ndarray) -> np.ndarray:
        """Desired CoM velocity (..., 3) in I (m/s)."""
        e = x[..., 0:3] - self.sc.r_dock_com
        s = e @ self.axis                                     # distance still to go along the axis (m)
        e_lat = e - s[..., None] * self.axis
        t_go = np.maximum(s - self.s_aim, 0.0) * (1.0 / self.v_c)
        return -self.v_c * self.axis - e_lat / (t_go + self.t_hold)[..., None]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        u = np.array(self.attitude(x), dtype=np.float64)
        accel = (self.velocity_command(x) - x[..., 3:6]) * (1.0 / self.tau_v)
        u[..., 0:3] = self.sc.mass * accel
        return saturate(u, self.sc)
