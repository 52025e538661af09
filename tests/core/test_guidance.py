"""The fuel-aware guidance law: its shape checked against the physics it is built from, its runs against the
independent ODE reference, its fuel against the baseline's, and its table's bad values refused."""

import dataclasses

import numpy as np
import pytest
from reference import gates_ok, replay

from rpod.control.baseline import BaselineController
from rpod.control.guidance import GuidanceController
from rpod.dynamics.initial import initial_states
from rpod.scenario.config import ConfigError
from rpod.sim.montecarlo import simulate, summarize


def test_the_velocity_command_is_constant_along_the_straight_line_it_asks_for(sc):
    """-e_lat / (t_go + t_hold) does not change along the line it commands: the coast costs no fuel."""
    g = GuidanceController(sc)
    x = initial_states(sc, "test", 1, 5)[0]
    v = g.velocity_command(x[None])[0]
    later = x.copy()
    later[0:3] = x[0:3] + 20.0 * v       # 20 s along the command, still outside the aim distance
    s_later = (later[0:3] - sc.r_dock_com) @ sc.target_axis
    assert s_later > sc.guidance.aim_distance_m
    np.testing.assert_allclose(g.velocity_command(later[None])[0], v, rtol=0, atol=1e-12)
    # along the axis it is the closing speed, towards the target
    assert v @ -sc.target_axis == pytest.approx(sc.guidance.closing_speed_m_s)


def test_an_aligned_chaser_spends_only_the_axial_speed_change(sc):
    """On the axis at rest and at the docked attitude, the expenditure is m |v_c| along the axis (one velocity
    change; no braking), to within the velocity loop's discrete settling."""
    x = initial_states(sc, "nominal", 1, 0)
    x[:, 6:10] = sc.q_des
    x[:, 10:13] = 0.0
    res = simulate(GuidanceController(sc), x, sc, 250.0)
    assert res.docked[0]
    n = int(res.lengths[0])
    thrust = np.abs(res.actions[0, :n, 0:3]).sum() * sc.dt
    assert thrust == pytest.approx(sc.mass * sc.guidance.closing_speed_m_s, rel=0.02)


def test_guidance_docks_with_less_fuel_than_the_baseline_and_replays(sc):
    x0 = initial_states(sc, "test", 200, 3)
    res = simulate(GuidanceController(sc), x0, sc, 250.0)
    base = simulate(BaselineController(sc), x0, sc, 250.0)
    s, b = summarize(res, sc), summarize(base, sc)
    assert s["success_rate"] == 1.0 and s["collided"] == 0
    assert all(m["runs_violated"] == 0 for m in s["constraints"].values())
    assert s["thrust_Ns"]["mean"] < 0.6 * b["thrust_Ns"]["mean"]
    for i in (0, 77, 199):
        n = int(res.lengths[i])
        end = replay(sc, res.states[i], res.actions[i], n, sc.dt)
        np.testing.assert_allclose(end, res.states[i, n], atol=1e-6)
        assert gates_ok(sc, end)


def test_a_closing_speed_outside_the_docking_gate_is_refused(sc):
    fast = dataclasses.replace(sc.guidance, closing_speed_m_s=0.2)
    with pytest.raises(ConfigError, match="closing_speed_m_s"):
        GuidanceController(dataclasses.replace(sc, guidance=fast))
    with pytest.raises(ConfigError, match=r"\[guidance\]"):
        GuidanceController(dataclasses.replace(sc, guidance=None))
