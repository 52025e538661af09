"""The RTA's Python reference (rpod.control.rta, the specification of the generated C): filter, switching, dead
reckoning, configuration errors. Checked against independent computations (scipy's QP solution, the
constraint margins of rpod.dynamics.constraints, hand-built sequences)."""

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import minimize

from rpod.control import rta
from rpod.control.baseline import BaselineController
from rpod.dynamics.constraints import plume_margin, speed_margin
from rpod.dynamics.plant import port_position_inertial, step
from rpod.dynamics.rotations import quat_rotate
from rpod.scenario.config import load_scenario, scenario_from_table


@pytest.fixture(scope="module")
def c(sc):
    return rta.rta_constants(sc)


@pytest.fixture(scope="module")
def backup(sc):
    return BaselineController(sc)


def _state_at_port(sc, r_p, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    """A state in the docked attitude with the chaser port at r_p (relative to the target port)."""
    q = np.asarray(sc.q_des)
    com = np.asarray(r_p) + sc.port_target - quat_rotate(q, sc.port_body)
    return np.concatenate([com, v, q, w])


def _qp_reference(c, x, f0):
    """min |F - f0|^2 over the tightened sets, by SLSQP (independent of Dykstra)."""
    _, tight, ok = rta.filter_sets(c, list(x))
    assert ok
    k = 1e-3  # solve in kN: well scaled
    cons = [{"type": "ineq", "fun": lambda g: k * tight.ball_r - np.linalg.norm(g - k * np.asarray(tight.ball_c))}]
    for a, b, _ in tight.hs:
        cons.append({"type": "ineq", "fun": lambda g, a=a, b=b: k * b - np.asarray(a) @ g})
    bounds = [(-k * m, k * m) for m in c.f_max]
    g0 = k * np.asarray(f0)
    r = minimize(lambda g: np.sum((g - g0) ** 2), np.zeros(3), jac=lambda g: 2 * (g - g0), bounds=bounds,
                 constraints=cons, method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
    assert r.success, r.message
    return r.x / k


def test_speed_filter_is_the_minimal_change(sc, c):
    # 10 m out, moving towards the target just under the speed limit, the policy pushes harder
    d = 10.0
    vlim = c.speed_v0 + c.speed_k * d
    n = np.asarray(c.n_axis)
    x = _state_at_port(sc, d * n, v=-(vlim - 0.005) * n + [0.0, 0.01, 0.0])
    f0 = np.array([700.0, 300.0, -200.0])
    fr = rta.filter_force(c, list(x), list(f0))
    assert fr.changed and fr.feasible and fr.predicted & rta.C_SPEED
    ref = _qp_reference(c, x, f0)
    assert np.linalg.norm(np.asarray(fr.force) - ref) < 1.0  # N, of a ~600 N change
    assert np.linalg.norm(np.asarray(fr.force) - f0) > 100.0
    # and the applied force keeps the barrier condition on the true plant (rpod.dynamics.plant.step)
    u = np.concatenate([fr.force, np.zeros(3)])
    h0 = float(speed_margin(x, sc))
    h1 = float(speed_margin(step(x, u, sc.dt, sc), sc))
    assert h1 >= (1 - c.speed_decay) * h0 - 1e-6
    # the policy's force would not have
    h1_pol = float(speed_margin(step(x, np.concatenate([f0, np.zeros(3)]), sc.dt, sc), sc))
    assert h1_pol < (1 - c.speed_decay) * h0


def test_plume_filter_removes_only_the_braking_excess(sc, c):
    n = np.asarray(c.n_axis)
    x = _state_at_port(sc, 2.0 * n, v=-0.05 * n)
    f0 = 300.0 * n + np.array([0.0, 20.0, -10.0])  # brakes with 300 N at 2 m
    assert float(plume_margin(x, np.concatenate([f0, np.zeros(3)]), sc)) < 0
    fr = rta.filter_force(c, list(x), list(f0))
    assert fr.feasible and fr.predicted == rta.C_PLUME
    expected = f0 - (300.0 - (c.plume_max - c.tighten_plume)) * n
    np.testing.assert_allclose(fr.force, expected, atol=1e-6)
    assert float(plume_margin(x, np.concatenate([fr.force, np.zeros(3)]), sc)) >= 0


def test_corridor_filter_steers_back_towards_the_axis(sc, c):
    n = np.asarray(c.n_axis)
    lateral = np.cross(n, [0.0, 0.0, 1.0])
    x = _state_at_port(sc, 2.5 * n + 0.45 * lateral, v=-0.05 * n + 0.02 * lateral)
    f0 = np.zeros(3)
    fr = rta.filter_force(c, list(x), list(f0))
    assert fr.changed and fr.feasible and fr.predicted & rta.C_CORRIDOR
    assert np.dot(fr.force, lateral) < -10.0  # pushes back across, towards the axis
    np.testing.assert_allclose(fr.force, _qp_reference(c, x, f0), atol=1.0)


def test_corridor_barrier_ends_where_its_look_ahead_passes_the_port(sc, c):
    """0.2 m out at 0.095 m/s the 5 s look-ahead point lies behind the port plane: no corridor half-spaces
    (the filter was infeasible there, in the last step before contact); at 1 m they are still there."""
    n = np.asarray(c.n_axis)
    lateral = np.cross(n, [0.0, 0.0, 1.0])
    for d, expect in ((0.2, 0), (1.0, 4)):
        x = _state_at_port(sc, d * n + 0.02 * lateral, v=-0.095 * n)
        _, tight, _ = rta.filter_sets(c, list(x))
        assert sum(1 for *_, bit in tight.hs if bit == rta.C_CORRIDOR) == expect, d
    x = _state_at_port(sc, 0.2 * n + 0.02 * lateral, v=-0.095 * n)
    assert rta.filter_force(c, list(x), [-53.0, 13.0, 1.0]).feasible


def test_infeasible_qp_is_never_a_pass_through(sc, c, backup):
    n = np.asarray(c.n_axis)
    x = _state_at_port(sc, 3.0 * n, v=-0.6 * n)  # 0.6 m/s at 3 m: far beyond one period of braking
    st = rta.RtaState()
    u_pol = [0.0] * 6
    out, info = rta.rta_step(c, st, x, u_pol, rta.POLICY_OK, backup)
    assert info.mode == rta.MODE_BACKUP and info.reason & rta.R_INFEASIBLE and not info.feasible
    assert out == rta.backup_command(c, list(x), backup)
    assert out != u_pol


@pytest.mark.parametrize("status, bit", [(1, rta.R_ENVELOPE), (-1, rta.R_POLICY_ERROR), (-2, rta.R_POLICY_ERROR)])
def test_policy_status_switches_to_backup(sc, c, backup, status, bit):
    x = _state_at_port(sc, 15.0 * np.asarray(c.n_axis))
    st = rta.RtaState()
    out, info = rta.rta_step(c, st, x, [0.0] * 6, status, backup)
    assert info.mode == rta.MODE_BACKUP and info.reason & bit and st.switches == 1


def test_hysteresis_doubles_with_each_switch(sc, c, backup):
    """Far out, a clean policy flies again on the H-th clean period, then the 2H-th, then the 4H-th."""
    x = _state_at_port(sc, 15.0 * np.asarray(c.n_axis))
    st = rta.RtaState()
    for k, need in enumerate((c.hysteresis_steps, 2 * c.hysteresis_steps, 4 * c.hysteresis_steps)):
        _, info = rta.rta_step(c, st, x, [0.0] * 6, -1, backup)  # a policy error
        assert info.mode == rta.MODE_BACKUP and st.switches == k + 1
        modes = []
        for _ in range(need):
            x = x.copy()
            x[0] += 1e-6  # a changing (not frozen) measurement
            _, info = rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
            modes.append(info.mode)
        assert modes[:-1] == [rta.MODE_BACKUP] * (need - 1) and modes[-1] == rta.MODE_POLICY
    assert rta.required_clean_steps(c, 100) == c.hysteresis_steps << rta.MAX_DOUBLINGS


def test_no_hand_back_near_the_target(sc, c, backup):
    x = _state_at_port(sc, 0.9 * c.handback_min_range * np.asarray(c.n_axis), v=-0.05 * np.asarray(c.n_axis))
    st = rta.RtaState()
    rta.rta_step(c, st, x, [0.0] * 6, -1, backup)
    for _i in range(3 * c.hysteresis_steps):
        x = x.copy()
        x[1] += 1e-7
        _, info = rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
        assert info.mode == rta.MODE_BACKUP and info.reason & rta.R_HYSTERESIS


def test_no_hand_back_before_the_state_is_back_in_r0(sc, c, backup):
    """At 7 m, closing at 0.15 m/s, the docking axis 20 deg off the line of sight (outside R0's 12 deg there,
    inside R: the explicit set E admits it): the policy's harmless command is accepted in POLICY mode, but
    after a switch the backup keeps control until the state itself is in R0 again."""
    from rpod.dynamics.rotations import quat_mul

    n = np.asarray(c.n_axis)
    x = _state_at_port(sc, 7.0 * n)
    q_off = np.array([math.cos(math.radians(10)), 0.0, 0.0, math.sin(math.radians(10))])
    x[6:10] = quat_mul(q_off, x[6:10])
    x[0:3] = 7.0 * n + sc.port_target - quat_rotate(x[6:10], sc.port_body)
    x[3:6] = -0.15 * n
    assert not rta.recoverable(c, list(x)) and rta.backup_recovers(c, list(x), backup)
    _, info = rta.rta_step(c, rta.RtaState(), x, [0.0] * 6, 0, backup)
    assert info.mode == rta.MODE_POLICY  # the rollout admits it
    st = rta.RtaState()
    rta.rta_step(c, st, x, [0.0] * 6, -1, backup)  # a policy error: BACKUP
    for _ in range(3 * c.hysteresis_steps):
        x = x.copy()
        x[1] += 1e-7
        _, info = rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
        assert info.mode == rta.MODE_BACKUP and info.reason == rta.R_HYSTERESIS and st.clean_steps == 0


def test_dead_reckoning_through_bad_and_frozen_measurements(sc, c, backup):
    x = _state_at_port(sc, 12.0 * np.asarray(c.n_axis), v=-0.1 * np.asarray(c.n_axis))
    st = rta.RtaState()
    out0, _ = rta.rta_step(c, st, x, [10.0, 0, 0, 0, 0, 0], 0, backup)
    bad = x.copy()
    bad[4] = np.nan
    out, info = rta.rta_step(c, st, bad, [0.0] * 6, -1, backup)
    assert info.status == rta.RTA_OK and info.mode == rta.MODE_BACKUP and info.reason == rta.R_NONFINITE
    x_pred = rta.predict(c, list(x), out0)
    np.testing.assert_allclose(st.estimate, x_pred)
    assert out == rta.backup_command(c, x_pred, backup)
    # translation of the prediction is the exact zero-order hold
    np.testing.assert_allclose(x_pred[0:6], step(x, np.asarray(out0), sc.dt, sc)[0:6], atol=1e-9)
    for _ in range(c.dead_reckoning_steps - 1):
        out, info = rta.rta_step(c, st, bad, [0.0] * 6, -1, backup)
        assert info.status == rta.RTA_OK
    out, info = rta.rta_step(c, st, bad, [0.0] * 6, -1, backup)
    assert info.status == rta.RTA_ERR_NONFINITE_INPUT and out == [0.0] * 6
    # a frozen sensor: the same measurement twice
    st = rta.RtaState()
    rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
    _, info = rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
    assert info.mode == rta.MODE_BACKUP and info.reason == rta.R_FROZEN and info.status == rta.RTA_OK


def test_corrupted_state_is_sanitised(c, backup, sc):
    x = _state_at_port(sc, 15.0 * np.asarray(c.n_axis))
    st = rta.RtaState(mode=7, clean_steps=-5, switches=-1, stale_steps=10 ** 6, have_estimate=3,
                      estimate=[float("nan")] * 13)
    _, info = rta.rta_step(c, st, x, [0.0] * 6, 0, backup)
    assert info.mode == rta.MODE_BACKUP and st.switches == 0 and st.clean_steps == 1 and st.have_estimate == 1


def test_prediction_follows_the_plant_through_the_backups_turnaround(sc, c, backup):
    """The rollout that decides R flies the backup on `predict`. Against the plant (RK4, 4 substeps) over 90 s
    of the backup's 180 deg turnaround and approach from the nominal start and 20 testing-range starts, the
    predicted attitude stays within 2 deg and the port within 15 cm (measured: 1.3 deg, 9 cm; a first-order
    step, q and w advanced with the period's initial rates, drifts by up to 83 deg and 1.4 m)."""
    from rpod.dynamics.initial import initial_states, nominal_state
    from rpod.dynamics.rotations import angle_deg, attitude_error

    starts = [nominal_state(sc), *initial_states(sc, "test", 20, 2026)]
    worst_deg = worst_port = 0.0
    for x0 in starts:
        xm = list(x0)
        xp = np.asarray(xm)[None]
        for _ in range(90):
            u = [float(v) for v in backup(np.asarray(xm)).reshape(6)]
            xm = rta.predict(c, xm, u)
            xp = step(xp, np.asarray(u)[None], sc.dt, sc)
            err = angle_deg(attitude_error(np.asarray(xm[6:10])[None], xp[0, 6:10]))[0]
            gap = np.linalg.norm(port_position_inertial(np.asarray(xm), sc) - port_position_inertial(xp[0], sc))
            worst_deg, worst_port = max(worst_deg, float(err)), max(worst_port, float(gap))
        assert angle_deg(attitude_error(xp[0, 6:10], np.asarray(x0[6:10]))) > 130.0  # it did fly the slew
    assert worst_deg < 2.0 and worst_port < 0.15, (worst_deg, worst_port)


def test_recoverable_set_examples(sc, c):
    n = np.asarray(c.n_axis)
    assert rta.recoverable(c, list(_state_at_port(sc, 2.0 * n, v=-0.05 * n)))
    # spinning near the target, outside the corridor, inside the box, too fast: not in R
    assert not rta.recoverable(c, list(_state_at_port(sc, 2.0 * n, w=(0.0, math.radians(5.0), 0.0))))
    assert not rta.recoverable(c, list(_state_at_port(sc, 2.0 * n + [0.0, 1.2, 0.0])))
    assert not rta.recoverable(c, list(_state_at_port(sc, -0.5 * n)))
    assert not rta.recoverable(c, list(_state_at_port(sc, 2.0 * n, v=-0.3 * n)))
    # the line-of-sight bound relaxes with distance: 60 deg off is fine at 17 m, not at 6 m
    x = _state_at_port(sc, 17.0 * n)
    q_off = np.array([math.cos(math.radians(30)), 0.0, 0.0, math.sin(math.radians(30))])
    from rpod.dynamics.rotations import quat_mul

    for d, ok in ((17.0, True), (6.0, False)):
        x = _state_at_port(sc, d * n)
        x[6:10] = quat_mul(q_off, x[6:10])
        x[0:3] = d * n + sc.port_target - quat_rotate(x[6:10], sc.port_body)
        assert np.linalg.norm(port_position_inertial(x, sc) - sc.port_target - d * n) < 1e-9
        assert rta.recoverable(c, list(x)) is ok


def test_rta_config_errors(sc):
    table = {k: v for k, v in sc.table.items()}
    no_rta = {k: v for k, v in table.items() if k != "rta"}
    with pytest.raises(rta.RtaConfigError, match=r"no \[rta\] table"):
        rta.rta_constants(scenario_from_table(no_rta))
    for key, val, msg in (("filter_sweeps", 0, "integer in"), ("speed_decay", 1.5, r"in \(0, 1\]"),
                          ("recover_fov_deg", 95.0, r"in \(0, 90\)"), ("typo_key", 1.0, "unknown key"),
                          ("rollout_fov_deg", 16.0, "must not exceed the field of view")):
        t = dict(table)
        t["rta"] = {**table["rta"], key: val}
        with pytest.raises(rta.RtaConfigError, match=msg):
            rta.rta_constants(scenario_from_table(t))


def test_a_band_of_e_faster_than_the_plume_limited_braking_is_refused(sc):
    """Within the plume range only max_force - tighten_plume (67 N) may brake: from the near edge d of a band
    the fastest closing speed that still meets the docking gate's 0.15 m/s is sqrt(0.15^2 + 2 (67 N / m) d)
    (0.15 m/s at 0 m, 0.1638 m/s at 1 m for the 30,322.9 kg CSM). A band allowing more admits states nothing
    recovers; the shipped bands are within it."""
    table = dict(sc.table)
    closing = list(table["rta"]["explicit_closing_max_m_s"])
    a = (80.0 - 13.0) / 30322.9
    for band, near in ((0, 0.0), (1, 1.0)):
        assert closing[band] <= math.sqrt(0.15 ** 2 + 2 * a * near)
        for value, refused in ((math.sqrt(0.15 ** 2 + 2 * a * near) + 1e-3, True), (closing[band], False)):
            t = dict(table)
            t["rta"] = {**table["rta"], "explicit_closing_max_m_s": closing[:band] + [value] + closing[band + 1:]}
            if refused:
                with pytest.raises(rta.RtaConfigError, match=f"band {band} .*cannot bring it under"):
                    rta.rta_constants(scenario_from_table(t))
            else:
                rta.rta_constants(scenario_from_table(t))


@pytest.mark.parametrize("closing, recoverable", [(0.12, True), (0.17, False)])
def test_the_rollout_ends_inside_1_m_only_at_a_closing_speed_the_braking_can_meet(sc, c, backup, closing,
                                                                                    recoverable):
    """The port 0.8 m out on the axis, docked attitude: at 0.12 m/s BACKUP mode docks on the plant; at 0.17 m/s
    the 67 N the plume limit leaves bring it to 0.159 m/s at the port plane (v^2 - 2 a d), over the gate's
    0.15: it passes without docking. The rollout must tell them apart (it once admitted every state within the
    field of view's 1 m min range, whatever its speed)."""
    from rpod.dynamics.plant import docked

    n = np.asarray(c.n_axis)
    x = _state_at_port(sc, 0.8 * n, v=-closing * n)
    assert rta.backup_recovers(c, list(x), backup) is recoverable
    fly, ok = x[None].copy(), False
    backup_mode = rta.RtaBackup(sc)
    for _ in range(40):
        fly = step(fly, backup_mode(fly), sc.dt, sc)
        ok = ok or bool(docked(fly, sc)[0])
    assert ok is recoverable


def test_codegen_rta_without_constraints_is_a_one_line_error(small_c_dir, tmp_path):
    onnx, _ = small_c_dir
    out = tmp_path / "c"
    r = subprocess.run([sys.executable, "-m", "rpod", "codegen", str(onnx), "--out", str(out), "--rta",
                        "configs/apollo-v1.toml"], capture_output=True, text=True)
    assert r.returncode != 0
    assert r.stderr.count("\n") == 1 and "rpod codegen: error:" in r.stderr and "[constraints]" in r.stderr
    assert not out.exists()


def test_shipped_scenario_has_rta():
    c = rta.rta_constants(load_scenario("configs/apollo.toml"))
    assert c.filter_sweeps >= 1 and c.hysteresis_steps >= 1


def test_the_rollout_admits_states_the_backup_recovers_on_the_plant(sc):
    """Independent of the model: BACKUP mode flown on the plant from broadly sampled states (any attitude,
    speeds up to the limit in any direction, rates up to 6 deg/s). Of the states the rollout admits, 0 of
    125 fail here (600 candidates); of those only the hand-built R0 admits, 25 of 149: the rollout is the
    sounder test, and every failure of R0 is a state the rollout refuses."""
    from rpod.faults.rta_validation import validate_sets

    r = validate_sets(sc, 600, 11)
    roll, r0_only = r["rollout"], r["r0_not_rollout"]
    assert roll["states"] >= 100 and roll["failed"] <= 0.05 * roll["states"]
    assert roll["failed"] / roll["states"] < (r0_only["failed"] / r0_only["states"]) / 3
    assert r["r0_and_rollout"]["failed"] == 0 and r0_only["failed"] == r["r0"]["failed"]
