"""Subcommands of the later stages (export, codegen, sil, pipeline, optimal, report).

Each registers its parser here and imports its stage lazily, so `rpod --help` stays fast and the core
package does not import the stages at import time.
"""

from __future__ import annotations

import argparse
from typing import Callable

from rpod.cli import DEFAULT_POLICY, CommandError


def cmd_export(args: argparse.Namespace) -> dict:
    from rpod.export.onnx_export import ExportError, export_policy
    from rpod.train.checkpoint import CheckpointError

    try:
        res = export_policy(args.policy, args.out)
    except (ExportError, CheckpointError) as exc:
        raise CommandError(str(exc)) from None
    err = max(e / t for e, t in zip(res["max_abs_err"], res["tolerance"]))
    print(f"wrote {res['onnx']} (opset {res['opset']}, ops {', '.join(res['ops'])}); ONNX Runtime == Torch on "
          f"{res['verified_states']} states, worst error {err:.2g} of tolerance")
    return res


def cmd_codegen(args: argparse.Namespace) -> dict:
    from rpod.export.codegen import CodegenError, generate

    try:
        manifest = generate(args.onnx, args.out, prefix=args.prefix, precision=args.precision)
    except CodegenError as exc:
        raise CommandError(str(exc)) from None
    print(f"wrote {args.out}: {args.prefix}.h, {args.prefix}.c ({args.precision}), Makefile, manifest.json")
    return manifest


def _reg_export(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("export", help="policy file -> verified ONNX model (scaling inside the graph)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY))
    p.add_argument("--out", required=True, help="ONNX file to write")
    common(p)
    p.set_defaults(func=cmd_export)


def _reg_codegen(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("codegen", help="ONNX MLP -> dependency-free C99 controller directory")
    p.add_argument("onnx", help="ONNX model (feed-forward MLP)")
    p.add_argument("--out", required=True, help="directory to write (replaced atomically)")
    p.add_argument("--prefix", default="rpod_policy", help="C symbol prefix (default: %(default)s)")
    p.add_argument("--precision", choices=("float", "double"), default="float")
    common(p)
    p.set_defaults(func=cmd_codegen)


REGISTER: list[Callable] = [_reg_export, _reg_codegen]


def cmd_pipeline(args: argparse.Namespace) -> dict:
    """The main job. Until the later stages land it runs the baseline Monte Carlo on the nominal and
    testing ranges and writes their tables."""
    from pathlib import Path

    from rpod.cli import cmd_mc, write_json

    out = Path(args.out) / "apollo"
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for rng, runs in (("nominal", 1), ("test", 100)):
        ns = argparse.Namespace(config=args.config, controller="baseline", policy=None, onnx=None, c_dir=None,
                                range=rng, runs=runs, seed=args.seed, max_time=250.0, save=None, quiet=args.quiet)
        results[f"baseline_{rng}"] = cmd_mc(ns)
        print()
    write_json(out / "baseline_mc.json", results)
    return results


def _reg_pipeline(sub: argparse._SubParsersAction, common: Callable) -> None:
    from rpod.config import DEFAULT_CONFIG

    p = sub.add_parser("pipeline", help="the main job on the shipped policy")
    p.add_argument("--out", default="build/", help="output root (default: %(default)s)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--seed", type=int, default=2026)
    common(p)
    p.set_defaults(func=cmd_pipeline)


REGISTER.append(_reg_pipeline)
