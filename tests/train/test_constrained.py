"""PPO-Lagrangian multipliers and the KL rule (rpod.train.constrained), against hand computations."""

import math

import pytest
import torch
from toy_env import DoubleIntegratorEnv

from rpod.dynamics.constraints import margins, reward_penalty
from rpod.dynamics.initial import sample_range
from rpod.scenario.config import ConfigError
from rpod.train.constrained import adapt_lr_clip, constraint_penalties, lagrange_step
from rpod.train.hyperparams import train_config_from_table
from rpod.train.ppo import PPOTrainer
from rpod.train.vec_env import TorchVecEnv

LAG = dict(lagrangian=True, lagrange_lr=0.1, lagrange_max=2.0, lagrange_target_rate=0.01)


def test_multiplier_rises_above_the_target_rate_and_falls_below():
    cfg = train_config_from_table({}, **LAG)
    lam = {"speed": 1.0, "corridor": 1.0, "fov": 0.05, "plume": 1.95}
    rates = {"speed": 0.015, "corridor": 0.004, "fov": 0.0, "plume": 0.5}
    out = lagrange_step(lam, rates, cfg)
    # (rate - target) / target, capped to [-1, 1], times lagrange_lr; the multiplier kept in [0, max]
    assert out["speed"] == pytest.approx(1.0 + 0.1 * 0.5)     # 50 % over the target: +0.05
    assert out["corridor"] == pytest.approx(1.0 - 0.1 * 0.6)  # 60 % under: -0.06
    assert out["fov"] == 0.0                                  # 0.05 - 0.1 stops at 0
    assert out["plume"] == 2.0                                # 1.95 + 0.1 (capped error) stops at the max
    assert lagrange_step(out, dict.fromkeys(out, 0.01), cfg) == out  # on target: unchanged


def test_kl_rule_stays_in_its_bounds_and_moves_one_factor_per_call():
    cfg = train_config_from_table({}, lr_actor=3e-4, lr_min=1e-5, lr_max=3e-3, kl_target=0.01, adapt_factor=1.5)
    g = torch.Generator().manual_seed(0)
    kls = torch.rand(2000, generator=g).pow(4) * 0.1  # mostly below 0.005, a tail far above 0.02
    lr, clip = cfg.lr_actor, cfg.clip_eps
    for kl in kls.tolist():
        new_lr, new_clip = adapt_lr_clip(lr, clip, kl, cfg)
        assert cfg.lr_min <= new_lr <= cfg.lr_max and cfg.clip_eps_min <= new_clip <= cfg.clip_eps_max
        expected = lr * 1.5 if kl < 0.005 else lr / 1.5 if kl > 0.02 else lr
        assert new_lr == pytest.approx(min(cfg.lr_max, max(cfg.lr_min, expected)))
        lr, clip = new_lr, new_clip
    # the shipped rule runs before every minibatch step, and the first step of an update sees KL 0 (the policy
    # still is the one that collected): from the floor, 8 minibatches of small KL raise the rate 1.5^8 = 26x
    lr = cfg.lr_min
    for kl in [0.0, 0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.0035]:
        lr, _ = adapt_lr_clip(lr, cfg.clip_eps, kl, cfg)
    assert lr == pytest.approx(1e-5 * 1.5 ** 8)


def test_per_update_kl_rule_changes_the_rate_by_at_most_one_factor_per_update(tmp_path):
    torch.set_num_threads(1)
    toy = dict(num_envs=64, rollout_steps=32, epochs=4, minibatches=4, policy_hidden=[32, 32],
               value_hidden=[32, 32], init_log_std=-0.7, kl_target=0.002, lr_actor=3e-3, lr_min=1e-5,
               lr_max=3e-2, kl_adapt_per_update=True, kl_early_stop=3.0)
    cfg = train_config_from_table({}, **toy)
    tr = PPOTrainer(DoubleIntegratorEnv(cfg.num_envs, 0), cfg, tmp_path, gammas=(0.95, 0.99), seed=0)
    lrs = [tr.lr]
    for _ in range(8):
        tr.train(total_steps=tr.env_steps + cfg.batch_size, progress=False, tensorboard=False)
        lrs.append(tr.lr)
        row = tr.history[-1]
        expected, _ = adapt_lr_clip(lrs[-2], 0.2, row["batch_kl"], cfg)
        assert lrs[-1] == pytest.approx(expected)  # once per update, from the batch KL
    ratios = {round(b / a, 9) for a, b in zip(lrs, lrs[1:])}
    assert ratios <= {round(1 / 1.5, 9), 1.0, 1.5}
    assert ratios != {1.0}
    # a high rate trips the early stop: fewer actor steps than epochs x minibatches in some update
    assert min(r["actor_steps"] for r in tr.history) < 16


def test_penalties_per_constraint_sum_to_the_reward_term(sc):
    import numpy as np

    x = torch.from_numpy(sample_range(sc, "train", 4000, np.random.default_rng(3), 1.0, 0.0))
    g = torch.Generator().manual_seed(1)
    # near the docked attitude, the centre of mass 0.5-6 m behind its docked place and up to 1 m off the axis:
    # ports within the corridor, fov and plume ranges, some outside the corridor and field of view
    rand = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    x[:, 6:10] = torch.tensor(sc.q_des) + 0.15 * (rand(4000, 4) - 0.5)
    x[:, 6:10] /= x[:, 6:10].norm(dim=1, keepdim=True)
    x[:, 0:3] = torch.tensor(sc.r_dock_com) + torch.stack([-0.5 - 5.5 * rand(4000), rand(4000) - 0.5,
                                                            rand(4000) - 0.5], 1)
    u = (torch.rand(4000, 6, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(sc.action_limit)
    x_next = x.clone()
    x_next[:, 0:3] += x[:, 3:6]
    parts = constraint_penalties(x, u, x_next, sc)
    total = sum(p for p, _ in parts.values())
    torch.testing.assert_close(total, reward_penalty(x, u, x_next, sc), rtol=1e-12, atol=1e-12)
    h = {**margins(x_next, u, sc), "plume": margins(x, u, sc)["plume"]}
    for name, (_, crossed) in parts.items():
        assert torch.equal(crossed, h[name] - sc.constraints.penalty[name].margin < 0), name
    counts = {k: int(c.sum()) for k, (_, c) in parts.items()}
    assert all(0 < n < 4000 for n in counts.values()), counts  # every boundary crossed somewhere, not everywhere


def test_env_scales_each_penalty_by_its_multiplier_and_counts_crossings(sc):
    env = TorchVecEnv(sc, 64, seed=1, range_name="train")
    x0 = env.x.clone()
    x0[:32, 3] = 0.6  # above the speed limit 0.2 + 0.01 d at ~20 m: a speed penalty and a crossing
    a = torch.zeros(64, 6)

    def step(multipliers):
        env.x, env.t = x0.clone(), torch.zeros(64, dtype=torch.int64)
        env.constraint_multipliers = multipliers
        return env.step(a)

    plain = step(None)
    lam = {"speed": 1.7, "corridor": 0.0, "fov": 0.0, "plume": 0.0}
    scaled = step(lam)
    torch.testing.assert_close(scaled.r1, plain.r1 + 0.7 * plain.terms["constraint"], rtol=0, atol=1e-9)
    rates = env.take_violation_rates()
    assert rates["speed"] == pytest.approx(0.5) and rates["fov"] == 0.0
    assert env.take_violation_rates() == {}  # counted afresh after each call


def test_lagrangian_run_resumes_exactly_and_records_its_multipliers(tmp_path, sc):
    torch.set_num_threads(1)
    cfg = train_config_from_table(sc.train, num_envs=32, rollout_steps=16, minibatches=2, epochs=1,
                                  policy_hidden=[16], value_hidden=[16], imitation_iterations=0,
                                  **{**LAG, "lagrange_init": 0.5})

    def trainer(run):
        return PPOTrainer(TorchVecEnv(sc, cfg.num_envs, seed=5), cfg, run, (sc.gamma1, sc.gamma2), seed=5,
                          scenario=sc, action_limit=sc.action_limit)

    batch = cfg.batch_size
    a = trainer(tmp_path / "a")
    a.train(4 * batch, progress=False, tensorboard=False)
    b = trainer(tmp_path / "b")
    b.train(2 * batch, progress=False, tensorboard=False)
    c = trainer(tmp_path / "b")
    c.load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    c.train(4 * batch, progress=False, tensorboard=False)
    assert c.lagrange == a.lagrange and set(a.lagrange) == {"speed", "corridor", "fov", "plume"}
    for k, v in a.actor.state_dict().items():
        assert torch.equal(c.actor.state_dict()[k], v), k
    # each row holds the multipliers its rollout was collected with, and the next row's follow the rule
    rows = a.history
    assert rows[0]["lagrange_speed"] == 0.5
    for r0, r1 in zip(rows, rows[1:]):
        lam = {k: r0[f"lagrange_{k}"] for k in a.lagrange}
        step = lagrange_step(lam, {k: r0[f"violation_rate_{k}"] for k in a.lagrange}, cfg)
        assert all(math.isclose(step[k], r1[f"lagrange_{k}"]) for k in a.lagrange)


@pytest.mark.parametrize("key,value", [("lagrange_target_rate", 0.0), ("lagrange_lr", -0.1),
                                       ("kl_early_stop", -1.0), ("lagrange_init", 5.0)])
def test_bad_constrained_options_are_refused(key, value):
    with pytest.raises(ConfigError, match=key):
        train_config_from_table({}, **{key: value})


def test_lagrangian_needs_penalised_constraints():
    from rpod.common.paths import REPO_ROOT
    from rpod.scenario.config import load_scenario
    from rpod.train.ppo import docking_trainer

    v1 = load_scenario(REPO_ROOT / "configs" / "apollo-v1.toml")  # the paper's reward: no [constraints]
    cfg = train_config_from_table(v1.train, num_envs=8, lagrangian=True)
    with pytest.raises(ConfigError, match="lagrangian"):
        docking_trainer(v1, cfg, "unused")
