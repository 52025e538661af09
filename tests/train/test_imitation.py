"""The warm start by imitation: DAgger copies an expert into the actor, reproducibly, and a trainer run
starts from it (and lets its policy compete in the selection)."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from rpod.common.errors import InputError
from rpod.control.baseline import BaselineController
from rpod.control.guidance import GuidanceController
from rpod.dynamics.initial import initial_states
from rpod.sim.montecarlo import visited_states
from rpod.train import imitation
from rpod.train.checkpoint import load_file
from rpod.train.imitation import ImitationPlan, warm_start
from rpod.train.networks import Actor, RunningNormalizer
from rpod.train.session import run_training

PLAN = ImitationPlan(iterations=2, envs=48, steps_per_fit=300, batch=512, lr=3e-3, beta=0.5, range_scale=1.2)


def _fresh(seed):
    torch.manual_seed(seed)
    return Actor(13, 6, [32, 32], -1.0), RunningNormalizer(13)


def _command(actor, norm, sc, x):
    flipped = x.copy()
    neg = flipped[:, 6:10] @ sc.q_ref < 0
    flipped[neg, 6:10] *= -1.0
    with torch.no_grad():
        a = actor(norm.normalize(torch.as_tensor(flipped))).numpy().astype(np.float64)
    return np.clip(a, -1.0, 1.0) * sc.action_limit


def test_dagger_copies_the_expert_and_not_another_one(sc):
    torch.set_num_threads(1)
    actor, norm = _fresh(0)
    expert = GuidanceController(sc)
    # states of neither the fit nor its rollouts: the expert's own flights from other initial states
    x = visited_states(expert, initial_states(sc, "test", 6, 9), sc)[::7]
    before = np.abs(_command(actor, norm, sc, x) - expert(x)) / sc.action_limit
    rows = warm_start(actor, norm, sc, expert, PLAN, seed=4)
    after = np.abs(_command(actor, norm, sc, x) - expert(x)) / sc.action_limit
    assert [r["iteration"] for r in rows] == [0, 1, 2] and rows[2]["samples"] > rows[0]["samples"]
    assert np.mean(after**2) < 0.5 * np.mean(before**2)
    # the copy is of this expert: the baseline commands these states differently, and the actor follows the
    # expert it was taught by more closely than the other one
    other = np.abs(_command(actor, norm, sc, x) - BaselineController(sc)(x)) / sc.action_limit
    assert np.mean(other[:, 0:3]**2) > 2.0 * np.mean(after[:, 0:3]**2)
    # the normaliser holds the expert's visited statistics with the weight of the whole data set
    assert float(norm.count) >= rows[0]["samples"] and torch.all(norm.std > 0)


def test_the_warm_start_is_reproducible_from_its_seed(sc):
    torch.set_num_threads(1)
    a1, n1 = _fresh(1)
    a2, n2 = _fresh(1)
    a3, n3 = _fresh(1)
    plan = ImitationPlan(1, 16, 20, 128, 1e-3, 0.5, 1.2)
    warm_start(a1, n1, sc, GuidanceController(sc), plan, seed=7)
    warm_start(a2, n2, sc, GuidanceController(sc), plan, seed=7)
    warm_start(a3, n3, sc, GuidanceController(sc), plan, seed=8)
    s1, s2, s3 = a1.state_dict(), a2.state_dict(), a3.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1) and torch.equal(n1.mean, n2.mean)
    assert not torch.equal(s1["mean_net.0.weight"], s3["mean_net.0.weight"])


TINY = """extends = "{config}"
[time]
train_episode_s = 16.0
test_episode_s = 20.0
[train]
num_envs = 16
rollout_steps = 8
minibatches = 2
epochs = 1
policy_hidden = [8]
value_hidden = [8]
edge_test_every = 100
edge_test_background = false
imitation_iterations = 1
imitation_envs = 16
imitation_steps_per_fit = 20
critic_warmup_updates = 2
"""


def _run(tmp_path, name, warmup, updates):
    from rpod.common.paths import DEFAULT_CONFIG

    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(TINY.format(config=DEFAULT_CONFIG).replace("critic_warmup_updates = 2",
                                                               f"critic_warmup_updates = {warmup}"))
    run_training(cfg, tmp_path / name, seed=3, total_steps=updates * 128, progress=False, tensorboard=False)
    return load_file(tmp_path / name / "checkpoint.pt")


def test_a_run_starts_from_the_warm_start_and_its_critic_learns_first(tmp_path):
    torch.set_num_threads(1)
    one = _run(tmp_path, "one", warmup=2, updates=1)
    two = _run(tmp_path, "two", warmup=2, updates=2)
    free = _run(tmp_path, "free", warmup=0, updates=2)
    record = json.loads((tmp_path / "two" / "imitation.json").read_text())
    assert record["expert"] == "guidance" and len(record["iterations"]) == 2
    # while the critic warms up the actor stays the warm start's, and its learning rate is not adapted
    assert all(torch.equal(one["actor"][k], two["actor"][k]) for k in one["actor"])
    assert two["train_state"]["lr"] == one["train_state"]["lr"]
    assert not all(torch.equal(one["train_state"]["critic"][k], two["train_state"]["critic"][k])
                   for k in one["train_state"]["critic"])
    # without the warm-up the same run moves the actor from its warm start
    assert not torch.equal(free["actor"]["mean_net.0.weight"], two["actor"]["mean_net.0.weight"])


def test_the_actor_sees_the_navigation_errors_and_the_expert_the_true_state(sc):
    """With nav_noise the rollout keeps the true states and what the actor saw: their differences have the
    [dispersions] sigmas x nav_noise (per axis; position, velocity, rates), the quaternion stays a unit one;
    without, the two are the same array. A scenario without the table is refused before any flight."""
    plan = ImitationPlan(0, 64, 1, 64, 1e-3, 0.5, 1.2, nav_noise=2.0)
    x, seen = imitation._fly(sc, GuidanceController(sc), None, 1.0, plan.envs, plan, np.random.default_rng(3))
    dp = sc.dispersions
    err = seen - x
    assert len(x) > 5000
    for cols, sigma in (((0, 1, 2), dp.nav_position_m), ((3, 4, 5), dp.nav_velocity_m_s),
                        ((10, 11, 12), np.radians(dp.nav_rate_deg_s))):
        std = err[:, list(cols)].std(0)
        assert np.all(np.abs(std / (2.0 * sigma) - 1.0) < 0.05), (cols, std, sigma)
    assert np.allclose(np.linalg.norm(seen[:, 6:10], axis=1), 1.0)
    angle = 2.0 * np.degrees(np.arccos(np.clip(np.abs(np.sum(seen[:, 6:10] * x[:, 6:10], 1)), 0, 1)))
    assert 0.5 * 2.0 * dp.nav_attitude_deg < np.median(angle) < 4.0 * 2.0 * dp.nav_attitude_deg
    quiet = ImitationPlan(0, 8, 1, 64, 1e-3, 0.5, 1.2)
    x0, seen0 = imitation._fly(sc, GuidanceController(sc), None, 1.0, quiet.envs, quiet, np.random.default_rng(3))
    assert seen0 is x0 or np.array_equal(seen0, x0)
    with pytest.raises(InputError, match=r"\[dispersions\]"):
        warm_start(*_fresh(0), replace(sc, dispersions=None), GuidanceController(sc), plan, seed=1)


def test_a_noisy_warm_start_without_the_dispersions_table_is_refused_before_anything_is_written(tmp_path):
    lines = open("configs/apollo.toml").read().split("\n")
    start = next(k for k, line in enumerate(lines) if line.startswith("[dispersions]"))
    end = next(k for k, line in enumerate(lines) if line.startswith("[train]"))
    config = tmp_path / "no_dispersions.toml"
    config.write_text("\n".join(lines[:start] + lines[end:]))
    out = tmp_path / "run"
    with pytest.raises(InputError, match=r"imitation_nav_noise = 1.0 needs the scenario's \[dispersions\]"):
        run_training(config, out, imitation_iterations=1, imitation_nav_noise=1.0, progress=False)
    assert not out.exists()
    assert "[dispersions]" in open("configs/apollo.toml").read()  # the table the shipped recipe reads
