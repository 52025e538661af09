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


def _sil_errors():
    """Exception types of the SIL stage that mean "unusable input" (reported as one line, exit 1)."""
    from rpod.export.onnx_export import ExportError
    from rpod.sil.cbuild import CBuildError
    from rpod.train.checkpoint import CheckpointError

    return (CBuildError, ExportError, CheckpointError)


def _print_sil(result: dict, command: str) -> None:
    import sys

    from rpod.sil.run import summary_lines

    print("\n".join(summary_lines(result)))
    if not result["pass"]:
        print(f"rpod {command}: failed checks: {'; '.join(result['failed'])}", file=sys.stderr)


def cmd_sil(args: argparse.Namespace) -> dict:
    from rpod.sil.run import run_sil

    try:
        res = run_sil(args.policy, args.c_dir, onnx=args.onnx, runs=args.runs, samples=args.samples, seed=args.seed,
                      out_dir=args.out, latency_calls=args.latency_calls,
                      log=None if args.quiet else (lambda s: print(s, flush=True)))
    except _sil_errors() as exc:
        raise CommandError(str(exc)) from None
    _print_sil(res, "sil")
    if args.out:
        print(f"report: {args.out}/report.md")
    return res


def _reg_sil(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("sil", help="software in the loop: generated C vs Torch vs ONNX Runtime, closed loop, latency")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (the Torch reference)")
    p.add_argument("--c-dir", required=True, help="generated C directory (`rpod codegen` output)")
    p.add_argument("--onnx", help="ONNX model to compare with (default: exported from --policy to a temp file)")
    p.add_argument("--runs", type=int, default=200, help="closed-loop runs from the testing range (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--out", help="write report.md, sil.json and the figures here")
    common(p)
    p.set_defaults(func=cmd_sil)


REGISTER.append(_reg_sil)


def _strict_compile(c_dir) -> dict:
    """`make` the generated library with its own strict flags (-Werror ...) in a scratch copy of c_dir."""
    import shutil
    import subprocess
    import tempfile
    from pathlib import Path

    from rpod.sil.cbuild import CBuildError, find_compiler

    cc = find_compiler()
    make = shutil.which("make")
    if make is None:
        return {"skipped": "make not found"}
    with tempfile.TemporaryDirectory(prefix="rpod-make-") as tmp:
        work = Path(tmp) / "c"
        shutil.copytree(c_dir, work)
        r = subprocess.run([make, "-C", str(work), f"CC={' '.join(cc)}"], capture_output=True, text=True)
        if r.returncode != 0:
            raise CBuildError(f"`make` of {c_dir} with its strict flags failed:\n{(r.stderr or r.stdout).strip()}")
        warnings = [ln for ln in (r.stderr or "").splitlines() if "warning" in ln]
    return {"make": "ok", "compiler": cc, "warnings": warnings}


def cmd_pipeline(args: argparse.Namespace) -> dict:
    """The main job on the shipped policy: export -> codegen -> compile -> SIL -> benchmark -> report."""
    import time
    from pathlib import Path

    from rpod.cli import write_json
    from rpod.export.codegen import CodegenError, generate
    from rpod.export.onnx_export import export_policy
    from rpod.sil.cbuild import build
    from rpod.sil.run import run_sil

    policy = Path(args.policy)
    if not policy.is_file():
        hint = ("the shipped policy is not there yet: train one (`make train`) and ship it as "
                "models/apollo/policy.pt, or pass --policy FILE") if policy == DEFAULT_POLICY else "no such file"
        raise CommandError(f"{policy}: {hint}")
    out = Path(args.out) / "apollo"
    out.mkdir(parents=True, exist_ok=True)
    onnx_path, c_dir = out / "policy.onnx", out / "c"
    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    stages: dict[str, dict] = {}
    t_all = time.perf_counter()
    try:
        t = time.perf_counter()
        say(f"[1/5] export   {policy} -> {onnx_path}")
        exp = export_policy(policy, onnx_path)
        stages["export"] = {"onnx": str(onnx_path), "verified_states": exp["verified_states"],
                            "ops": exp["ops"], "seconds": time.perf_counter() - t}
        t = time.perf_counter()
        say(f"[2/5] codegen  {onnx_path} -> {c_dir}")
        man = generate(onnx_path, c_dir, prefix="rpod_policy", precision="float")
        stages["codegen"] = {"c_dir": str(c_dir), "layers": man.get("layers"), "seconds": time.perf_counter() - t}
        t = time.perf_counter()
        say("[3/5] compile  strict `make` of the library, cffi extension for the SIL")
        strict = _strict_compile(c_dir)
        built = build(c_dir)
        stages["compile"] = {**strict, "cffi_module": str(built.path), "cached": built.cached,
                             "flags": list(built.flags), "seconds": time.perf_counter() - t}
        t = time.perf_counter()
        say(f"[4/5] SIL      open loop ({args.samples} states), closed loop ({args.runs} runs, testing range); "
            f"[5/5] latency benchmark ({args.latency_calls} calls per path)")
        sil = run_sil(policy, c_dir, onnx=onnx_path, runs=args.runs, samples=args.samples, seed=args.seed,
                      out_dir=out, latency_calls=args.latency_calls, log=lambda s: say(f"         {s}"))
        stages["sil"] = {"json": str(out / "sil.json"), "report": str(out / "report.md"),
                         "seconds": time.perf_counter() - t}
    except (CodegenError,) + _sil_errors() as exc:
        raise CommandError(str(exc)) from None
    say("")
    _print_sil(sil, "pipeline")
    result = {
        "policy": str(policy), "out": str(out), "pass": sil["pass"], "failed": sil["failed"],
        "stages": stages, "seconds": time.perf_counter() - t_all,
        "open_loop": sil["open_loop"], "closed_loop": sil["closed_loop"], "latency_ns": sil["latency_ns"],
        "budget_ns": sil["budget_ns"], "machine": sil["machine"],
        "files": {"onnx": str(onnx_path), "c_dir": str(c_dir), "sil_json": str(out / "sil.json"),
                  "report": str(out / "report.md"),
                  "figures": [str(out / f) for k, f in sil.get("files", {}).items() if f.endswith(".png")]},
    }
    write_json(out / "pipeline.json", result)
    say(f"wrote {out}/: policy.onnx, c/, sil.json, report.md, {', '.join(Path(f).name for f in result['files']['figures'])}, "
        f"pipeline.json ({result['seconds']:.0f} s)")
    return result


def _reg_pipeline(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("pipeline", help="the main job on the shipped policy: export, codegen, compile, SIL, benchmark")
    p.add_argument("--out", default="build/", help="output root; results go to OUT/apollo/ (default: %(default)s)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (default: the shipped one)")
    p.add_argument("--runs", type=int, default=200, help="closed-loop runs (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    common(p)
    p.set_defaults(func=cmd_pipeline)


REGISTER.append(_reg_pipeline)


def cmd_report(args: argparse.Namespace) -> dict:
    from rpod.sil.paper_report import build_report

    res = build_report(args.policy, args.out, runs=args.runs, seed=args.seed, optimal_dir=args.optimal_dir)
    mc = res["monte_carlo"]["policy"]
    print(f"wrote {res['report']} (+ figures): policy docked {mc['docked']}/{mc['runs']} of the testing range, "
          f"mean time {mc['time_s']['mean']:.1f} s")
    return res


def _reg_report(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("report", help="the paper's results section regenerated: tables beside the paper's, figures")
    p.add_argument("--policy", default=str(DEFAULT_POLICY))
    p.add_argument("--out", default="build/report", help="output folder (default: %(default)s)")
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--optimal-dir", default="build/optimal",
                   help="folder with `rpod optimal --json` results reward.json / effort.json (default: %(default)s)")
    common(p)
    p.set_defaults(func=cmd_report)


REGISTER.append(_reg_report)


def cmd_optimal(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.config import load_scenario
    from rpod.fileio import atomic_output
    from rpod.optimal import solve, summarize_solution
    from rpod.paper import NOMINAL_COMPARISON

    if args.case != "nominal":
        raise CommandError(f"unknown case '{args.case}' (the paper's comparison is on 'nominal')")
    sc = load_scenario(args.config)
    res = solve(sc, args.objective, args.tf, max_iter=args.max_iter, progress=not args.quiet)
    out = summarize_solution(res, sc)
    out.update({"objective_kind": args.objective, "case": args.case, "tf_s": args.tf})
    paper = NOMINAL_COMPARISON["optimal_reward" if args.objective == "reward" else "optimal_effort"]
    print(f"optimal control, nominal case, objective '{args.objective}', tf = {args.tf:g} s: "
          f"{'converged' if res.success else 'NOT converged (' + res.message + ')'} after {res.iterations} "
          f"iterations, {res.wall_time_s:.0f} s; docks at tf: {out['docked_at_tf']}")
    print("| | ours | paper (GPOPS-II) |\n|---|---|---|")
    for key in ("thrust_Ns", "torque_Nms", "final_vx_m_s", "final_att_err_deg"):
        print(f"| {key} | {out[key]:.4g} | {paper[key]:.4g} |")
    if args.save:
        with atomic_output(args.save, suffix=".npz") as tmp:
            np.savez_compressed(tmp, states=res.states, actions=res.actions)
    return out


def _reg_optimal(sub: argparse._SubParsersAction, common: Callable) -> None:
    from rpod.config import DEFAULT_CONFIG

    p = sub.add_parser("optimal", help="fixed-final-time optimal control on the nominal case (the paper's "
                                       "GPOPS-II comparison), by single shooting with SLSQP")
    p.add_argument("--case", default="nominal")
    p.add_argument("--objective", choices=("reward", "effort"), default="reward",
                   help="reward: the RL shaping terms; effort: sum |u| dt (default: %(default)s)")
    p.add_argument("--tf", type=float, default=105.0, help="final time in s (default: %(default)s)")
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--save", metavar="TRAJ.npz", help="save states and actions")
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    common(p)
    p.set_defaults(func=cmd_optimal)


REGISTER.append(_reg_optimal)


def cmd_pil(args: argparse.Namespace) -> dict:
    """Processor in the loop on one or more emulated Cortex-M targets (see rpod.sil.pil)."""
    from pathlib import Path

    from rpod.cli import write_json
    from rpod.fileio import write_text_atomic
    from rpod.sil.pil import run_pil, summary_lines, table_markdown
    from rpod.sil.pil_target import PilError

    targets = list(dict.fromkeys(args.target or ["cortex-m7"]))
    results = []
    try:
        for t in targets:
            results.append(run_pil(args.c_dir, t, runs=args.runs, seed=args.seed,
                                   log=None if args.quiet else (lambda s: print(s, flush=True))))
    except PilError as exc:
        raise CommandError(str(exc)) from None
    for r in results:
        print("\n".join(summary_lines(r)))
    table = table_markdown(results)
    print(table, end="")
    out = {"targets": results, "pass": all(r["pass"] for r in results),
           "failed": [f"{r['target']}.{k}" for r in results for k in r["failed"]], "table_md": table}
    if args.out:
        write_json(Path(args.out) / "pil.json", out)
        write_text_atomic(Path(args.out) / "pil.md", "# Processor in the loop\n\n" + table)
        print(f"wrote {args.out}/pil.json, {args.out}/pil.md")
    return out


def _reg_pil(sub: argparse._SubParsersAction, common: Callable) -> None:
    p = sub.add_parser("pil", help="processor in the loop: the generated C on emulated Cortex-M (QEMU) flies "
                                   "docking runs; bit identity, instructions, stack, sizes")
    p.add_argument("--target", action="append", choices=("cortex-m7", "cortex-m4f", "cortex-m3"),
                   help="target (repeat for several; default: cortex-m7)")
    p.add_argument("--c-dir", default="build/apollo/c", help="generated C directory (default: %(default)s)")
    p.add_argument("--runs", type=int, default=20, help="docking runs from the testing range (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--out", help="write pil.json and pil.md (the per-target table) here")
    common(p)
    p.set_defaults(func=cmd_pil)


REGISTER.append(_reg_pil)
