"""PPO: it learns a small control task, resumes exactly, and its pieces match hand computations."""

import os
import signal

import numpy as np
import pytest
import torch
from toy_env import DoubleIntegratorEnv, evaluate_return

from rpod.train.hyperparams import train_config_from_table
from rpod.train.networks import RunningNormalizer
from rpod.train.ppo import PPOTrainer, TrainingStopped, gae, gaussian_kl

TOY = dict(num_envs=64, rollout_steps=32, epochs=4, minibatches=4, policy_hidden=[32, 32], value_hidden=[32, 32],
           init_log_std=-0.7, kl_target=0.02, lr_actor=1e-3, edge_test_every=1, checkpoint_every=2, obs_clip=10.0)


def toy_trainer(tmp_path, seed=0, evaluate=None):
    cfg = train_config_from_table({}, **TOY)
    env = DoubleIntegratorEnv(cfg.num_envs, seed)
    return PPOTrainer(env, cfg, tmp_path, gammas=(0.95, 0.99), seed=seed, evaluate=evaluate)


def test_ppo_learns_the_double_integrator(tmp_path):
    torch.set_num_threads(1)
    tr = toy_trainer(tmp_path / "run")
    before = evaluate_return(tr.actor, tr.obs_norm)
    tr.train(total_steps=64 * 32 * 60, progress=False, tensorboard=False)
    after = evaluate_return(tr.actor, tr.obs_norm)
    # untrained: about -60; a policy that brings the mass to rest near the origin scores well above -15
    assert before < -30
    assert after > -15, (before, after)


def _strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in ("wall_time_s", "sps", "rollout_sps")} for r in rows]


def test_resume_equals_one_run(tmp_path):
    torch.set_num_threads(1)
    ev = lambda actor, norm: {"docks": 0, "score": evaluate_return(actor, norm, n=16)}  # noqa: E731
    batch = 64 * 32
    a = toy_trainer(tmp_path / "a", seed=3, evaluate=ev)
    a.train(total_steps=5 * batch, progress=False, tensorboard=False)

    b = toy_trainer(tmp_path / "b", seed=3, evaluate=ev)
    b.train(total_steps=3 * batch, progress=False, tensorboard=False)
    c = toy_trainer(tmp_path / "c", seed=3, evaluate=ev)  # a fresh process would build it the same way
    c.load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    c.run_dir = tmp_path / "b"
    c.train(total_steps=5 * batch, progress=False, tensorboard=False)

    for k, v in a.actor.state_dict().items():
        torch.testing.assert_close(c.actor.state_dict()[k], v, rtol=0, atol=0)
    for k, v in a.critic.state_dict().items():
        torch.testing.assert_close(c.critic.state_dict()[k], v, rtol=0, atol=0)
    assert _strip_timing(c.history) == _strip_timing(a.history)
    assert (c.lr, c.clip, c.env_steps, c.updates) == (a.lr, a.clip, a.env_steps, a.updates)


def test_two_discount_returns_by_hand():
    # one env, three steps, episode ends (docked) after the third
    r1 = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    r2 = torch.tensor([[0.0], [0.0], [10.0]], dtype=torch.float64)
    zeros = torch.zeros(3, 1, dtype=torch.float64)
    dones = torch.tensor([[0.0], [0.0], [1.0]], dtype=torch.float64)
    last = torch.tensor([123.0], dtype=torch.float64)  # must be ignored: the episode ended
    a1 = gae(r1, zeros, last, dones, gamma=0.5, lam=1.0)
    a2 = gae(r2, zeros, last, dones, gamma=0.9, lam=1.0)
    torch.testing.assert_close(a1[:, 0], torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0], dtype=torch.float64))
    torch.testing.assert_close(a2[:, 0], torch.tensor([0.81 * 10, 0.9 * 10, 10.0], dtype=torch.float64))
    # the paper's advantage: sum over both streams of discounted rewards minus V (here V = 0)
    torch.testing.assert_close((a1 + a2)[0, 0], torch.tensor(2.75 + 8.1, dtype=torch.float64))


def test_gae_bootstraps_an_unfinished_rollout_and_uses_lambda():
    r = torch.tensor([[1.0], [1.0]], dtype=torch.float64)
    v = torch.tensor([[0.5], [0.25]], dtype=torch.float64)
    dones = torch.zeros(2, 1, dtype=torch.float64)
    last = torch.tensor([2.0], dtype=torch.float64)
    g, lam = 0.9, 0.8
    adv = gae(r, v, last, dones, g, lam)
    d1 = 1 + g * 2.0 - 0.25
    d0 = 1 + g * 0.25 - 0.5
    torch.testing.assert_close(adv[:, 0], torch.tensor([d0 + g * lam * d1, d1], dtype=torch.float64))


def test_gaussian_kl_against_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mu0, mu1 = torch.randn(50, 6, generator=g), torch.randn(50, 6, generator=g)
    s0, s1 = torch.rand(50, 6, generator=g) + 0.1, torch.rand(50, 6, generator=g) + 0.1
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu0, s0), torch.distributions.Normal(mu1, s1))
    torch.testing.assert_close(gaussian_kl(mu0, s0, mu1, s1), ref.sum(-1).mean())


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(0)
    norm = RunningNormalizer(3, clip=5.0, eps=0.0)
    norm.count = torch.tensor(0.0, dtype=torch.float64)
    chunks = [rng.normal(loc=[1, -2, 100], scale=[0.1, 3, 20], size=(n, 3)) for n in (1, 7, 500, 33)]
    for c in chunks:
        norm.update(torch.from_numpy(c))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(norm.mean.numpy(), allx.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), allx.var(0), rtol=1e-10)
    z = norm.normalize(torch.tensor([[1.0, -2.0, 1e6]], dtype=torch.float64)).numpy()
    assert z[0, 2] == pytest.approx(5.0)  # clipped


def test_edge_test_every_n_updates_and_after_the_last(tmp_path):
    torch.set_num_threads(1)
    calls = []

    def ev(actor, norm):
        calls.append(1)
        return {"docks": 0, "score": float(len(calls))}

    cfg = train_config_from_table({}, **{**TOY, "edge_test_every": 3})
    tr = PPOTrainer(DoubleIntegratorEnv(cfg.num_envs, 0), cfg, tmp_path, gammas=(0.95, 0.99), seed=0, evaluate=ev)
    tr.train(total_steps=7 * cfg.batch_size, progress=False, tensorboard=False)
    tested = [r["update"] for r in tr.history if "edge_docks" in r]
    assert tested == [3, 6, 7]  # every third update, and the last one although 7 % 3 != 0
    assert tr.best["update"] == 7  # the score grew with each test: the last test won


class LateTest:
    """A selection test whose answers come back late, as from a background process: an answer is ready
    at the next submit (or when waited for), computed at submit time from the policy as it was then.
    With `crash_at`, the n-th submit raises (the training process dies there)."""

    def __init__(self, crash_at=None, signal_at=None):
        self.sent, self.crash_at, self.signal_at, self.unanswered = 0, crash_at, signal_at, []

    def submit(self, actor, norm):
        from concurrent.futures import Future

        class Answer(Future):
            def result(self, timeout=None):
                if not self.done():
                    self.set_result(self.value)
                return super().result(timeout)

        self.sent += 1
        if self.sent == self.crash_at:
            raise KeyboardInterrupt
        if self.sent == self.signal_at:  # as `kill` from outside, mid-update
            os.kill(os.getpid(), signal.SIGTERM)
        for f in self.unanswered:
            if not f.done():
                f.set_result(f.value)
        f = Answer()
        f.value = {"docks": 0, "score": evaluate_return(actor, norm, n=16)}
        self.unanswered.append(f)
        return f

    def close(self, wait=True):
        pass


TOY_BATCH = 64 * 32


def _inline_toy_run(tmp_path):
    """Six updates with the selection test in the training process: the reference run."""
    inline = toy_trainer(tmp_path / "inline", seed=5,
                         evaluate=lambda actor, norm: {"docks": 0, "score": evaluate_return(actor, norm, n=16)})
    inline.train(total_steps=6 * TOY_BATCH, progress=False, tensorboard=False)
    return inline


def _resume_toy_run(tmp_path, run_dir, inline):
    """Resume the run in `run_dir` to six updates (late selection answers): it selects and logs what the
    uninterrupted reference run did."""
    resumed = toy_trainer(tmp_path / "resumed", seed=5, evaluate=LateTest())
    resumed.load_checkpoint(run_dir / "checkpoint.pt")
    resumed.run_dir = run_dir
    resumed.train(total_steps=6 * TOY_BATCH, progress=False, tensorboard=False)
    assert resumed.best == inline.best
    assert _strip_timing(resumed.history) == _strip_timing(inline.history)
    return resumed


def test_late_selection_results_select_what_an_inline_test_selects_and_resume(tmp_path):
    """Results taken in update order whenever they arrive: the same best policy and history as the test in
    the training process; a checkpoint written while a test was out re-sends it on resume."""
    torch.set_num_threads(1)
    batch = 64 * 32
    inline = _inline_toy_run(tmp_path)
    late = toy_trainer(tmp_path / "late", seed=5, evaluate=LateTest())
    late.train(total_steps=6 * batch, progress=False, tensorboard=False)
    assert late.best == inline.best and _strip_timing(late.history) == _strip_timing(inline.history)
    a = torch.load(tmp_path / "inline" / "policy.pt", weights_only=False)
    b = torch.load(tmp_path / "late" / "policy.pt", weights_only=False)
    assert b["meta"]["updates"] == a["meta"]["updates"] == inline.best["update"]
    for k, v in a["actor"].items():
        torch.testing.assert_close(b["actor"][k], v, rtol=0, atol=0)

    crashed = toy_trainer(tmp_path / "crashed", seed=5, evaluate=LateTest(crash_at=3))
    with pytest.raises(KeyboardInterrupt):
        crashed.train(total_steps=6 * batch, progress=False, tensorboard=False)
    stored = torch.load(tmp_path / "crashed" / "checkpoint.pt", weights_only=False)
    assert stored["meta"]["updates"] == 2  # checkpoint_every=2, written while the test of update 2 was out
    assert [p["update"] for p in stored["train_state"]["pending_tests"]] == [2]
    _resume_toy_run(tmp_path, tmp_path / "crashed", inline)


def test_a_signal_stops_training_at_the_update_boundary_and_the_run_resumes_exactly(tmp_path):
    """SIGTERM (or SIGINT) during update 3: the update finishes, the checkpoint is written there (not at the
    next checkpoint_every) with update 3's unanswered test in it, TrainingStopped carries the signal, the
    handlers are put back; the resumed run is the uninterrupted one."""
    torch.set_num_threads(1)
    batch = 64 * 32
    inline = _inline_toy_run(tmp_path)
    before = signal.getsignal(signal.SIGTERM)
    stopped = toy_trainer(tmp_path / "stopped", seed=5, evaluate=LateTest(signal_at=3))
    with pytest.raises(TrainingStopped) as info:
        stopped.train(total_steps=6 * batch, progress=False, tensorboard=False)
    assert info.value.signum == signal.SIGTERM and signal.getsignal(signal.SIGTERM) is before
    stored = torch.load(tmp_path / "stopped" / "checkpoint.pt", weights_only=False)
    assert stored["meta"]["updates"] == 3 and stored["meta"]["env_steps"] == 3 * batch
    assert [p["update"] for p in stored["train_state"]["pending_tests"]] == [3]
    resumed = _resume_toy_run(tmp_path, tmp_path / "stopped", inline)
    for k, v in inline.actor.state_dict().items():
        torch.testing.assert_close(resumed.actor.state_dict()[k], v, rtol=0, atol=0)


def test_a_signal_during_the_last_update_lets_the_run_finish(tmp_path):
    """A resume could not take the last update's test (no batch left to train): the run finishes instead,
    with every test taken, as the uninterrupted run."""
    torch.set_num_threads(1)
    inline = _inline_toy_run(tmp_path)
    late = toy_trainer(tmp_path / "late", seed=5, evaluate=LateTest(signal_at=6))
    late.train(total_steps=6 * TOY_BATCH, progress=False, tensorboard=False)
    assert late.best == inline.best and _strip_timing(late.history) == _strip_timing(inline.history)
    stored = torch.load(tmp_path / "late" / "checkpoint.pt", weights_only=False)
    assert stored["meta"]["updates"] == 6 and stored["train_state"]["pending_tests"] == []


def test_the_docking_trainer_draws_from_the_widened_range(tmp_path, sc):
    from rpod.train.ppo import docking_trainer

    cfg = train_config_from_table(sc.train, num_envs=2000, range_scale=1.3)
    env = docking_trainer(sc, cfg, tmp_path, seed=0).env
    h = sc.ranges["train"]
    off = np.abs(env.x[:, 0:3].numpy() - sc.nominal_r) / h.r_m
    assert off.max() > 1.2 and off.max() <= 1.3


def test_background_edge_test_equals_the_inline_one(sc):
    """The docking selection test in its worker process answers exactly what it answers in-process."""
    from rpod.common.paths import REPO_ROOT
    from rpod.train.checkpoint import build_actor, load_file, load_policy
    from rpod.train.selection import BackgroundTest, edge_case_evaluator

    path = REPO_ROOT / "models" / "apollo" / "under_trained.pt"
    actor = build_actor(load_policy(path, sc))
    norm = RunningNormalizer(13)
    norm.load_state_dict(load_file(path)["normalizer"])
    test = BackgroundTest(sc)
    try:
        first, second = test.submit(actor, norm), test.submit(actor, norm)
        got = [first.result(timeout=120), second.result(timeout=120)]
    finally:
        test.close()
    want = edge_case_evaluator(sc)(actor, norm)
    assert 0 < want["docks"] < 128 or want["collided"] > 0  # a policy the test tells apart from a perfect one
    assert got == [want, want]


def test_selection_ranks_violations_after_collisions_before_score():
    from rpod.train.selection import selection_key

    base = {"docks": 120, "collided": 0, "violated": 0, "score": -50.0}
    assert selection_key(base) > selection_key({**base, "violated": 1, "score": 1e9})
    assert selection_key({**base, "violated": 5}) > selection_key({**base, "collided": 1, "violated": 0})
    assert selection_key({**base, "docks": 121, "collided": 2, "violated": 9}) > selection_key(base)
    assert selection_key({"docks": 120, "score": -50.0}) == selection_key(base)  # absent counts as none


def test_constraint_ramp_scales_the_penalty_term_of_r1(tmp_path, sc):
    from rpod.train.vec_env import TorchVecEnv

    seen = []

    class Recording(DoubleIntegratorEnv):
        def step(self, action):
            seen.append(self.constraint_scale)
            return super().step(action)

    cfg = train_config_from_table({}, **{**TOY, "constraint_ramp_updates": 4})
    tr = PPOTrainer(Recording(cfg.num_envs, 0), cfg, tmp_path, gammas=(0.95, 0.99), seed=0)
    tr.train(total_steps=6 * cfg.batch_size, progress=False, tensorboard=False)
    per_update = [seen[i * cfg.rollout_steps] for i in range(6)]
    assert per_update == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert set(seen[: cfg.rollout_steps]) == {0.25}  # constant within a rollout
    assert [r["constraint_scale"] for r in tr.history] == per_update
    # the docking env: r1 = paper terms + scale * constraint term; the episode scores keep the full term
    env = TorchVecEnv(sc, 64, seed=1, range_name="train")
    x0 = env.x.clone()
    x0[:32, 3] = 0.6  # 0.6 m/s at ~20 m: above the speed limit 0.2 + 0.01 d, a penalty
    env.x = x0.clone()
    a = torch.zeros(64, 6)
    full = env.step(a)
    env.x, env.t = x0.clone(), torch.zeros(64, dtype=torch.int64)
    env.constraint_scale = 0.25
    part = env.step(a)
    assert bool((full.terms["constraint"][:32] < 0).all()) and bool((full.terms["constraint"][32:] == 0).all())
    torch.testing.assert_close(part.r1, full.r1 - 0.75 * full.terms["constraint"], rtol=0, atol=1e-9)
    torch.testing.assert_close(part.terms["constraint"], full.terms["constraint"], rtol=0, atol=0)


def test_training_reads_the_baseline_only_through_the_warm_starts_expert(tmp_path):
    """[rta] never changes a weight; [baseline] does only through the warm start's expert (the guidance law
    flies the baseline's attitude loop): PPO alone trains the same weights under another [baseline], a warm
    start does not (tests/train/test_shipped_policy.py compares the stored table without [rta])."""
    import tomllib

    from rpod.scenario.config import DEFAULT_CONFIG, scenario_from_table
    from rpod.train.ppo import docking_trainer

    torch.set_num_threads(1)
    table = tomllib.loads(DEFAULT_CONFIG.read_text())
    other = {**table, "baseline": {**table["baseline"], "cross_track_q_pos": 1.0e-3, "att_damping": 0.5},
             "rta": {**table["rta"], "hysteresis_steps": 99, "rollout_fov_deg": 5.0}}
    small = dict(num_envs=32, rollout_steps=16, minibatches=2, epochs=2, edge_test_every=1,
                 edge_test_background=False, imitation_envs=8, imitation_steps_per_fit=5)

    def actors(iterations):
        cfg = train_config_from_table(table["train"], imitation_iterations=iterations, **small)
        out = []
        for i, t in enumerate((table, other)):
            tr = docking_trainer(scenario_from_table(t), cfg, tmp_path / f"{iterations}-{i}", seed=4)
            tr.train(total_steps=2 * cfg.batch_size, progress=False, tensorboard=False)
            out.append(tr)
        return out

    ppo_alone = actors(0)
    for k, v in ppo_alone[0].actor.state_dict().items():
        torch.testing.assert_close(ppo_alone[1].actor.state_dict()[k], v, rtol=0, atol=0)
    assert ppo_alone[0].best == ppo_alone[1].best
    warm = actors(1)
    w0, w1 = (tr.actor.state_dict()["mean_net.0.weight"] for tr in warm)
    assert not torch.equal(w0, w1)


@pytest.mark.parametrize("key, value, problem", [("range_scale", 0.9, "at least 1"),
                                                 ("outer_fraction", 1.5, "in [0, 1]"),
                                                 ("outer_fraction", -0.1, "in [0, 1]")])
def test_training_range_options_are_checked(key, value, problem):
    from rpod.scenario.config import ConfigError

    with pytest.raises(ConfigError, match=rf"'train.{key}' must be .*{problem.replace('[', '.').replace(']', '.')}"):
        train_config_from_table({key: value})
