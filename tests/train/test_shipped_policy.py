"""The shipped reference policy (models/apollo/policy.pt) does what its model card says."""

import json
import tomllib

import numpy as np
import pytest
import torch
from reference import gates_ok, gates_ok_many, ode_step, replay
from scipy.spatial.transform import Rotation

from rpod.common.paths import REPO_ROOT
from rpod.dynamics.constraints import NAMES
from rpod.dynamics.initial import initial_states
from rpod.scenario.config import DEFAULT_CONFIG
from rpod.sim.montecarlo import simulate, summarize
from rpod.train.checkpoint import load_policy
from rpod.train.policy import TorchPolicyController

POLICY = REPO_ROOT / "models" / "apollo" / "policy.pt"


@pytest.fixture(scope="module")
def ctrl(sc):
    return TorchPolicyController(POLICY, sc)


def test_policy_file_matches_scenario_and_card(sc):
    b = load_policy(POLICY, sc)
    assert b.policy_hidden == [130, 88, 60]
    card = json.loads((POLICY.parent / "results.json").read_text())
    assert card["sha256"] == b.sha256  # the card describes this very file
    assert (POLICY.parent / "MODEL_CARD.md").exists()


def test_policy_was_trained_by_the_cards_command(sc):
    """configs/apollo.toml (scenario, [constraints], [guidance], [baseline] and [train]) is the table stored
    in the policy file, so the card's `rpod train --config configs/apollo.toml ...` is the command that
    trained it. [rta] and [dispersions] are left out: training never reads them (the run-time assurance and
    the fault campaign's dispersions may change under a shipped policy); [baseline] is read, by the warm
    start's expert (its attitude loop)."""
    stored = torch.load(POLICY, weights_only=False)
    unread = ("rta", "dispersions")
    now = {k: v for k, v in tomllib.loads(DEFAULT_CONFIG.read_text()).items() if k not in unread}
    assert now == {k: v for k, v in stored["scenario"]["table"].items() if k not in unread}
    assert stored["scenario"]["hash"] == sc.hash
    card = json.loads((POLICY.parent / "results.json").read_text())
    assert card["command"].startswith("rpod train --config configs/apollo.toml ")
    assert card["train_config"] == stored["meta"]["train_config"]


@pytest.fixture(scope="module")
def test_range(ctrl, sc):
    return simulate(ctrl, initial_states(sc, "test", 1000, 2026), sc, 250.0)


def test_testing_range_1000_runs_dock_and_keep_every_constraint(test_range, sc):
    """1000/1000 docked on the testing range (seed 2026), no collision, no path-constraint violation."""
    s = summarize(test_range, sc)
    assert s["docked"] == 1000 and s["collided"] == 0
    assert {k: v["runs_violated"] for k, v in s["constraints"].items()} == dict.fromkeys(NAMES, 0)
    assert s["constraint_violations"] == 0


def test_edge_cases_dock_and_keep_every_constraint(ctrl, sc):
    s = summarize(simulate(ctrl, initial_states(sc, "edge", 128, 0), sc, 250.0), sc)
    assert s["docked"] == 128 and s["collided"] == 0 and s["constraint_violations"] == 0


# The wider training range (1000 runs, seed 2026): the goal is >= 995 docked with no collision, judged by the
# reference below, not read from the model card the same code wrote.
TRAIN_RANGE_DOCKED_GOAL = 995


def test_testing_range_beats_the_papers_table_on_every_row(test_range, sc):
    """The paper's Monte Carlo table (its mean row), each quantity computed here from the flown states and
    commands: expenditures as sum |u| dt per axis, the final errors at the docking step."""
    from rpod.scenario.paper import MONTE_CARLO as PAPER

    n = np.arange(1000)
    k = test_range.lengths
    u = np.nan_to_num(test_range.actions)
    assert np.abs(u[..., 0:3]).sum((1, 2)).mean() * sc.dt <= PAPER["thrust_Ns"]["mean"]
    assert np.abs(u[..., 3:6]).sum((1, 2)).mean() * sc.dt <= PAPER["torque_Nms"]["mean"]
    assert k.mean() * sc.dt <= PAPER["time_s"]["mean"]
    last = test_range.states[n, k]
    rot = Rotation.from_quat(last[:, 6:10], scalar_first=True)
    port = last[:, 0:3] + rot.apply(np.array(sc.port_body)) - np.array(sc.port_target)
    port_v = last[:, 3:6] + rot.apply(np.cross(last[:, 10:13], np.array(sc.port_body)))
    assert np.all(np.abs(port[:, 1:3]).mean(0) <= PAPER["cross_track_pos_err_m"]["mean"])
    assert np.all(np.abs(port_v[:, 1:3]).mean(0) <= PAPER["cross_track_vel_err_m_s"]["mean"])
    assert np.all(np.rad2deg(np.abs(last[:, 10:13])).mean(0) <= PAPER["final_rate_err_deg_s"]["mean"])
    att = np.rad2deg((rot * Rotation.from_quat(sc.q_des, scalar_first=True).inv()).magnitude()).mean()
    assert att <= PAPER["final_att_err_deg"]["mean"]


@pytest.fixture(scope="module")
def train_range(ctrl, sc):
    return simulate(ctrl, initial_states(sc, "train", 1000, 2026), sc, 250.0)


def _reference_outcomes(res, sc) -> tuple[np.ndarray, np.ndarray]:
    """Docked / collided per run judged by the test's reference (scipy rotations and Euler angles, the
    scenario's numbers), not by rpod's docked() and collided(): docked if the state the run ended on passes the
    gates and no earlier one does; collided if the port point is strictly inside the box at some step."""
    n = len(res.lengths)
    docked = np.zeros(n, bool)
    collided = np.zeros(n, bool)
    lo, hi = np.asarray(sc.box_lo), np.asarray(sc.box_hi)
    for i in range(n):
        k = int(res.lengths[i])
        xs = res.states[i, 1:k + 1]
        port = xs[:, 0:3] + Rotation.from_quat(xs[:, 6:10], scalar_first=True).apply(np.array(sc.port_body))
        collided[i] = bool(np.any(np.all((port > lo) & (port < hi), axis=1)))
        ok = gates_ok_many(sc, xs)
        docked[i] = bool(ok[-1] and not ok[:-1].any())
    return docked, collided


def test_training_range_docks_as_the_reference_judges(train_range, sc):
    """rpod's own verdicts agree with the reference's run by run, and the count is at least the measured one."""
    docked, collided = _reference_outcomes(train_range, sc)
    last = train_range.states[np.arange(1000), train_range.lengths]
    assert np.array_equal(gates_ok_many(sc, last), [gates_ok(sc, x) for x in last])   # the two forms agree
    assert np.array_equal(docked, train_range.docked) and np.array_equal(collided, train_range.collided)
    assert docked.sum() >= TRAIN_RANGE_DOCKED_GOAL and not collided.any(), \
        f"docked {docked.sum()}/1000, collisions {collided.sum()}"
    # the runs that did not dock do not dock in the independent ODE solve either (the plant does not hide one)
    for i in np.flatnonzero(~docked)[:4]:
        n = int(train_range.lengths[i])
        x = train_range.states[i, 0].copy()
        assert not any(gates_ok(sc, x := ode_step(sc, x, train_range.actions[i, t], sc.dt)) for t in range(n)), i


def test_saved_runs_replay_in_an_independent_ode_solve(ctrl, sc):
    x0 = initial_states(sc, "test", 6, 77)
    res = simulate(ctrl, x0, sc, 250.0)
    for i in range(6):
        n = int(res.lengths[i])
        end = replay(sc, res.states[i], res.actions[i], n, sc.dt)
        np.testing.assert_allclose(end, res.states[i, n], atol=1e-6)
        assert gates_ok(sc, end) == bool(res.docked[i])
