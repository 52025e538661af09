"""The `rpod` command line: `build_parser()` declares every subcommand, `main()` runs one.

Each `cmd_*` function imports its stage when it runs, so `rpod --help` loads nothing but argparse and the
default paths; the work itself lives in the stage modules, which never import this one. Every subcommand
takes `--json PATH` for its machine-readable result (its return value).

Errors a user can fix (rpod.errors.RpodError: bad config, bad file, failed check; or a missing file) print
one line `rpod CMD: error: ...` and exit with the error's status; any other exception is a bug and keeps its
traceback. Nothing half-written is left behind (outputs go to a temp file, then are renamed).
"""

from __future__ import annotations

import argparse
import sys

from rpod.paths import DEFAULT_CONFIG, DEFAULT_POLICY, REPO_ROOT


# ---------------------------------------------------------------------------- core
def cmd_mc(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.config import load_scenario
    from rpod.errors import InputError
    from rpod.initial import initial_states
    from rpod.montecarlo import format_table, save_npz, simulate, summarize
    from rpod.paper import MONTE_CARLO
    from rpod.sil.controllers import make_controller

    sc = load_scenario(args.config)
    if args.runs <= 0:
        raise InputError(f"--runs must be positive, got {args.runs}")
    if args.max_time <= 0:
        raise InputError(f"--max-time must be positive, got {args.max_time}")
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


def cmd_optimal(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.config import load_scenario
    from rpod.errors import InputError
    from rpod.fileio import atomic_output
    from rpod.optimal import solve, summarize_solution
    from rpod.paper import NOMINAL_COMPARISON

    if args.case != "nominal":
        raise InputError(f"unknown case '{args.case}' (the paper's comparison is on 'nominal')")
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


# ---------------------------------------------------------------------------- train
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


# ---------------------------------------------------------------------------- export
def cmd_export(args: argparse.Namespace) -> dict:
    from rpod.export.onnx_export import export_policy

    res = export_policy(args.policy, args.out)
    err = max(e / t for e, t in zip(res["max_abs_err"], res["tolerance"]))
    print(f"wrote {res['onnx']} (opset {res['opset']}, ops {', '.join(res['ops'])}); ONNX Runtime == Torch on "
          f"{res['verified_states']} states, worst error {err:.2g} of tolerance")
    return res


def cmd_codegen(args: argparse.Namespace) -> dict:
    from rpod.export.codegen import generate

    manifest = generate(args.onnx, args.out, prefix=args.prefix, precision=args.precision)
    print(f"wrote {args.out}: {args.prefix}.h, {args.prefix}.c ({args.precision}), Makefile, manifest.json")
    nar = manifest.get("narrowed")
    if nar:
        names = ", ".join(nar["names"][:4]) + (f" and {len(nar['names']) - 4} more" if len(nar["names"]) > 4 else "")
        print(f"rpod codegen: warning: {args.onnx} is double precision; --precision float narrowed its "
              f"{nar['tensors']} double tensors ({names}) to float, {nar['inexact_values']} of "
              f"{nar['constant_values']} constant values rounded (--precision double keeps them)", file=sys.stderr)
    return manifest


# ---------------------------------------------------------------------------- sil
def _print_sil(result: dict, command: str) -> None:
    from rpod.sil.run import summary_lines

    print("\n".join(summary_lines(result)))
    if not result["pass"]:
        print(f"rpod {command}: failed checks: {'; '.join(result['failed'])}", file=sys.stderr)


def cmd_sil(args: argparse.Namespace) -> dict:
    from rpod.sil.run import run_sil

    res = run_sil(args.policy, args.c_dir, onnx=args.onnx, runs=args.runs, samples=args.samples, seed=args.seed,
                  out_dir=args.out, latency_calls=args.latency_calls,
                  log=None if args.quiet else (lambda s: print(s, flush=True)))
    _print_sil(res, "sil")
    if args.out:
        print(f"report: {args.out}/report.md")
    return res


def cmd_pipeline(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from rpod.sil.pipeline import run_pipeline

    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    result, sil = run_pipeline(args.policy, args.out, runs=args.runs, samples=args.samples,
                               latency_calls=args.latency_calls, seed=args.seed, log=say)
    say("")
    _print_sil(sil, "pipeline")
    say(f"wrote {result['out']}/: policy.onnx, c/, sil.json, report.md, "
        f"{', '.join(Path(f).name for f in result['files']['figures'])}, pipeline.json ({result['seconds']:.0f} s)")
    return result


def cmd_pil(args: argparse.Namespace) -> dict:
    """Processor in the loop on one or more emulated Cortex-M targets (see rpod.sil.pil)."""
    from pathlib import Path

    from rpod.config import load_scenario
    from rpod.errors import InputError
    from rpod.fileio import write_json, write_text_atomic
    from rpod.sil.pil import run_pil, summary_lines, table_markdown

    if args.runs <= 0:
        raise InputError(f"--runs must be positive, got {args.runs}")
    sc = load_scenario(args.config)
    targets = list(dict.fromkeys(args.target or ["cortex-m7"]))
    say = None if args.quiet else (lambda s: print(s, flush=True))
    results = [run_pil(args.c_dir, t, runs=args.runs, seed=args.seed, scenario=sc, log=say) for t in targets]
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
    if not out["pass"]:
        print(f"rpod pil: failed checks: {'; '.join(out['failed'])}", file=sys.stderr)
    return out


def cmd_report(args: argparse.Namespace) -> dict:
    from rpod.train.paper_report import build_report

    res = build_report(args.policy, args.out, runs=args.runs, seed=args.seed, optimal_dir=args.optimal_dir)
    mc = res["monte_carlo"]["policy"]
    print(f"wrote {res['report']} (+ figures): policy docked {mc['docked']}/{mc['runs']} of the testing range, "
          f"mean time {mc['time_s']['mean']:.1f} s")
    return res


# ---------------------------------------------------------------------------- parser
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

    p = sub.add_parser("export", help="policy file -> verified ONNX model (scaling inside the graph)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY))
    p.add_argument("--out", required=True, help="ONNX file to write")
    _add_common(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("codegen", help="ONNX MLP -> dependency-free C99 controller directory")
    p.add_argument("onnx", help="ONNX model (feed-forward MLP)")
    p.add_argument("--out", required=True,
                   help="directory to write; an earlier codegen output there is replaced (atomically) only if it "
                        "holds nothing but the files its manifest.json lists, unchanged; otherwise refused")
    p.add_argument("--prefix", default="rpod_policy", help="C symbol prefix (default: %(default)s)")
    p.add_argument("--precision", choices=("float", "double"), default="float")
    _add_common(p)
    p.set_defaults(func=cmd_codegen)

    p = sub.add_parser("sil", help="software in the loop: generated C vs Torch vs ONNX Runtime, closed loop, latency")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (the Torch reference)")
    p.add_argument("--c-dir", required=True, help="generated C directory (`rpod codegen` output)")
    p.add_argument("--onnx", help="ONNX model to compare with (default: exported from --policy to a temp file)")
    p.add_argument("--runs", type=int, default=200, help="closed-loop runs from the testing range (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--out", help="write report.md, sil.json and the figures here")
    _add_common(p)
    p.set_defaults(func=cmd_sil)

    p = sub.add_parser("pipeline", help="the main job on the shipped policy: export, codegen, compile, SIL, benchmark")
    p.add_argument("--out", default="build/", help="output root; results go to OUT/apollo/ (default: %(default)s)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (default: the shipped one)")
    p.add_argument("--runs", type=int, default=200, help="closed-loop runs (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    _add_common(p)
    p.set_defaults(func=cmd_pipeline)

    p = sub.add_parser("pil", help="processor in the loop: the generated C on emulated Cortex-M (QEMU) flies "
                                   "docking runs; bit identity, instructions, stack, sizes")
    p.add_argument("--target", action="append", choices=("cortex-m7", "cortex-m4f", "cortex-m3"),
                   help="target (repeat for several; default: cortex-m7)")
    p.add_argument("--c-dir", default="build/apollo/c", help="generated C directory (default: %(default)s)")
    p.add_argument("--runs", type=int, default=20, help="docking runs from the testing range (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--out", help="write pil.json and pil.md (the per-target table) here")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario the policy flies (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_pil)

    p = sub.add_parser("report", help="the paper's results section regenerated: tables beside the paper's, figures")
    p.add_argument("--policy", default=str(DEFAULT_POLICY))
    p.add_argument("--out", default="build/report", help="output folder (default: %(default)s)")
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--optimal-dir", default="build/optimal",
                   help="folder with `rpod optimal --json` results reward.json / effort.json (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("optimal", help="fixed-final-time optimal control on the nominal case (the paper's "
                                       "GPOPS-II comparison), by single shooting with SLSQP")
    p.add_argument("--case", default="nominal")
    p.add_argument("--objective", choices=("reward", "effort"), default="reward",
                   help="reward: the RL shaping terms; effort: sum |u| dt (default: %(default)s)")
    p.add_argument("--tf", type=float, default=105.0, help="final time in s (default: %(default)s)")
    p.add_argument("--max-iter", type=int, default=200)
    p.add_argument("--save", metavar="TRAJ.npz", help="save states and actions")
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    _add_common(p)
    p.set_defaults(func=cmd_optimal)
    return ap


# ---------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    from rpod.errors import RpodError

    args = build_parser().parse_args(argv)
    try:
        result = args.func(args)
    except RpodError as exc:
        print(f"rpod {args.command}: error: {exc}", file=sys.stderr)
        return exc.status
    except FileNotFoundError as exc:
        print(f"rpod {args.command}: error: {exc.filename}: no such file", file=sys.stderr)
        return 1
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"rpod {args.command}: interrupted", file=sys.stderr)
        return 130
    if args.json:
        from rpod.fileio import write_json

        write_json(args.json, result)
    if isinstance(result, dict) and result.get("pass") is False:
        return 1
    return 0


if __name__ == "__main__":  # `python -m rpod.cli`, the same as `python -m rpod`
    sys.exit(main())
