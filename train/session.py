"""`rpod train`: set up, train (or resume), write the best policy, its curves and a summary."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

from rpod.common.errors import InputError
from rpod.scenario.config import DEFAULT_CONFIG, ConfigError, load_scenario
from rpod.train.checkpoint import CheckpointError, load_file
from rpod.train.curves import plot_training
from rpod.train.hyperparams import train_config_from_table
from rpod.train.imitation import require_dispersions
from rpod.train.ppo import docking_trainer


def _peek_checkpoint(ckpt: Path) -> dict:
    """The seed and target of the run a checkpoint belongs to (older files recorded no target: None)."""
    obj = load_file(ckpt)
    if "train_state" not in obj:
        raise CheckpointError(f"{ckpt}: a policy file, not a training checkpoint (no train_state)")
    return {"seed": obj["meta"].get("seed"), "target_steps": obj["train_state"].get("target_steps"),
            "env_steps": int(obj["meta"]["env_steps"])}


def plan_steps(target: int, done: int, batch: int) -> int:
    """The env steps training reaches: whole batches of `batch` steps up to `target`, counted from `done`."""
    return done + (max(target - done, 0) // batch) * batch


def run_training(config: str | Path, out: str | Path, resume: bool = False, total_steps: int | None = None,
                 seed: int | None = None, progress: bool = True, tensorboard: bool = True,
                 log: Callable[[str], None] | None = None, **overrides: object) -> dict:
    """Train a new run in `out` (seed: default 0) or resume the one there (its own seed and, without
    `total_steps`, its own target). Every refusal (no run to resume, a different seed, a target below one
    batch or already reached) happens before anything is written."""
    say = log or (lambda s: None)
    sc = load_scenario(config)
    cfg = train_config_from_table(sc.train, sc.path, **overrides)
    if cfg.imitation_iterations > 0:
        require_dispersions(sc, cfg.imitation_nav_noise)  # before anything is written
    batch = cfg.batch_size
    batch_words = f"one batch is num_envs x rollout_steps = {cfg.num_envs} x {cfg.rollout_steps} = {batch:,} env steps"
    out = Path(out)
    ckpt = out / "checkpoint.pt"
    done = 0
    explicit = total_steps is not None
    if resume:
        if not ckpt.exists():
            raise ConfigError(f"--resume: no checkpoint at {ckpt}: nothing to resume "
                              f"(start the run without --resume)")
        run = _peek_checkpoint(ckpt)
        if seed is not None and run["seed"] is not None and seed != run["seed"]:
            raise ConfigError(f"--resume: the run in {out} has seed {run['seed']}, not {seed}: a resumed run "
                              f"keeps its seed (omit --seed)")
        seed = run["seed"] if run["seed"] is not None else (seed or 0)
        done = run["env_steps"]
        if total_steps is None:
            total_steps = run["target_steps"] if run["target_steps"] is not None else cfg.total_steps
    else:
        if ckpt.exists():
            raise ConfigError(f"{out} already holds a training run: pass --resume to continue it, "
                              "or choose a new --out")
        seed = 0 if seed is None else seed
    steps = int(total_steps if total_steps is not None else cfg.total_steps)
    if steps < batch:
        raise InputError(f"--total-steps {steps:,} is less than one batch: {batch_words}")
    if resume and steps < done + batch:
        what = f"--total-steps {steps:,} adds" if explicit else f"its target of {steps:,} env steps adds"
        raise InputError(f"--resume: the run in {out} is at {done:,} env steps and {what} no whole batch, "
                         f"nothing to do ({batch_words}): pass --total-steps {done + batch} or more to train on")
    reached = plan_steps(steps, done, batch)
    say(f"training to {reached:,} env steps" + (f" from {done:,}" if done else "") +
        (f" ({steps:,} rounded down to whole batches; {batch_words})" if reached != steps else "") +
        f", seed {seed}")

    with training_arithmetic(cfg.threads):
        trainer = docking_trainer(sc, cfg, out, seed=seed)
        if resume:
            trainer.load_checkpoint(ckpt)
        summary = trainer.train(steps, progress=progress, tensorboard=tensorboard)
    summary["target_steps"] = steps
    summary["seed"] = seed
    summary["batch_size"] = batch
    summary["plots"] = [str(p) for p in plot_training(trainer.history, out)]
    summary["policy"] = str(out / "policy.pt")
    summary["checkpoint"] = str(ckpt)
    return summary


@contextlib.contextmanager
def training_arithmetic(threads: int) -> Iterator[None]:
    """Torch's thread count and denormal flushing for the length of a training, both put back after it:
    flushing (the x86 FTZ/DAZ flags) is process-wide, and a caller that goes on in the same process (a
    Monte Carlo, a bit-exact comparison) must compute with IEEE denormals again. Saturated tanh units
    produce denormals that slow an update 2-3x on x86; torch's default is no flushing (it has no getter)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(previous)


def train_smoke_policy(out_dir: str | Path, seed: int = 0) -> Path:
    """A briefly trained policy of the shipped architecture (seconds; it does not dock), for tests and
    benchmarks of export, codegen and SIL that need a real policy file but not a good one."""
    from rpod.train.checkpoint import atomic_save

    sc = load_scenario(DEFAULT_CONFIG)
    cfg = train_config_from_table(sc.train, sc.path, num_envs=32, rollout_steps=16, minibatches=2, epochs=2,
                                  imitation_iterations=0)
    trainer = docking_trainer(sc, cfg, out_dir, seed=seed)
    trainer.evaluate = None  # no edge-case test: write the policy file directly
    trainer.train(total_steps=32 * 16 * 3, progress=False, tensorboard=False)
    path = Path(out_dir) / "policy.pt"
    atomic_save(trainer.policy_payload(), path)
    return path
