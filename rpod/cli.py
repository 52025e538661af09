"""The `rpod` command line. Every subcommand takes `--json PATH` for its machine-readable result.

Errors a user can fix (bad config, bad file, failed check) print one line naming the problem and exit
non-zero; nothing half-written is left behind (outputs go to a temp file, then are renamed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

from rpod.config import DEFAULT_CONFIG, REPO_ROOT, ConfigError
from rpod.fileio import write_text_atomic

DEFAULT_POLICY = REPO_ROOT / "models" / "apollo" / "policy.pt"


class CommandError(RuntimeError):
    """A failed check or unusable input: reported as `rpod: error: ...`, exit status 1 (or .status)."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


def write_json(path: str | Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------------------- controllers
def make_controller(kind: str, scenario: Any, policy: str | None = None, onnx: str | None = None,
                    c_dir: str | None = None) -> Callable:
    """The one controller interface: states (n, 13) -> [F, L] (n, 6) in N and N*m."""
    if kind == "baseline":
        from rpod.baseline import BaselineController

        return BaselineController(scenario)
    if kind == "torch":
        from rpod.train.policy import TorchPolicyController

        return TorchPolicyController(policy or DEFAULT_POLICY, scenario)
    if kind == "onnx":
        if not onnx:
            raise CommandError("--controller onnx needs --onnx FILE")
        from rpod.sil.controllers import OnnxController

        return OnnxController(onnx)
    if kind == "c":
        if not c_dir:
            raise CommandError("--controller c needs --c-dir DIR (a directory written by `rpod codegen`)")
        from rpod.sil.controllers import CController

        return CController(c_dir)
    raise CommandError(f"unknown controller '{kind}'")


# ---------------------------------------------------------------------------- subcommands
def cmd_mc(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.config import load_scenario
    from rpod.initial import initial_states
    from rpod.montecarlo import format_table, save_npz, simulate, summarize
    from rpod.paper import MONTE_CARLO

    sc = load_scenario(args.config)
    if args.runs <= 0:
        raise CommandError(f"--runs must be positive, got {args.runs}")
    if args.max_time <= 0:
        raise CommandError(f"--max-time must be positive, got {args.max_time}")
    ctrl = make_controller(args.controller, sc, args.policy, args.onnx, args.c_dir)
    x0 = initial_states(sc, args.range, args.runs, args.seed)
    res = simulate(ctrl, x0, sc, args.max_time, progress=not args.quiet and sys.stderr.isatty(),
                   desc=f"mc {args.controller} {args.range}")
    summary = summarize(res, sc)
    summary.update({"controller": args.controller, "range": args.range, "seed": args.seed,
                    "max_time_s": args.max_time, "scenario": sc.name, "scenario_hash": sc.hash})
    if args.save:
        save_npz(args.save, res, x0=x0, seed=np.int64(args.seed))
    print(format_table(summary, MONTE_CARLO if args.range == "test" else None,
                       title=f"Monte Carlo: {args.controller} controller, {args.range} range, "
                             f"{args.runs} runs, seed {args.seed}"))
    return summary


def cmd_train(args: argparse.Namespace) -> dict:
    from rpod.train.run import run_training

    s = run_training(args.config, args.out, resume=args.resume, total_steps=args.total_steps, seed=args.seed,
                     progress=not args.quiet)
    b = s["best"]
    print(f"trained {s['env_steps']:,} env steps in {s['wall_time_s']:.0f} s; best policy: "
          f"{b['docks']}/128 edge-case docks at update {b['update']} -> {s['policy']}")
    return s


def cmd_ship(args: argparse.Namespace) -> dict:
    from rpod.train.model_card import ship_summary, write_model_card

    info = write_model_card(args.run, args.out, config=args.config_used,
                            progress=not args.quiet and sys.stderr.isatty())
    print(ship_summary(info))
    return info


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="PATH", help="write the machine-readable result here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="rpod",
        description="Learned 6-DOF docking controllers: train (PPO), export (ONNX), codegen (C99), "
                    "SIL-verify and benchmark.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("train", help="train a docking policy with PPO")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario + [train] TOML (default: %(default)s)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, TensorBoard, curves)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--total-steps", type=int, help="env steps to train to (default: [train] total_steps)")
    p.add_argument("--seed", type=int, default=0)
    _add_common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("ship", help="copy a run's best policy to models/ with curves and a model card")
    p.add_argument("run", help="training run folder (holds policy.pt, history.json)")
    p.add_argument("--out", default=str(REPO_ROOT / "models" / "apollo"))
    p.add_argument("--config-used", default="configs/apollo.toml", help="config named in the card's command")
    _add_common(p)
    p.set_defaults(func=cmd_ship)

    p = sub.add_parser("mc", help="closed-loop Monte Carlo of a controller")
    p.add_argument("--controller", choices=("baseline", "torch", "onnx", "c"), default="baseline")
    p.add_argument("--policy", help=f"policy file for --controller torch (default: {DEFAULT_POLICY.relative_to(REPO_ROOT)})")
    p.add_argument("--onnx", help="ONNX file for --controller onnx")
    p.add_argument("--c-dir", help="generated C directory for --controller c")
    p.add_argument("--range", choices=("nominal", "test", "train", "edge"), default="test")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-time", type=float, default=250.0, help="seconds per run (default: %(default)s)")
    p.add_argument("--save", metavar="RUNS.npz", help="save states, actions, lengths and verdicts")
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    _add_common(p)
    p.set_defaults(func=cmd_mc)

    for register in _EXTRA_COMMANDS:
        register(sub, _add_common)
    return ap


# Later stages add their subcommands here (export, codegen, sil, optimal, report, pipeline).
_EXTRA_COMMANDS: list[Callable] = []


def _register_stage_commands() -> None:
    from rpod import commands

    for register in commands.REGISTER:  # idempotent: main() may run more than once in a process
        if register not in _EXTRA_COMMANDS:
            _EXTRA_COMMANDS.append(register)


def main(argv: list[str] | None = None) -> int:
    _register_stage_commands()
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        result = args.func(args)
    except (CommandError, ConfigError, FileNotFoundError, ValueError) as exc:
        status = getattr(exc, "status", 1)
        msg = str(exc) if not isinstance(exc, FileNotFoundError) else f"{exc.filename}: no such file"
        print(f"rpod {args.command}: error: {msg}", file=sys.stderr)
        return status
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"rpod {args.command}: interrupted", file=sys.stderr)
        return 130
    if args.json:
        write_json(args.json, result)
    if isinstance(result, dict) and result.get("pass") is False:
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    # `python -m rpod.cli`: run the imported module's main so that its error classes are the ones the
    # stage modules raise (this file executing as __main__ is a second copy of the module)
    from rpod.cli import main as _main

    sys.exit(_main())
