"""Warm start by imitation: DAgger of an expert controller into the actor, before PPO.

PPO from a random actor on the paper's reward learns to dock, but not to dock on little fuel: the shipped
PPO policy spends 14.5 kN*s on the testing range where the paper's spends 8.3. An expert that already flies
the fuel-aware shape (rpod.control.guidance: 7.5 kN*s, no path-constraint violation) can be copied into
the same network by supervised learning, and DAgger (Ross, Gordon and Bagnell, AISTATS 2011) makes the
copy hold on the states the *copy* visits, not only on the expert's own:

1. fly the expert from the training range (widened by `imitation_range_scale`), keep every state;
2. fit the actor's mean action to the expert's saturated command (in the actor's +/-1 units) by mean
   squared error over everything kept so far;
3. fly the mixture (the expert's command with probability beta, the actor's otherwise; beta halves per
   iteration from `imitation_beta`), label its states with the expert, keep them, back to 2.

The input normaliser is frozen at the statistics of the expert's states of step 1 with a count as large as
the data, so that PPO's running update after the warm start moves it by little. Every random draw comes
from one generator seeded by the run's seed: the warm start is bit-reproducible from its command.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from rpod.common.errors import InputError
from rpod.dynamics.initial import sample_range
from rpod.dynamics.plant import docked, measured, port_state, saturate, step
from rpod.scenario.config import Scenario
from rpod.train.networks import Actor, RunningNormalizer

Expert = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ImitationPlan:
    """The warm start's sizes (the [train] imitation_* keys, rpod.train.hyperparams)."""

    iterations: int         # DAgger iterations after the expert's own rollout
    envs: int               # episodes flown per rollout
    steps_per_fit: int      # minibatch steps of the fit after each rollout
    batch: int              # minibatch size
    lr: float               # Adam's rate at the start, cosine-annealed to lr / 100 over the whole warm start
    beta: float             # the expert's share of the first mixed rollout
    range_scale: float      # the training range widened by this for the warm start's initial states
    final_weight: float = 0.0    # extra loss weight of the states whose port is within final_range_m
    final_range_m: float = 0.0
    nav_noise: float = 0.0       # the actor sees states with navigation errors of this x [dispersions]'s sigmas


def _flip_hemisphere(x: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """q -> -q where q . q_ref < 0: what the deployed policy does before its normaliser."""
    out = x.copy()
    neg = out[:, 6:10] @ q_ref < 0
    out[neg, 6:10] *= -1.0
    return out


class _Learner:
    """The actor, its frozen normaliser and its optimiser; numpy states in, SI commands out."""

    def __init__(self, actor: Actor, norm: RunningNormalizer, sc: Scenario, plan: ImitationPlan) -> None:
        self.actor, self.norm, self.sc, self.plan = actor, norm, sc, plan
        self.limit = np.asarray(sc.action_limit, dtype=np.float64)
        self.q_ref = np.asarray(sc.q_ref, dtype=np.float64)
        self.opt = torch.optim.Adam(actor.mean_net.parameters(), lr=plan.lr)
        self.total_fit_steps = plan.steps_per_fit * (plan.iterations + 1)
        self.fit_steps = 0

    def inputs(self, x: np.ndarray) -> torch.Tensor:
        return self.norm.normalize(torch.as_tensor(_flip_hemisphere(x, self.q_ref)))

    @torch.no_grad()
    def command(self, x: np.ndarray) -> np.ndarray:
        a = self.actor(self.inputs(x)).numpy().astype(np.float64)
        return np.clip(a, -1.0, 1.0) * self.limit

    def fit(self, z: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, gen: torch.Generator) -> float:
        """`steps_per_fit` minibatch steps on (z, target) with per-state loss weights; returns the mean
        squared error over all of it."""
        p = self.plan
        for _ in range(p.steps_per_fit):
            frac = self.fit_steps / self.total_fit_steps
            for group in self.opt.param_groups:
                group["lr"] = p.lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * frac)))
            i = torch.randint(0, z.shape[0], (min(p.batch, z.shape[0]),), generator=gen)
            err2 = (self.actor(z[i]) - target[i]) ** 2
            loss = (err2.mean(-1) * weight[i]).mean() if p.final_weight > 0 else err2.mean()
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            self.fit_steps += 1
        with torch.no_grad():
            return float(((self.actor(z) - target) ** 2).mean())


def require_dispersions(sc: Scenario, nav_noise: float) -> None:
    """Refuse a warm start on measured states (nav_noise > 0) for a scenario without [dispersions]."""
    if nav_noise > 0.0 and sc.dispersions is None:
        raise InputError(f"imitation_nav_noise = {nav_noise} needs the scenario's [dispersions] table (its "
                         f"navigation errors), and {sc.path} has none")


def _measure(x: np.ndarray, sc: Scenario, plan: ImitationPlan, rng: np.random.Generator) -> np.ndarray:
    """What the actor sees of true states x: x itself, or x with plan.nav_noise x the navigation errors."""
    if plan.nav_noise == 0.0:
        return x
    assert sc.dispersions is not None  # require_dispersions, in warm_start
    return measured(x, sc.dispersions, rng, plan.nav_noise)


def _fly(sc: Scenario, expert: Expert, learner: _Learner | None, beta: float, n: int,
         plan: ImitationPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Every true state (m, 13) of n episodes from the (widened) training range and what the actor saw of
    it, flown by the expert (on the true state) with probability beta per step and by the learner (on what
    it saw) otherwise (learner None: the expert alone)."""
    x = sample_range(sc, "train", n, rng, scale=plan.range_scale)
    alive = np.ones(n, dtype=bool)
    visited, seen = [], []
    for _ in range(int(round(sc.train_episode_s / sc.dt))):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        xi = x[idx]
        yi = _measure(xi, sc, plan, rng)
        visited.append(xi)
        seen.append(yi)
        u = expert(xi)
        if learner is not None:
            own = rng.random(idx.size) >= beta
            u = np.where(own[:, None], learner.command(yi), u)
        xn = step(xi, saturate(u, sc), sc.dt, sc)
        x[idx] = xn
        alive[idx[docked(xn, sc) | ~np.isfinite(xn).all(1)]] = False
    return np.concatenate(visited), np.concatenate(seen)


def _loss_weights(states: np.ndarray, sc: Scenario, plan: ImitationPlan) -> torch.Tensor:
    """1 per state, + final_weight where the port is within final_range_m of the target port: the final
    approach sets the docking errors and is a small share of the states."""
    r_p, _ = port_state(states, sc)
    near = np.linalg.norm(r_p, axis=-1) < plan.final_range_m
    return torch.as_tensor(1.0 + plan.final_weight * near, dtype=torch.float32)


def warm_start(actor: Actor, norm: RunningNormalizer, sc: Scenario, expert: Expert, plan: ImitationPlan,
               seed: int, log: Callable[[str], None] | None = None) -> list[dict]:
    """DAgger the expert into `actor` (its mean network) and set `norm`; returns one record per iteration."""
    require_dispersions(sc, plan.nav_noise)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    states, seen = _fly(sc, expert, None, 1.0, plan.envs, plan, rng)
    flipped = torch.as_tensor(_flip_hemisphere(states, np.asarray(sc.q_ref, dtype=np.float64)))
    norm.mean, norm.var = flipped.mean(0), flipped.var(0, unbiased=False) + 1e-8
    norm.count = torch.tensor(float(states.shape[0]) * (plan.iterations + 1), dtype=torch.float64)
    learner = _Learner(actor, norm, sc, plan)
    limit = learner.limit
    z_all, y_all, w_all = [], [], []
    history = []
    t0 = time.perf_counter()
    for it in range(plan.iterations + 1):
        z_all.append(learner.inputs(seen))
        y_all.append(torch.as_tensor(np.clip(expert(states) / limit, -1.0, 1.0), dtype=torch.float32))
        w_all.append(_loss_weights(states, sc, plan))
        z, y = torch.cat(z_all), torch.cat(y_all)
        mse = learner.fit(z, y, torch.cat(w_all), gen)
        row = {"iteration": it, "samples": int(z.shape[0]), "mse": mse, "wall_time_s": time.perf_counter() - t0}
        history.append(row)
        if log is not None:
            log(f"imitation {it}/{plan.iterations}: {row['samples']} states, mse {mse:.3e} "
                f"(rms {math.sqrt(mse) * 100:.2f} % of the limits), {row['wall_time_s']:.0f} s")
        if it < plan.iterations:
            states, seen = _fly(sc, expert, learner, plan.beta * 0.5 ** it, plan.envs, plan, rng)
    return history


def make_expert(sc: Scenario, name: str) -> Expert:
    """The expert controller by its [train] imitation_expert name."""
    from rpod.control.baseline import BaselineController
    from rpod.control.guidance import GuidanceController

    if name == "baseline":
        return BaselineController(sc)
    return GuidanceController(sc)
