"""The shipped reference policy (models/apollo/policy.pt) does what its model card says."""

import json

import numpy as np
import pytest

from reference import gates_ok, replay
from rpod.config import REPO_ROOT
from rpod.initial import initial_states
from rpod.montecarlo import simulate, summarize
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


def test_testing_range_1000_runs(ctrl, sc):
    res = simulate(ctrl, initial_states(sc, "test", 1000, 2026), sc, 250.0)
    s = summarize(res, sc)
    assert s["docked"] == 1000 and s["collided"] == 0


def test_edge_cases(ctrl, sc):
    s = summarize(simulate(ctrl, initial_states(sc, "edge", 128, 0), sc, 250.0), sc)
    assert s["docked"] == 128


def test_saved_runs_replay_in_an_independent_ode_solve(ctrl, sc):
    x0 = initial_states(sc, "test", 6, 77)
    res = simulate(ctrl, x0, sc, 250.0)
    for i in range(6):
        n = int(res.lengths[i])
        end = replay(sc, res.states[i], res.actions[i], n, sc.dt)
        np.testing.assert_allclose(end, res.states[i, n], atol=1e-6)
        assert gates_ok(sc, end) == bool(res.docked[i])
