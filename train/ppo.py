"""PPO for the docking policy, readable top to bottom (after CleanRL's ppo_continuous_action.py).

One update = collect a rollout from the vectorised env -> two-stream GAE -> minibatch epochs with the
clipped surrogate -> deterministic test on the 128 edge cases -> keep the best policy -> log/checkpoint.

The paper's choices, and where rpod departs from them (each a [train] key):

* Gaussian policy with a state-independent learned log-std; networks of the paper's sizes (networks.py).
* Inputs scaled by a running mean/std of visited states, frozen into the checkpoint (networks.RunningNormalizer).
* Two discount factors: r1 (shaping) with gamma1 = 0.98 and r2 (docking bonus) with gamma2 = 0.995, each
  with its own value head; the advantage is the sum of the two streams' advantages (paper eq.
  doublediscountadv). The paper uses Monte-Carlo returns; rpod uses GAE (gae_lambda) per stream.
* Learning rate and clip parameter adapted to hold a target KL (paper: KL_des = 0.001 over 128-episode
  batches; rpod adapts after every minibatch, as rsl_rl does, with kl_target = 0.01).
* Path-constraint penalties (ours) may ramp in over the first `constraint_ramp_updates` updates, or
  (`lagrangian = true`) be scaled by PPO-Lagrangian multipliers that follow the measured violation rate;
  the KL rule may act once per update with an early stop (rpod.train.constrained).
* Collisions are penalised and never end an episode; episodes end on docking or at 150 s. Time-limit
  truncation bootstraps the value of the last state (the time is not observed, so it is not a terminal).
* A deterministic test on the 128 edge cases keeps the best policy (most docks, ties to the higher mean
  score; rpod ranks fewer collisions, then fewer path-constraint violations, before the score). The paper
  tests after every update; rpod every `edge_test_every` updates and always after the last one, in a
  second process beside the training (selection.py; the results are taken in update order, so the
  selection is the same as in-process).
* Not in the paper: many parallel envs and short rollouts (num_envs x rollout_steps samples per update),
  minibatch epochs, advantage normalisation, gradient-norm clipping, value targets scaled by a running std
  of returns per stream.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import subprocess
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TypeGuard

import numpy as np
import torch

from rpod.common.fileio import write_text_atomic
from rpod.common.machine import machine_description
from rpod.control.reward import TERMS
from rpod.scenario.config import ConfigError, Scenario
from rpod.train.checkpoint import CheckpointError, atomic_save, load_file, policy_payload
from rpod.train.constrained import adapt_lr_clip, lagrange_step, penalised_constraints
from rpod.train.hyperparams import TrainConfig
from rpod.train.networks import Actor, Critic, RunningNormalizer
from rpod.train.selection import (
    BackgroundTest,
    Evaluator,
    SelectionTest,
    as_selection_test,
    build_policy,
    edge_case_evaluator,
    selection_key,
)
from rpod.train.vec_env import StepResult, TorchVecEnv

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0


class TrainingStopped(KeyboardInterrupt):
    """Training stopped by SIGINT or SIGTERM at an update boundary, its checkpoint written: the run resumes
    from there. `signum` is the signal (the CLI exits with 128 + signum)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


@contextlib.contextmanager
def _stop_requests():
    """A list that receives the number of the first SIGINT/SIGTERM while the block runs, instead of a
    KeyboardInterrupt raised wherever the signal lands (inside an import it may even be swallowed: the
    signal is then lost). The first signal puts the previous handlers back, so a second one acts at once.
    Outside the main thread (no signal handlers there) the list stays empty."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    # a signal the process was started ignoring (SIGINT under `cmd &`) stays ignored
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)
              if signal.getsignal(s) is not signal.SIG_IGN}

    def restore() -> None:
        for s, h in before.items():
            signal.signal(s, h)

    def handler(signum: int, frame: object) -> None:
        got.append(signum)
        restore()

    for s in before:
        signal.signal(s, handler)
    try:
        yield got
    finally:
        restore()


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def gae(rewards: torch.Tensor, values: torch.Tensor, last_value: torch.Tensor, dones: torch.Tensor,
        gamma: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates (T, N) for one reward stream.

    `rewards` already include gamma * V(final state) at truncated steps; `dones` marks steps after which
    the next observation belongs to a new episode (docked or truncated), cutting the recursion there.
    """
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(T)):
        live = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * live - values[t]
        next_adv = delta + gamma * lam * live * next_adv
        adv[t] = next_adv
        next_value = values[t]
    return adv


def gaussian_kl(mu_old: torch.Tensor, std_old: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(old || new) of diagonal Gaussians, summed over action dims, averaged over the batch."""
    kl = torch.log(std / std_old) + (std_old ** 2 + (mu_old - mu) ** 2) / (2.0 * std ** 2) - 0.5
    return kl.sum(-1).mean()


@dataclass
class Rollout:
    z: torch.Tensor        # (T, N, 13) normalised observations
    act: torch.Tensor      # (T, N, 6) sampled actions
    logp: torch.Tensor     # (T, N)
    mu: torch.Tensor       # (T, N, 6) policy mean at collection
    values: torch.Tensor   # (T, N, 2) value estimates (return units)
    r: torch.Tensor        # (T, N, 2) rewards per stream (+ truncation bootstrap)
    dones: torch.Tensor    # (T, N)
    last_value: torch.Tensor  # (N, 2)
    raw_obs: torch.Tensor  # (T, N, 13) for the normaliser update


@dataclass
class PendingTest:
    """A policy sent to the selection test whose result the trainer has not taken yet: a copy of what
    the policy file of that update would hold, and the test's future (None after a resume)."""
    update: int
    env_steps: int
    wall_time: float
    actor: dict
    normalizer: dict
    result: Future | None = None

    def future(self) -> Future:
        """The test's future: set when the test is sent (a resumed run sends its pending tests again)."""
        if self.result is None:
            raise RuntimeError(f"the selection test of update {self.update} was never sent")
        return self.result


class VecEnv(Protocol):
    """What the trainer needs of an environment batch (TorchVecEnv, or a toy task in the tests)."""

    n: int
    obs_dim: int
    act_dim: int
    constraint_scale: float  # factor on the path-constraint reward term (set by the trainer before a rollout)

    def reset_all(self) -> torch.Tensor: ...
    def step(self, action: torch.Tensor) -> StepResult: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, s: dict) -> None: ...


class ConstrainedVecEnv(VecEnv, Protocol):
    """An env batch that applies PPO-Lagrangian multipliers to its constraint penalties (TorchVecEnv)."""

    constraint_multipliers: dict[str, float] | None  # by constraint (set by the trainer before a rollout)

    def step(self, action: torch.Tensor, mean_action: torch.Tensor | None = None) -> StepResult: ...
    def take_violation_rates(self) -> dict[str, float]: ...


def _applies_multipliers(env: VecEnv) -> TypeGuard[ConstrainedVecEnv]:
    return hasattr(env, "constraint_multipliers")


class PPOTrainer:
    """PPO on any two-stream VecEnv. `evaluate` (the selection test: an Evaluator run inline, or a
    SelectionTest such as BackgroundTest) returns at least {"docks", "score"}; `scenario` identifies what
    the policy was trained on in the files it writes."""

    def __init__(self, env: VecEnv, cfg: TrainConfig, run_dir: str | Path, gammas: tuple[float, float],
                 seed: int = 0, evaluate: Evaluator | SelectionTest | None = None, scenario: Scenario | None = None,
                 action_limit: np.ndarray | None = None) -> None:
        self.sc, self.cfg, self.seed = scenario, cfg, seed
        self.run_dir = Path(run_dir)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.env = env
        self.obs_dim, self.act_dim = env.obs_dim, env.act_dim
        self.evaluate = evaluate
        self.action_limit = np.ones(env.act_dim) if action_limit is None else np.asarray(action_limit)
        self.actor = Actor(env.obs_dim, env.act_dim, list(cfg.policy_hidden), cfg.init_log_std)
        self.critic = Critic(env.obs_dim, list(cfg.value_hidden), heads=2)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor, eps=1e-5)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic, eps=1e-5)
        self.obs_norm = RunningNormalizer(env.obs_dim, clip=cfg.obs_clip)
        self.ret_norm = RunningNormalizer(2, clip=1e9)
        self.gammas = gammas
        self.lr, self.clip = cfg.lr_actor, cfg.clip_eps
        self.obs = self.env.reset_all()
        self.obs_norm.update(self.obs)  # start from the statistics of the initial-condition range
        self.env_steps = 0
        self.updates = 0
        self.wall_time = 0.0
        self.best = {"docks": -1, "collided": 0, "violated": 0, "score": -math.inf, "update": -1, "env_steps": 0}
        self.history: list[dict] = []
        self.target_steps: int | None = None  # the env steps this run trains to (recorded for --resume)
        self.pending: list[PendingTest] = []  # sent to the selection test, results not taken yet (in order)
        self.lagrange: dict[str, float] = {}  # PPO-Lagrangian multipliers by constraint (empty: not used)
        self.constrained_env: ConstrainedVecEnv | None = None  # self.env, when self.lagrange is used
        if cfg.lagrangian:
            names = penalised_constraints(scenario) if scenario is not None else ()
            if names and _applies_multipliers(env):
                self.constrained_env = env
            else:
                raise ConfigError("'train.lagrangian' needs a scenario whose [constraints] have a penalty_weight "
                                  "> 0 (and an env that applies multipliers)")
            self.lagrange = dict.fromkeys(names, cfg.lagrange_init)

    # ---------------------------------------------------------------- rollout
    @property
    def constraint_scale(self) -> float:
        """Ramp of the path-constraint penalties (ours): min(1, (update + 1) / constraint_ramp_updates), so an
        early policy learns to approach and dock before the constraints shape how (1: full from the start)."""
        return min(1.0, (self.updates + 1) / self.cfg.constraint_ramp_updates)

    @torch.no_grad()
    def values_of(self, z: torch.Tensor) -> torch.Tensor:
        return self.critic(z).to(torch.float64) * self.ret_norm.std

    @torch.no_grad()
    def collect(self) -> tuple[Rollout, dict]:
        T, N = self.cfg.rollout_steps, self.cfg.num_envs
        self.env.constraint_scale = self.constraint_scale
        cenv = self.constrained_env if self.lagrange else None
        if cenv is not None:
            cenv.constraint_multipliers = dict(self.lagrange)
        z_buf = torch.zeros(T, N, self.obs_dim)
        raw = torch.zeros(T, N, self.obs_dim, dtype=torch.float64)
        act = torch.zeros(T, N, self.act_dim)
        logp = torch.zeros(T, N)
        mu_buf = torch.zeros(T, N, self.act_dim)
        values = torch.zeros(T, N, 2, dtype=torch.float64)
        rew = torch.zeros(T, N, 2, dtype=torch.float64)
        dones = torch.zeros(T, N, dtype=torch.float64)
        finished: dict[str, list[torch.Tensor]] = {}
        g = torch.tensor(self.gammas, dtype=torch.float64)
        std = self.actor.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()
        for t in range(T):
            z = self.obs_norm.normalize(self.obs)
            mu = self.actor(z)
            a = mu + std * torch.randn(mu.shape, generator=self.gen)
            z_buf[t], raw[t], act[t], mu_buf[t] = z, self.obs, a, mu
            logp[t] = torch.distributions.Normal(mu, std).log_prob(a).sum(-1)
            values[t] = self.values_of(z)
            res = cenv.step(a, mu) if cenv is not None else self.env.step(a)
            rew[t, :, 0], rew[t, :, 1] = res.r1, res.r2
            if bool(res.truncated.any()):
                idx = torch.nonzero(res.truncated).squeeze(1)
                rew[t, idx] += g * self.values_of(self.obs_norm.normalize(res.final_obs[idx]))
            dones[t] = (res.terminated | res.truncated).to(torch.float64)
            for k, v in res.episodes.items():
                finished.setdefault(k, []).append(v)
            self.obs = res.obs
        last_value = self.values_of(self.obs_norm.normalize(self.obs))
        self.env_steps += T * N
        ep = {k: torch.cat(v) for k, v in finished.items()}
        return Rollout(z_buf, act, logp, mu_buf, values, rew, dones, last_value, raw), ep

    # ---------------------------------------------------------------- update
    def update(self, ro: Rollout) -> dict:
        cfg = self.cfg
        lam = cfg.gae_lambda
        adv_streams = [gae(ro.r[..., i], ro.values[..., i], ro.last_value[:, i], ro.dones, self.gammas[i], lam)
                       for i in range(2)]
        returns = torch.stack([adv_streams[i] + ro.values[..., i] for i in range(2)], -1)
        advantages = (adv_streams[0] + adv_streams[1]).reshape(-1).to(torch.float32)
        self.ret_norm.update(returns.reshape(-1, 2))
        targets = (returns.reshape(-1, 2) / self.ret_norm.std).to(torch.float32)

        z = ro.z.reshape(-1, self.obs_dim)
        act = ro.act.reshape(-1, self.act_dim)
        logp_old = ro.logp.reshape(-1)
        mu_old = ro.mu.reshape(-1, self.act_dim)
        std_old = self.actor.log_std.detach().clamp(LOG_STD_MIN, LOG_STD_MAX).exp().expand_as(mu_old)
        B = z.shape[0]
        mb = B // cfg.minibatches
        stats: dict[str, list[float]] = {"kl": [], "clipfrac": [], "pg_loss": [], "v_loss": [], "entropy": []}
        warming = self.updates < cfg.critic_warmup_updates  # after a warm start: the critic learns its values first
        actor_steps, actor_frozen = 0, warming  # kl_early_stop: the actor stops, the critic trains on
        for _ in range(cfg.epochs):
            perm = torch.randperm(B, generator=self.gen)
            for k in range(cfg.minibatches):
                i = perm[k * mb:(k + 1) * mb]
                mu = self.actor(z[i])
                std = self.actor.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp().expand_as(mu)
                dist = torch.distributions.Normal(mu, std)
                logp = dist.log_prob(act[i]).sum(-1)
                with torch.no_grad():  # adapt lr and clip to hold the KL target (paper), before stepping
                    kl = float(gaussian_kl(mu_old[i], std_old[i], mu, std))
                    actor_frozen = actor_frozen or (cfg.kl_early_stop > 0 and kl > cfg.kl_early_stop * cfg.kl_target)
                    if not cfg.kl_adapt_per_update and not actor_frozen:
                        self.lr, self.clip = adapt_lr_clip(self.lr, self.clip, kl, cfg)
                    for group in self.opt_actor.param_groups:
                        group["lr"] = self.lr
                a = advantages[i]
                a = (a - a.mean()) / (a.std() + 1e-8)
                ratio = torch.exp(logp - logp_old[i])
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - self.clip, 1 + self.clip)).mean()
                entropy = dist.entropy().sum(-1).mean()
                loss_pi = pg_loss - cfg.ent_coef * entropy
                if not actor_frozen:
                    self.opt_actor.zero_grad()
                    loss_pi.backward()
                    torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                    self.opt_actor.step()
                    actor_steps += 1

                v = self.critic(z[i])
                v_loss = 0.5 * ((v - targets[i]) ** 2).sum(-1).mean()
                self.opt_critic.zero_grad()
                (cfg.vf_coef * v_loss).backward()
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.opt_critic.step()

                stats["kl"].append(kl)
                stats["clipfrac"].append(float(((ratio - 1).abs() > self.clip).float().mean()))
                stats["pg_loss"].append(float(pg_loss.detach()))
                stats["v_loss"].append(float(v_loss.detach()))
                stats["entropy"].append(float(entropy.detach()))
        if cfg.kl_early_stop > 0:
            stats["actor_steps"] = [float(actor_steps)]  # < epochs x minibatches: stopped early
        if cfg.kl_adapt_per_update and not warming:
            stats["batch_kl"] = [self._batch_kl(z, mu_old, std_old)]
            self.lr, self.clip = adapt_lr_clip(self.lr, self.clip, stats["batch_kl"][0], cfg)
        self.obs_norm.update(ro.raw_obs)
        self.updates += 1
        return {k: float(np.mean(v)) for k, v in stats.items()}

    @torch.no_grad()
    def _batch_kl(self, z: torch.Tensor, mu_old: torch.Tensor, std_old: torch.Tensor) -> float:
        """KL(collecting policy || updated policy) over the whole batch."""
        mu = self.actor(z)
        std = self.actor.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp().expand_as(mu)
        return float(gaussian_kl(mu_old, std_old, mu, std))

    def update_multipliers(self) -> dict:
        """After a rollout: the violation rates it measured, and the multipliers it was collected with,
        for the history; then the multipliers' step (rpod.train.constrained.lagrange_step)."""
        cenv = self.constrained_env
        if not self.lagrange or cenv is None:  # (cenv is set whenever self.lagrange is)
            return {}
        rates = cenv.take_violation_rates()
        row = {**{f"lagrange_{k}": v for k, v in self.lagrange.items()},
               **{f"violation_rate_{k}": rates[k] for k in self.lagrange}}
        self.lagrange = lagrange_step(self.lagrange, rates, self.cfg)
        return row

    # ---------------------------------------------------------------- files
    def policy_payload(self, edge: dict | None = None, snapshot: PendingTest | None = None) -> dict:
        """The policy file of the current actor, or of the update `snapshot` copied (format:
        rpod.train.checkpoint.policy_payload)."""
        if snapshot is None:
            snapshot = self._snapshot()
        meta = {
            "env_steps": snapshot.env_steps,
            "updates": snapshot.update,
            "wall_time_s": snapshot.wall_time,
            "seed": self.seed,
            "train_config": self.cfg.to_dict(),
            "edge_test": edge or {},
            "git_commit": _git_commit(),
            "torch": str(torch.__version__),
            "machine": machine_description(),
        }
        return policy_payload(snapshot.actor, snapshot.normalizer, self.action_limit, self.obs_dim,
                              self.act_dim, self.cfg.policy_hidden, self.sc, meta)

    def _snapshot(self) -> PendingTest:
        actor = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
        return PendingTest(self.updates, self.env_steps, self.wall_time, actor, self.obs_norm.state_dict())

    def warm_start(self, progress: bool) -> None:
        """DAgger of the configured expert into the actor before the first PPO update (rpod.train.imitation);
        its record goes to imitation.json in the run folder."""
        from rpod.train.imitation import ImitationPlan, make_expert, warm_start

        cfg, sc = self.cfg, self.sc
        assert sc is not None
        plan = ImitationPlan(cfg.imitation_iterations, cfg.imitation_envs, cfg.imitation_steps_per_fit,
                             cfg.imitation_batch, cfg.imitation_lr, cfg.imitation_beta, cfg.imitation_range_scale,
                             cfg.imitation_final_weight, cfg.imitation_final_range_m, cfg.imitation_nav_noise)
        log = print if progress else None
        rows = warm_start(self.actor, self.obs_norm, sc, make_expert(sc, cfg.imitation_expert), plan, self.seed, log)
        write_text_atomic(self.run_dir / "imitation.json", json.dumps({"expert": cfg.imitation_expert,
                                                                       "iterations": rows}, indent=1))

    def save_checkpoint(self) -> None:
        payload = self.policy_payload()
        payload["train_state"] = {
            "critic": self.critic.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "ret_norm": self.ret_norm.state_dict(),
            "env": self.env.state_dict(),
            "obs": self.obs.clone(),
            "gen": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "lr": self.lr,
            "clip": self.clip,
            "lagrange": dict(self.lagrange),
            "best": dict(self.best),
            "history": self.history,
            "target_steps": self.target_steps,
            # policies whose selection test had not come back: a resumed run tests them again
            "pending_tests": [{"update": p.update, "env_steps": p.env_steps, "wall_time": p.wall_time,
                               "actor": p.actor, "normalizer": p.normalizer} for p in self.pending],
        }
        atomic_save(payload, self.run_dir / "checkpoint.pt")

    def load_checkpoint(self, path: str | Path) -> None:
        obj = load_file(path)
        own = self.sc.hash if self.sc is not None else "none"
        if obj["scenario"]["hash"] != own:
            raise CheckpointError(f"{path}: trained on scenario hash {obj['scenario']['hash']}, "
                                  f"this config has {own}: refusing to resume")
        if "train_state" not in obj:
            raise CheckpointError(f"{path}: a policy file, not a training checkpoint (no train_state)")
        ts = obj["train_state"]
        self.actor.load_state_dict(obj["actor"])
        self.obs_norm.load_state_dict(obj["normalizer"])
        self.critic.load_state_dict(ts["critic"])
        self.opt_actor.load_state_dict(ts["opt_actor"])
        self.opt_critic.load_state_dict(ts["opt_critic"])
        self.ret_norm.load_state_dict(ts["ret_norm"])
        self.env.load_state_dict(ts["env"])
        self.obs = ts["obs"].clone()
        self.gen.set_state(ts["gen"])
        torch.set_rng_state(ts["torch_rng"])
        self.lr, self.clip = float(ts["lr"]), float(ts["clip"])
        if self.lagrange:
            self.lagrange = {k: float(ts["lagrange"][k]) for k in self.lagrange}
        self.best = dict(ts["best"])
        self.history = list(ts["history"])
        meta = obj["meta"]
        self.env_steps, self.updates, self.wall_time = meta["env_steps"], meta["updates"], meta["wall_time_s"]
        self.seed = meta.get("seed", self.seed)  # the run's seed, recorded again in the files it writes
        self.target_steps = ts.get("target_steps")
        self.pending = [PendingTest(**p) for p in ts.get("pending_tests", [])]

    def write_history(self) -> None:
        write_text_atomic(self.run_dir / "history.json", json.dumps(self.history))

    # ---------------------------------------------------------------- selection
    def _policy_of(self, snap: PendingTest) -> tuple[Actor, RunningNormalizer]:
        """The actor and normaliser of a snapshot, as modules (the current ones are not touched)."""
        return build_policy((self.obs_dim, self.act_dim, list(self.cfg.policy_hidden)), snap.actor, snap.normalizer)

    def _take_tests(self, writer, wait: bool) -> dict:
        """Take the selection tests that have come back, in the order they were sent (so the selection is
        the same wherever and however fast the test runs): keep a better policy, fill in its history row.
        Returns the newest result taken ({} if none)."""
        newest: dict = {}
        while self.pending and (wait or self.pending[0].future().done()):
            snap = self.pending.pop(0)
            edge = snap.future().result()
            if selection_key(edge) > selection_key(self.best):
                self.best = {"docks": edge["docks"], "collided": edge.get("collided", 0),
                             "violated": edge.get("violated", 0), "score": edge["score"],
                             "update": snap.update, "env_steps": snap.env_steps}
                atomic_save(self.policy_payload(edge, snap), self.run_dir / "policy.pt")
            for row in self.history:
                if row["update"] == snap.update:
                    row.update({f"edge_{k}": v for k, v in edge.items()})
                if row["update"] >= snap.update:
                    row["best_docks"] = max(row["best_docks"], self.best["docks"])
            if writer is not None:
                for k, v in edge.items():
                    writer.add_scalar(f"train/edge_{k}", v, snap.env_steps)
            newest = edge
        return newest

    # ---------------------------------------------------------------- main loop
    def train(self, total_steps: int, progress: bool = True, tensorboard: bool = True) -> dict:
        """Train to `total_steps` env steps. SIGINT or SIGTERM stops it at the end of the update under way
        (or before the first): the checkpoint is written, the outstanding selection tests go into it, and
        TrainingStopped is raised. During the last update it stops nothing: the run finishes as usual (a
        resume would have no batch left to train, so its pending tests would never be taken)."""
        with _stop_requests() as stop:
            return self._train(total_steps, progress, tensorboard, stop)

    def _open_logs(self, total_steps: int, progress: bool, tensorboard: bool):
        """The TensorBoard writer and the progress bar of a training (each None when not asked for)."""
        writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.updates)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total_steps, initial=min(self.env_steps, total_steps), unit="step",
                       unit_scale=True, desc="ppo", dynamic_ncols=True)
        return writer, bar

    def _start_selection_tests(self):
        """The selection tester (None without one); a resumed run's pending tests are submitted again."""
        tester = as_selection_test(self.evaluate)
        if tester is None:
            self.pending.clear()  # no selection test in this run: nothing to wait for
        else:
            for p in self.pending:  # a resumed run: the tests its checkpoint had not seen come back
                p.result = tester.submit(*self._policy_of(p))
        return tester

    def _history_row(self, ep: dict, episodes_total: int, t_roll: float, st: dict, multipliers: dict) -> dict:
        """The history's row of the update just made: its statistics and the episodes that ended in its rollout."""
        cfg = self.cfg
        row = {
            "update": self.updates, "env_steps": self.env_steps, "episodes": episodes_total,
            "rollout_sps": cfg.batch_size / t_roll,
            "lr": self.lr, "clip": self.clip,
            "constraint_scale": min(1.0, self.updates / cfg.constraint_ramp_updates),  # of this rollout
            "max_action_std": float(self.actor.log_std.detach().clamp(LOG_STD_MIN, LOG_STD_MAX).exp().max()),
            **st, **multipliers,
        }
        if ep and int(ep["length"].numel()):
            present = [k for k in TERMS if k in ep]
            row["score"] = float(sum(ep[k] for k in present).mean())
            for k in present:
                row[f"score_{k}"] = float(ep[k].mean())
            row["train_dock_rate"] = float(ep["docked"].float().mean())
            row["episode_len"] = float(ep["length"].float().mean())
        row["best_docks"] = self.best["docks"]
        return row

    def _log_update(self, row: dict, writer, bar, last_edge: dict) -> None:
        """An update's row to TensorBoard (but the update number and the edge tests) and the progress bar."""
        if writer is not None:
            for k, v in row.items():
                if k != "update" and not k.startswith("edge_"):
                    writer.add_scalar(f"train/{k}", v, self.env_steps)
        if bar is not None:
            bar.update(self.cfg.batch_size)
            bar.set_postfix(edge=last_edge.get("docks", "-"), best=self.best["docks"],
                            score=f"{row.get('score', float('nan')):.0f}", kl=f"{row['kl']:.4f}",
                            dock=f"{row.get('train_dock_rate', 0):.2f}", refresh=False)

    def _train(self, total_steps: int, progress: bool, tensorboard: bool, stop: list[int]) -> dict:
        cfg = self.cfg
        self.target_steps = int(total_steps)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fresh = not (self.run_dir / "checkpoint.pt").exists()
        warm = fresh and cfg.imitation_iterations > 0 and self.sc is not None
        if fresh:
            if warm:
                self.warm_start(progress)
            self.save_checkpoint()  # at once: a run stopped before its first update can still be resumed
            self.write_history()
        writer, bar = self._open_logs(total_steps, progress, tensorboard)
        episodes_total = int(self.history[-1]["episodes"]) if self.history else 0
        tester = self._start_selection_tests()
        if warm and tester is not None:  # the warm-started policy competes in the selection as update 0
            snap = self._snapshot()
            snap.result = tester.submit(self.actor, self.obs_norm)
            self.pending.append(snap)
        last_edge: dict = {}
        stopped = False
        try:
            while not stop and self.env_steps + cfg.batch_size <= total_steps:
                t0 = time.perf_counter()
                ro, ep = self.collect()
                t_roll = time.perf_counter() - t0
                multipliers = self.update_multipliers()
                st = self.update(ro)
                last = self.env_steps + cfg.batch_size > total_steps
                episodes_total += int(ep["length"].numel()) if ep else 0
                row = self._history_row(ep, episodes_total, t_roll, st, multipliers)
                self.history.append(row)
                if tester is not None and (self.updates % cfg.edge_test_every == 0 or last):
                    snap = self._snapshot()
                    snap.result = tester.submit(self.actor, self.obs_norm)
                    self.pending.append(snap)
                # take the finished tests, oldest first; after the last update, wait for all of them
                last_edge.update(self._take_tests(writer, wait=last))
                dt_update = time.perf_counter() - t0
                self.wall_time += dt_update
                row["wall_time_s"], row["sps"] = self.wall_time, cfg.batch_size / dt_update
                self._log_update(row, writer, bar, last_edge)
                if self.updates % cfg.checkpoint_every == 0:
                    self.save_checkpoint()
                    self.write_history()
            # a signal during the last update stops nothing: the run is done, its last tests are taken
            stopped = bool(stop) and self.env_steps + cfg.batch_size <= total_steps
            if not stopped:
                self._take_tests(writer, wait=True)  # also a resumed run with nothing left to train
        finally:
            if tester is not None:
                tester.close(wait=not stopped)  # stopped: the unanswered tests stay pending, in the checkpoint
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        self.save_checkpoint()
        self.write_history()
        if stopped:
            raise TrainingStopped(stop[0])
        return {"env_steps": self.env_steps, "updates": self.updates, "wall_time_s": self.wall_time,
                "best": self.best, "run_dir": str(self.run_dir)}


def docking_trainer(scenario: Scenario, cfg: TrainConfig, run_dir: str | Path, seed: int = 0) -> PPOTrainer:
    """PPO on the vectorised docking env from the training range, with the edge-case selection test (in a
    second process when `cfg.edge_test_background`: it then costs the training loop nothing)."""
    env = TorchVecEnv(scenario, cfg.num_envs, seed=seed, range_name="train", range_scale=cfg.range_scale,
                      outer_fraction=cfg.outer_fraction)
    test = BackgroundTest(scenario, cfg.threads) if cfg.edge_test_background else edge_case_evaluator(scenario)
    return PPOTrainer(env, cfg, run_dir, (scenario.gamma1, scenario.gamma2), seed=seed,
                      evaluate=test, scenario=scenario, action_limit=scenario.action_limit)
