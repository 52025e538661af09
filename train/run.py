"""`rpod train`: set up, train (or resume), write the best policy, its curves and a summary."""

from __future__ import annotations

from pathlib import Path

import torch

from rpod.config import DEFAULT_CONFIG, ConfigError, load_scenario
from rpod.train.config import train_config_from_table
from rpod.train.curves import plot_training
from rpod.train.ppo import docking_trainer


def run_training(config: str | Path, out: str | Path, resume: bool = False, total_steps: int | None = None,
                 seed: int = 0, progress: bool = True, tensorboard: bool = True, **overrides: object) -> dict:
    sc = load_scenario(config)
    cfg = train_config_from_table(sc.train, **overrides)
    torch.set_num_threads(cfg.threads)
    # saturated tanh units produce denormals that slow the update 2-3x on x86
    torch.set_flush_denormal(True)
    out = Path(out)
    ckpt = out / "checkpoint.pt"
    if ckpt.exists() and not resume:
        raise ConfigError(f"{out} already holds a training run: pass --resume to continue it, or choose a new --out")
    trainer = docking_trainer(sc, cfg, out, seed=seed)
    if resume:
        if not ckpt.exists():
            raise ConfigError(f"--resume: no checkpoint at {ckpt}")
        trainer.load_checkpoint(ckpt)
    steps = int(total_steps if total_steps is not None else cfg.total_steps)
    summary = trainer.train(steps, progress=progress, tensorboard=tensorboard)
    summary["plots"] = [str(p) for p in plot_training(trainer.history, out)]
    summary["policy"] = str(out / "policy.pt")
    summary["checkpoint"] = str(ckpt)
    return summary


def train_smoke_policy(out_dir: str | Path, seed: int = 0) -> Path:
    """A briefly trained policy of the shipped architecture (seconds; it does not dock), for tests and
    benchmarks of export, codegen and SIL that need a real policy file but not a good one."""
    from rpod.train.checkpoint import atomic_save

    sc = load_scenario(DEFAULT_CONFIG)
    cfg = train_config_from_table(sc.train, num_envs=32, rollout_steps=16, minibatches=2, epochs=2)
    trainer = docking_trainer(sc, cfg, out_dir, seed=seed)
    trainer.evaluate = None  # no edge-case test: write the policy file directly
    trainer.train(total_steps=32 * 16 * 3, progress=False, tensorboard=False)
    path = Path(out_dir) / "policy.pt"
    atomic_save(trainer.policy_payload(), path)
    return path
