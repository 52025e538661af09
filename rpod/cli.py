"""The `rpod` command line: `build_parser()` declares every subcommand, `main()` runs one.

Each `cmd_*` function imports its stage when it runs, so `rpod --help` loads nothing but argparse and the
default paths; the work itself lives in the stage modules, which never import this one. Every subcommand
takes `--json PATH` for its machine-readable result (its return value).

Errors a user can fix (rpod.common.errors.RpodError: bad config, bad file, failed check; or a missing file) print
one line `rpod CMD: error: ...` and exit with the error's status; any other exception is a bug and keeps its
traceback. Nothing half-written is left behind (outputs go to a temp file, then are renamed).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from rpod.common.paths import DEFAULT_CONFIG, DEFAULT_POLICY, DEFAULT_UNDER_TRAINED

# ---------------------------------------------------------------------------- core
CERTIFY_FP_BOXES = 0  # `rpod certify --fp-boxes`: sub-boxes spent tightening |C - N| after branch-and-bound
MC_DEFAULT_RUNS = 100  # runs drawn from the testing or training range when --runs is not given


def _mc_runs(range_name: str, runs: int | None) -> tuple[int, str | None]:
    """The number of runs `rpod mc` flies on a range, and a note when the range decides it.

    edge: the 128 edge cases (fewer with --runs N: the first N; more is refused); nominal: one run, the
    case is deterministic (--runs N repeats it); test / train: --runs, default MC_DEFAULT_RUNS."""
    from rpod.common.errors import InputError
    from rpod.dynamics.initial import EDGE_CASES

    if runs is not None and runs <= 0:
        raise InputError(f"--runs must be positive, got {runs}")
    if range_name == "edge":
        if runs is not None and runs > EDGE_CASES:
            raise InputError(f"--range edge has {EDGE_CASES} cases: --runs {runs} is more (omit --runs to fly all)")
        if runs is not None and runs < EDGE_CASES:
            return runs, f"flying the first {runs} of the {EDGE_CASES} edge cases (omit --runs to fly all)"
        return EDGE_CASES, None
    if range_name == "nominal":
        if runs is None:
            return 1, "the nominal case is deterministic: 1 run (--runs N repeats it N times)"
        return runs, (f"the nominal case is deterministic: the {runs} runs are the same flight" if runs > 1
                      else None)
    return (MC_DEFAULT_RUNS if runs is None else runs), None


def cmd_mc(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.common.errors import InputError
    from rpod.dynamics.initial import EDGE_CASES, initial_states
    from rpod.scenario.config import load_scenario
    from rpod.scenario.paper import MONTE_CARLO
    from rpod.sil.controllers import make_controller
    from rpod.sim.montecarlo import MCRun, format_table, mc_summary, save_npz, simulate

    sc = load_scenario(args.config)
    runs, note = _mc_runs(args.range, args.runs)
    if args.max_time <= 0:
        raise InputError(f"--max-time must be positive, got {args.max_time}")
    ctrl = make_controller(args.controller, sc, args.policy, args.onnx, args.c_dir,
                           allow_scenario_mismatch=args.allow_scenario_mismatch, allow_modified_c=args.allow_modified_c)
    x0 = initial_states(sc, args.range, runs, args.seed)
    if note and not args.quiet:
        print(f"note: {note}", file=sys.stderr)
    res = simulate(ctrl, x0, sc, args.max_time, progress=not args.quiet and sys.stderr.isatty(),
                   desc=f"mc {args.controller} {args.range}")
    summary = mc_summary(res, sc)
    if args.save:
        save_npz(args.save, res, x0=x0, seed=np.asarray(args.seed, dtype=np.int64))
    record = MCRun(summary=summary, controller=args.controller, range=args.range, seed=args.seed,
                   max_time_s=args.max_time, scenario=sc.name, scenario_hash=sc.hash,
                   scenario_check=getattr(ctrl, "scenario_check", None),
                   c_dir_check=getattr(ctrl, "c_dir_check", None),
                   passed=summary.nonfinite == 0)  # a NaN / Inf flight is a failed check, never a quiet result
    what = (f"{runs} of the {EDGE_CASES} edge cases" if args.range == "edge" and runs < EDGE_CASES
            else f"{runs} run{'s' if runs != 1 else ''}")
    print(format_table(record.to_json(), MONTE_CARLO if args.range == "test" else None,
                       title=f"Monte Carlo: {args.controller} controller, {args.range} range, "
                             f"{what}, seed {args.seed}"))
    if not record.passed:
        print(f"rpod mc: failed: {summary.nonfinite} of {runs} runs gave a non-finite command or state "
              "(counted as failed and as violating every path constraint)", file=sys.stderr)
    return record.to_json()


def cmd_optimal(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.common.errors import InputError
    from rpod.common.fileio import atomic_output
    from rpod.control.optimal import solve, summarize_solution
    from rpod.scenario.config import load_scenario
    from rpod.scenario.paper import NOMINAL_COMPARISON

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
    from rpod.train.session import run_training

    say = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    if args.seeds is not None:
        return _train_population(args, say)
    if args.ray is not None:
        from rpod.common.errors import InputError

        raise InputError("--ray goes with --seeds (a population); a single run trains in this process")
    s = run_training(args.config, args.out, resume=args.resume, total_steps=args.total_steps, seed=args.seed,
                     progress=not args.quiet, log=say)
    b = s["best"]
    whole = (f" (the target {s['target_steps']:,} rounded down to whole batches of {s['batch_size']:,})"
             if s["env_steps"] != s["target_steps"] else "")
    print(f"trained {s['env_steps']:,} env steps{whole} in {s['wall_time_s']:.0f} s, seed {s['seed']}; best "
          f"policy: {b['docks']}/128 edge-case docks at update {b['update']} -> {s['policy']}")
    return s


def _train_population(args: argparse.Namespace, say) -> dict:
    from rpod.common.errors import InputError
    from rpod.train.population import parse_seeds, run_population

    if args.seed is not None or args.resume:
        raise InputError("--seeds trains one run per seed in --out/seed-<s>/ and resumes unfinished members by "
                         "itself: drop --seed and --resume")
    s = run_population(args.config, args.out, parse_seeds(args.seeds), ray_address=args.ray,
                       total_steps=args.total_steps, log=say)
    for m in s["members"]:
        b = m["best"]
        print(f"seed {m['seed']}: {m['env_steps']:,} env steps; best {b['docks']}/128 edge-case docks, "
              f"{b['collided']} collisions, {b['violated']} violating, at update {b['update']} -> {m['policy']}")
    print(f"selected seed {s['selected_seed']} ({s['selected_run']}); `rpod ship {args.out}` ships it")
    return s


def cmd_ship(args: argparse.Namespace) -> dict:
    from rpod.train.model_card import ship_summary, write_model_card

    info = write_model_card(args.run, args.out, config=args.config_used,
                            progress=not args.quiet and sys.stderr.isatty(), force=args.force)
    print(ship_summary(info))
    for w in info["warnings"]:
        print(f"rpod ship: warning: {w}", file=sys.stderr)
    return info


# ---------------------------------------------------------------------------- export
def cmd_export(args: argparse.Namespace) -> dict:
    from rpod.common.errors import InputError

    if args.from_sb3:
        return _export_sb3(args)
    if args.vecnormalize or args.envelope:
        raise InputError("--vecnormalize and --envelope go with --from-sb3")
    from rpod.export.onnx_export import export_policy

    res = export_policy(args.policy or DEFAULT_POLICY, args.out)
    err = max(e / t for e, t in zip(res["max_abs_err"], res["tolerance"]))
    print(f"wrote {res['onnx']} (opset {res['opset']}, ops {', '.join(res['ops'])}); ONNX Runtime == Torch on "
          f"{res['verified_states']} states, worst error {err:.2g} of tolerance")
    return res


def _export_sb3(args: argparse.Namespace) -> dict:
    from rpod.common.errors import InputError
    from rpod.export.sb3 import export_sb3

    if args.policy:
        raise InputError("give either --policy or --from-sb3, not both")
    res = export_sb3(args.from_sb3, args.out, vecnormalize=args.vecnormalize, envelope=args.envelope)
    err = max(e / t for e, t in zip(res["max_abs_err"], res["tolerance"]))
    print(f"wrote {res['onnx']} ({res['algorithm']} deterministic actor, opset {res['opset']}, ops "
          f"{', '.join(res['ops'])}); ONNX Runtime == SB3 predict on {res['verified_observations']} observations, "
          f"worst error {err:.2g} of tolerance")
    return res


def cmd_envelope(args: argparse.Namespace) -> dict:
    from rpod.common.fileio import check_output_path
    from rpod.export.annotate import annotate_file

    if args.out is None:  # in place: the model itself is the output
        check_output_path(args.onnx, "file", "--out (default: the model, in place)")
    res = annotate_file(args.onnx, box=args.box, env_id=args.from_env, out=args.out)
    print(f"wrote {res['onnx']}: envelope of {len(res['envelope']['lo'])} inputs from {res['from']}; inputs "
          f"{', '.join(e['name'] for e in res['inputs'])}; outputs {', '.join(e['name'] for e in res['outputs'])}")
    return res


def cmd_codegen(args: argparse.Namespace) -> dict:
    from rpod.export.codegen.generate import generate

    manifest = generate(args.onnx, args.out, prefix=args.prefix, precision=args.precision, rta_scenario=args.rta,
                        rta_precision=args.rta_precision)
    rta = (f", rpod_rta.h, rpod_rta.c, rpod_rta_config.h (run-time assurance, {args.rta_precision})"
           if args.rta else "")
    print(f"wrote {args.out}: {args.prefix}.h, {args.prefix}.c ({args.precision}){rta}, Makefile, manifest.json")
    nar = manifest.get("narrowed")
    if nar:
        names = ", ".join(nar["names"][:4]) + (f" and {len(nar['names']) - 4} more" if len(nar["names"]) > 4 else "")
        print(f"rpod codegen: warning: {args.onnx} is double precision; --precision float narrowed its "
              f"{nar['tensors']} double tensors ({names}) to float, {nar['inexact_values']} of "
              f"{nar['constant_values']} constant values rounded (--precision double keeps them)", file=sys.stderr)
    return manifest


# ---------------------------------------------------------------------------- sil
def _print_sil(result: dict, command: str) -> None:
    from rpod.sil.harness import summary_lines

    print("\n".join(summary_lines(result)))
    if not result["pass"]:
        print(f"rpod {command}: failed checks: {'; '.join(result['failed'])}", file=sys.stderr)


def cmd_sil(args: argparse.Namespace) -> dict:
    from rpod.common.errors import InputError

    if args.policy is None and args.onnx:
        return _sil_foreign(args)
    if args.env or args.episodes is not None:
        raise InputError("--env and --episodes compare C with ONNX Runtime: give --onnx MODEL without --policy")
    from rpod.sil.harness import run_sil

    res = run_sil(args.policy or DEFAULT_POLICY, args.c_dir, onnx=args.onnx, runs=args.runs, samples=args.samples,
                  seed=args.seed,
                  out_dir=args.out, latency_calls=args.latency_calls, allow_modified_c=args.allow_modified_c,
                  log=None if args.quiet else (lambda s: print(s, flush=True)))
    _print_sil(res, "sil")
    if args.out:
        print(f"report: {args.out}/report.md")
    return res


def _sil_foreign(args: argparse.Namespace) -> dict:
    """`rpod sil --onnx M --c-dir D [--env ID]` without --policy: the C against ONNX Runtime (rpod.sil.foreign)."""
    from rpod.sil.foreign import run_foreign_sil, summary_lines

    res = run_foreign_sil(args.onnx, args.c_dir, env_id=args.env,
                          episodes=5 if args.episodes is None else args.episodes,
                          samples=args.samples, seed=args.seed, latency_calls=args.latency_calls, out_dir=args.out,
                          allow_modified_c=args.allow_modified_c,
                          log=None if args.quiet else (lambda s: print(s, flush=True)))
    print("\n".join(summary_lines(res)))
    if not res["pass"]:
        print(f"rpod sil: failed checks: {'; '.join(res['failed'])}", file=sys.stderr)
    if args.out:
        print(f"report: {args.out}/report.md")
    return res


def cmd_faults(args: argparse.Namespace) -> dict:
    import tempfile
    from pathlib import Path

    from rpod.faults.campaign import CASES, format_table, run_campaign, slim_json, write_outputs
    from rpod.scenario.config import load_scenario
    from rpod.sil.controllers import check_scenario, scenario_hash_of

    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    cases = tuple(args.cases.split(",")) if args.cases else CASES
    model, kind = (args.onnx, "onnx") if args.onnx else (args.policy, "torch")
    scenario_record = check_scenario(scenario_hash_of(kind, model), load_scenario(args.config), str(model),
                                     args.allow_scenario_mismatch)
    with tempfile.TemporaryDirectory(prefix="rpod-faults-") as tmp:
        onnx = args.onnx
        if onnx is None:
            from rpod.export.onnx_export import export_policy

            onnx = str(Path(tmp) / "policy.onnx")
            export_policy(args.policy, onnx)
            say(f"exported {args.policy} to a temporary ONNX model")
        early = args.under_trained
        if early is None and Path(args.policy).resolve() == DEFAULT_POLICY.resolve() and args.onnx is None:
            early = str(DEFAULT_UNDER_TRAINED) if DEFAULT_UNDER_TRAINED.exists() else None
        early_onnx = None
        if early is not None and "under_trained" in cases:
            from rpod.export.onnx_export import export_policy

            early_onnx = str(Path(tmp) / "under_trained.onnx")
            export_policy(early, early_onnx)
            say(f"under_trained: the early checkpoint {early}")
        res = run_campaign(onnx, args.config, args.runs, args.seed, Path(tmp) / "work", cases=cases,
                           seu_variants=args.seu_variants, log=say, under_trained_onnx=early_onnx)
    from rpod.common.paths import display_path

    # as given, or the shipped file's name: not a temporary file or this machine's install
    res.onnx = args.onnx or f"(exported from {display_path(args.policy)})"
    res.scenario_path = display_path(args.config)
    res.scenario_check = scenario_record
    files = write_outputs(res, args.out)
    print(format_table(res.to_json()))
    print(f"wrote {files['table']}, {files['json']}, {files['figure']}")
    return {**slim_json(res), "files": files}


def cmd_rta_cost(args: argparse.Namespace) -> dict:
    import numpy as np

    from rpod.faults.rta_cost import corpus_inputs, host_time, instructions, mc_states
    from rpod.scenario.config import load_scenario
    from rpod.sil.cbuild import check_unmodified
    from rpod.sil.controllers import check_scenario, scenario_hash_of

    sc = load_scenario(args.config)
    c_record = check_unmodified(args.c_dir, args.allow_modified_c)
    scenario_record = check_scenario(scenario_hash_of("c", args.c_dir), sc, args.c_dir, args.allow_scenario_mismatch)
    mc = mc_states(args.c_dir, sc, args.runs, args.seed)
    res: dict[str, Any] = {"host_ns": host_time(args.c_dir, mc), "c_dir_check": c_record,
                           "scenario_check": scenario_record}
    sets = {"mc": mc[np.random.default_rng(args.seed).choice(len(mc), min(args.callgrind_states, len(mc)),
                                                             replace=False)]}
    if args.corpus:
        sets["fuzz_corpus"] = corpus_inputs(args.corpus)[: args.callgrind_states]
    res["instructions"] = {k: instructions(args.c_dir, v) for k, v in sets.items() if len(v)}
    h = res["host_ns"]
    print(f"host, median ns per call over {h['states']} Monte Carlo states: policy {h['policy']['median']:.0f}, "
          f"policy + RTA {h['rta_from_policy_mode']['median']:.0f} ({h['ratio_median']:.2f}x; from BACKUP mode "
          f"{h['ratio_median_backup_mode']:.2f}x)")
    for k, v in res["instructions"].items():
        print(f"callgrind, {k} ({v['states']} states): instructions per call policy {v['policy']['max']}, "
              f"policy + RTA median {v['rta_from_policy_mode']['median']} / worst "
              f"{max(v['rta_from_policy_mode']['max'], v['rta_from_backup_mode']['max'])}")
    res["pass"] = bool(h["ratio_median"] <= 2.0)
    return res


def cmd_rta_sound(args: argparse.Namespace) -> dict:
    from rpod.common.errors import InputError
    from rpod.faults.rta_soundness import NAV_MODES, RecoveryDispersions, rta_section
    from rpod.scenario.config import load_scenario

    modes = tuple(args.nav_modes.split(","))
    if args.states < 1 or any(m not in NAV_MODES for m in modes):
        raise InputError(f"--states must be >= 1 and --nav-modes a comma list of {', '.join(NAV_MODES)}")
    res = rta_section(load_scenario(args.config), args.states, args.seed, RecoveryDispersions(nav_modes=modes))
    for b in res["set"]["bands"]:
        print(f"E band {b['range_m'][0]:g}-{b['range_m'][1]:g} m: {b['failed']} of {b['states']} failed")
    print(f"E: {res['failed']} of {res['states']} sampled states failed under the recovery dispersions "
          f"({res['seconds']:.0f} s); proven: no")
    res["pass"] = bool(res["sound_by_sampling"])
    return res


def cmd_certify(args: argparse.Namespace) -> dict:
    from rpod.certify.cert_summary import summary_lines
    from rpod.common.errors import InputError
    from rpod.sil.certificate import certify

    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    if args.max_boxes < 1:
        raise InputError(f"--max-boxes must be at least 1, got {args.max_boxes}")
    if args.samples < 1:
        raise InputError(f"--samples must be at least 1, got {args.samples}")
    if args.fp_boxes < 0:
        raise InputError(f"--fp-boxes must be non-negative, got {args.fp_boxes}")
    if args.int16_boxes < 1:
        raise InputError(f"--int16-boxes must be at least 1, got {args.int16_boxes}")
    cert = certify(args.onnx, args.c_dir, box=args.box, properties=args.property or (), workers=args.workers,
                   ray_address=args.ray, max_leaves=args.max_boxes, fp_leaves=args.fp_boxes, samples=args.samples,
                   int16_leaves=args.int16_boxes,
                   seed=args.seed,
                   log=None if args.quiet else (lambda s: print(s, flush=True)))
    if cert["model"].get("precision") == "int16":
        from rpod.sil.qcertificate import summary_lines as int16_summary

        print("\n".join(int16_summary(cert)))
        print(f"wrote {args.c_dir}/certificate.json (listed in its manifest.json)")
        return cert
    print("\n".join(summary_lines(cert)))
    print(f"wrote {args.c_dir}/certificate.json (listed in its manifest.json, summarised in its README.md)")
    return cert


def cmd_reach(args: argparse.Namespace) -> dict:
    from rpod.common.errors import InputError
    from rpod.sil.reach_replay import run_reach_problem, summary_lines

    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    result = run_reach_problem(args.problem, args.out, workers=args.workers, ray_address=args.ray,
                               log=None if args.quiet else (lambda s: print(s, flush=True)))
    print("\n".join(summary_lines(result)))
    return result


def cmd_pipeline(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from rpod.sil.pipeline import run_pipeline

    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    result, sil = run_pipeline(args.policy, args.out, runs=args.runs, samples=args.samples,
                               latency_calls=args.latency_calls, seed=args.seed, certify_boxes=args.certify_boxes,
                               log=say)
    say("")
    _print_sil(sil, "pipeline")
    say(f"wrote {result['out']}/: policy.onnx, c/ (with certificate.json), sil.json, report.md, "
        f"{', '.join(Path(f).name for f in result['files']['figures'])}, pipeline.json ({result['seconds']:.0f} s)")
    return result


def cmd_pil(args: argparse.Namespace) -> dict:
    """Processor in the loop on one or more emulated Cortex-M targets (see rpod.sil.pil.runner)."""
    from pathlib import Path

    from rpod.common.errors import InputError
    from rpod.common.fileio import write_json, write_text_atomic
    from rpod.scenario.config import load_scenario
    from rpod.sil.cbuild import check_unmodified
    from rpod.sil.controllers import check_scenario, scenario_hash_of
    from rpod.sil.pil.runner import PilRun, run_pil, summary_lines, table_markdown

    if args.runs <= 0:
        raise InputError(f"--runs must be positive, got {args.runs}")
    if args.open_loop is not None and (args.open_loop < 16 or args.rta):
        raise InputError(f"--open-loop needs at least 16 inputs and no --rta (got {args.open_loop})")
    targets = list(dict.fromkeys(args.target or ["cortex-m7"]))
    say = None if args.quiet else (lambda s: print(s, flush=True))
    sc = load_scenario(args.config) if args.open_loop is None else None  # open loop: no plant, no scenario
    c_record = check_unmodified(args.c_dir, args.allow_modified_c)
    scenario_record = None if sc is None else check_scenario(scenario_hash_of("c", args.c_dir), sc, args.c_dir,
                                                             args.allow_scenario_mismatch)
    if args.open_loop is not None:  # any controller: inputs of its envelope box, no plant
        from rpod.sil.pil.runner import open_loop_vectors

        vectors = open_loop_vectors(args.c_dir, args.open_loop, args.seed)
        results = [run_pil(args.c_dir, t, seed=args.seed, vectors=vectors, log=say) for t in targets]
        for r in results:
            print("\n".join(summary_lines(r)))
        table = table_markdown(results)
    elif args.rta:
        assert sc is not None  # loaded above: not --open-loop
        from rpod.sil.pil import with_rta as pil_rta
        from rpod.sil.pil.targets import PilError

        results = [pil_rta.run_pil_rta(args.c_dir, t, runs=args.runs, seed=args.seed, scenario=sc, log=say)
                   for t in targets]
        for r in results:  # the longest path of a call, forced (states found with the reference)
            try:
                r["worst_path"] = pil_rta.worst_path(args.c_dir, r["target"], sc)
            except PilError as exc:
                r["worst_path"] = {"error": str(exc)}
                print(f"rpod pil: {r['target']}: longest path not driven: {exc}", file=sys.stderr)
        table = pil_rta.table_markdown(results)
    else:
        results = [run_pil(args.c_dir, t, runs=args.runs, seed=args.seed, scenario=sc, log=say) for t in targets]
        for r in results:
            print("\n".join(summary_lines(r)))
        table = table_markdown(results)
    print(table, end="")
    out = PilRun(targets=results, passed=all(r["pass"] for r in results),
                 failed=[f"{r['target']}.{k}" for r in results for k in r["failed"]],
                 table_md=table, c_dir_check=c_record, scenario_check=scenario_record).to_json()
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
def _add_allow(p: argparse.ArgumentParser, scenario: bool = True, modified_c: bool = True) -> None:
    """The explicit overrides of the checks that refuse a model or C directory (recorded in --json)."""
    if scenario:
        p.add_argument("--allow-scenario-mismatch", action="store_true",
                       help="fly a model made for another scenario than --config (a deliberate robustness study; "
                            "default: refused, naming both scenario hashes)")
    if modified_c:
        p.add_argument("--allow-modified-c", action="store_true",
                       help="use a generated C directory whose files differ from its manifest.json (default: "
                            "refused, naming the files)")


def _add_build_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument("--build-dir", metavar="DIR",
                   help="write the compiled C modules (a cache, reused when the sources are unchanged) here "
                        "(default: $RPOD_CACHE_DIR, else the user cache directory, ~/.cache/rpod on Linux)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="PATH", help="write the machine-readable result here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _add_train_command(sub: Any) -> None:
    p = sub.add_parser("train", help="train a docking policy with PPO")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario + [train] TOML (default: %(default)s)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, TensorBoard, curves)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--total-steps", type=int,
                   help="env steps to train to, in whole batches of num_envs x rollout_steps (default: [train] "
                        "total_steps; with --resume: the run's own target)")
    p.add_argument("--seed", type=int, help="seed of a new run (default: 0); a resumed run keeps its own")
    p.add_argument("--seeds", help="a population, one run per seed (e.g. 1-5 or 1,3,7) in --out/seed-<s>/ on Ray "
                                   "Tune; unfinished members resume when the command is run again")
    p.add_argument("--ray", metavar="ADDRESS", help="with --seeds: the Ray cluster to run the members on "
                                                    "(default: a local Ray, one member per core)")
    _add_common(p)
    p.set_defaults(func=cmd_train, outputs={"out": "dir"}, inputs=("config",))


def _add_ship_command(sub: Any) -> None:
    p = sub.add_parser("ship", help="copy a run's best policy to models/ with curves and a model card")
    p.add_argument("run", help="training run folder (holds policy.pt, history.json), or a population folder "
                               "(`rpod train --seeds`): its selected member")
    p.add_argument("--out", default="models/apollo",
                   help="model folder to write (default: %(default)s: in a source checkout, the shipped policy)")
    p.add_argument("--force", action="store_true", help="replace a policy that --out already holds")
    p.add_argument("--config-used", default="configs/apollo.toml",
                   help="config named in the card's command (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_ship, outputs={"out": "dir"}, inputs=("run",))


def _add_mc_command(sub: Any) -> None:
    p = sub.add_parser("mc", help="closed-loop Monte Carlo of a controller")
    p.add_argument("--controller", choices=("baseline", "guidance", "torch", "onnx", "c"), default="baseline",
                   help="baseline: the baseline controller (rpod.control.baseline); guidance: the fuel-aware "
                        "guidance law, the imitation expert (rpod.control.guidance); torch: a policy file (--policy); "
                        "onnx: an "
                        "ONNX model (--onnx); c: a generated C directory (--c-dir) (default: %(default)s)")
    p.add_argument("--policy", help="policy file for --controller torch (default: the shipped models/apollo/policy.pt)")
    p.add_argument("--onnx", help="ONNX file for --controller onnx")
    p.add_argument("--c-dir", help="generated C directory for --controller c")
    p.add_argument("--range", choices=("nominal", "test", "train", "edge"), default="test",
                   help="initial states: the nominal case, random draws from the testing or training range, or "
                        "the 128 edge cases of the training range (default: %(default)s)")
    p.add_argument("--runs", type=int, help=f"runs (default: {MC_DEFAULT_RUNS} for test and train, all 128 "
                                            "for edge, 1 for nominal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the test / train draw (default: %(default)s)")
    p.add_argument("--max-time", type=float, default=250.0, help="seconds per run (default: %(default)s)")
    p.add_argument("--save", metavar="RUNS.npz", help="save states, actions, lengths and verdicts")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario TOML (default: the shipped configs/apollo.toml)")
    _add_allow(p)
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_mc, outputs={"save": "file"}, inputs=("policy", "onnx", "config"))


def _add_export_command(sub: Any) -> None:
    p = sub.add_parser("export", help="policy file (or Stable-Baselines3 model) -> verified ONNX model (scaling "
                                      "inside the graph)")
    p.add_argument("--policy", help="rpod policy file (default: the shipped models/apollo/policy.pt)")
    p.add_argument("--from-sb3", metavar="MODEL.zip",
                   help="export a Stable-Baselines3 PPO/A2C/SAC/TD3 model's deterministic actor instead")
    p.add_argument("--vecnormalize", metavar="STATS.pkl",
                   help="with --from-sb3: the model's VecNormalize statistics (normalisation inside the graph)")
    p.add_argument("--envelope", metavar="FILE", help='with --from-sb3: the validated input box, JSON {"lo": [...], '
                                                      '"hi": [...]} (needed where the observation space is unbounded)')
    p.add_argument("--out", required=True, help="ONNX file to write")
    _add_common(p)
    p.set_defaults(func=cmd_export, outputs={"out": "file"}, inputs=("policy",))


def _add_envelope_command(sub: Any) -> None:
    p = sub.add_parser("envelope", help="add or replace the envelope, I/O names and units of any ONNX model")
    p.add_argument("onnx", help="ONNX model (one input, one output)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--box", metavar="FILE", help='JSON {"lo": [...], "hi": [...]} (+ optional "inputs", "outputs", '
                                                 '"output_limits")')
    g.add_argument("--from-env", metavar="ENV_ID", help="a Gymnasium environment: its observation box, action limits "
                                                        "and (where known) names and units")
    p.add_argument("--out", help="ONNX file to write (default: the model, in place)")
    _add_common(p)
    p.set_defaults(func=cmd_envelope, outputs={"out": "file"}, inputs=("box",))


def _add_codegen_command(sub: Any) -> None:
    p = sub.add_parser("codegen", help="ONNX MLP -> dependency-free C99 controller directory")
    p.add_argument("onnx", help="ONNX model (feed-forward MLP)")
    p.add_argument("--out", required=True,
                   help="directory to write; an earlier codegen output there is replaced (atomically) only if it "
                        "holds nothing but the files its manifest.json lists, unchanged; otherwise refused")
    p.add_argument("--prefix", default="rpod_policy", help="C symbol prefix (default: %(default)s)")
    p.add_argument("--precision", choices=("float", "double", "int16"), default="float",
                   help="float, double, or int16 fixed point (integer arithmetic only; needs rpod.envelope; the "
                        "network must be an MLP: [flip] -> elementwise affine -> [clip] -> dense layers, each with "
                        "tanh, sigmoid, relu or leaky relu (the last layer also none) and a constant clip/min/max -> "
                        "[elementwise scale and shift] -> [clip]: an op outside that is refused, naming it and its "
                        "node; the manifest states certify/fixed_error's bound on |C - network| over the envelope, "
                        "and a network it cannot bound, e.g. a linear hidden layer, is refused) "
                        "(default: %(default)s)")
    p.add_argument("--rta", metavar="SCENARIO.toml",
                   help="add the run-time assurance layer (filter + backup, rpod.control.rta) for this scenario")
    p.add_argument("--rta-precision", choices=("float", "double"), default="float",
                   help="the RTA's arithmetic: float (binary32, default: single-precision FPUs) or double")
    _add_common(p)
    p.set_defaults(func=cmd_codegen, outputs={"out": "dir"}, inputs=("onnx",))


def _add_sil_command(sub: Any) -> None:
    p = sub.add_parser("sil", help="software in the loop: generated C vs Torch vs ONNX Runtime, closed loop, latency")
    p.add_argument("--policy", help="policy file, the Torch reference (default: "
                                    "the shipped models/apollo/policy.pt; with --onnx alone: none, the C is "
                                    "compared with ONNX Runtime on that model)")
    p.add_argument("--c-dir", required=True, help="generated C directory (`rpod codegen` output)")
    p.add_argument("--onnx", help="ONNX model to compare with (default: exported from --policy to a temp file)")
    p.add_argument("--env", metavar="ENV_ID", help="with --onnx and no --policy: also fly closed-loop episodes of "
                                                   "this Gymnasium environment with the C and with ONNX Runtime")
    p.add_argument("--episodes", type=int, help="closed-loop episodes with --env (default: 5)")
    p.add_argument("--runs", type=int, default=200,
                   help="closed-loop runs from the testing range (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--out", help="write report.md, sil.json and the figures here")
    _add_allow(p, scenario=False)
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_sil, outputs={"out": "dir"}, inputs=("policy", "onnx"))


def _add_faults_command(sub: Any) -> None:
    p = sub.add_parser("faults", help="fault-injection campaign: policy alone, policy + run-time assurance (generated "
                                      "C), backup alone, on defective policies, bit flips, sensor/actuator faults")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (default: the shipped one, "
                                                                 "models/apollo/policy.pt)")
    p.add_argument("--onnx", help="its ONNX model (default: exported from --policy to a temp file)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario with [constraints] and [rta] (default: the shipped configs/apollo.toml)")
    p.add_argument("--runs", type=int, default=1000, help="runs of the testing range per case (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--cases", help="comma-separated subset of the cases (default: all)")
    p.add_argument("--seu-variants", type=int, default=20, help="bit-flip variants compiled (default: %(default)s)")
    p.add_argument("--under-trained", metavar="POLICY",
                   help="an early checkpoint of the same training for the under_trained case (default: "
                        "the shipped models/apollo/under_trained.pt with the shipped policy; otherwise emulated)")
    p.add_argument("--out", default="build/faults",
                   help="folder for faults.md, faults.json, faults_modes.png (default: %(default)s)")
    _add_allow(p, modified_c=False)
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_faults, outputs={"out": "dir"}, inputs=("policy", "onnx", "config", "under_trained"))


def _add_rta_cost_command(sub: Any) -> None:
    p = sub.add_parser("rta-cost", help="cost of the generated RTA: host time vs the policy alone, instructions "
                                        "per call (callgrind) over Monte Carlo states and a fuzz corpus")
    p.add_argument("--c-dir", required=True, help="directory written by `rpod codegen --rta`")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario TOML (default: the shipped configs/apollo.toml)")
    p.add_argument("--runs", type=int, default=50, help="closed-loop runs for the states (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--corpus", help="a fuzz_rta corpus directory (c_runtime/fuzz/fuzz_rta.c) to count too")
    p.add_argument("--callgrind-states", type=int, default=1000, help="states per callgrind set (default: %(default)s)")
    _add_allow(p)
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_rta_cost, inputs=("config",))


def _add_rta_sound_command(sub: Any) -> None:
    p = sub.add_parser("rta-sound", help="soundness of the RTA's explicit recoverable set E by sampling: BACKUP "
                                         "mode flown on the plant from states of E under the recovery dispersions")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario TOML (default: the shipped configs/apollo.toml)")
    p.add_argument("--states", type=int, default=100_000, help="states of E to fly (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--nav-modes", default="white,bias,mixed",
                   help="navigation-error modes the runs cycle through (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_rta_sound, inputs=("config",))


def _add_certify_command(sub: Any) -> None:
    p = sub.add_parser("certify", help="sound bounds over the whole input envelope: layer bounds, C/Torch float "
                                       "error, sensitivity, VNN-LIB properties -> certificate.json in the C dir")
    p.add_argument("onnx", help="the ONNX model the C directory was generated from")
    p.add_argument("--c-dir", required=True, help="generated C directory (`rpod codegen` output); certificate.json "
                                                  "is written into it and listed in its manifest.json")
    p.add_argument("--box", metavar="FILE",
                   help='JSON {"lo": [...], "hi": [...]} (default: the model\'s rpod.envelope)')
    p.add_argument("--property", action="append", metavar="F.vnnlib", help="VNN-LIB property (repeatable)")
    p.add_argument("--workers", type=int, help="local processes (default: min(4, CPUs))")
    p.add_argument("--ray", metavar="ADDRESS", help="run the sub-boxes on a Ray cluster ('local': a local instance)")
    p.add_argument("--max-boxes", type=int, default=1024, help="branch-and-bound budget (default: %(default)s)")
    p.add_argument("--fp-boxes", type=int, default=CERTIFY_FP_BOXES,
                   help="further sub-boxes split where the certified |C - N| is largest (default: %(default)s)")
    p.add_argument("--int16-boxes", type=int, default=64,
                   help="sub-box budget of the |C - N| bound of an int16 directory (default: %(default)s)")
    p.add_argument("--samples", type=int, default=20000, help="sampled states (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled states (default: %(default)s)")
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_certify, outputs={"c_dir": "dir"}, inputs=("onnx", "box", "property"))


def _add_reach_command(sub: Any) -> None:
    p = sub.add_parser("reach", help="closed-loop reachability: from every state of an initial box the plant under "
                                     "the network (as the generated C computes it) stays safe for the horizon")
    p.add_argument("problem", help="problem TOML ([plant], [controller], [initial], steps, [[safe]])")
    p.add_argument("--out", help="write reach.png (the figure) and cells.npz (the proven cells) here")
    p.add_argument("--ray", metavar="ADDRESS", help="reach the cells on Ray (host:port, or 'local')")
    p.add_argument("--workers", type=int, default=2, help="local processes or Ray CPUs (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_reach, outputs={"out": "dir"}, inputs=("problem",))


def _add_pipeline_command(sub: Any) -> None:
    p = sub.add_parser("pipeline", help="the main job on the shipped policy: export, codegen, compile, certify, SIL, "
                                        "benchmark")
    p.add_argument("--out", default="build/", help="output root; results go to OUT/apollo/ (default: %(default)s)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY), help="policy file (default: the shipped one, "
                                                                 "models/apollo/policy.pt)")
    p.add_argument("--runs", type=int, default=200, help="closed-loop runs (default: %(default)s)")
    p.add_argument("--samples", type=int, default=10000, help="open-loop states (default: %(default)s)")
    p.add_argument("--latency-calls", type=int, default=100000, help="timed calls per path (default: %(default)s)")
    p.add_argument("--certify-boxes", type=int, default=1024,
                   help="the certificate's branch-and-bound sub-boxes of the envelope (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_pipeline, outputs={"out": "dir"}, inputs=("policy",))


def _add_pil_command(sub: Any) -> None:
    p = sub.add_parser("pil", help="processor in the loop: the generated C on emulated Cortex-M (QEMU) flies "
                                   "docking runs; bit identity, instructions, stack, sizes")
    p.add_argument("--target", action="append", choices=("cortex-m7", "cortex-m4f", "cortex-m3"),
                   help="target (repeat for several; default: cortex-m7)")
    p.add_argument("--c-dir", default="build/apollo/c", help="generated C directory (default: %(default)s)")
    p.add_argument("--runs", type=int, default=20, help="docking runs from the testing range (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--out", help="write pil.json and pil.md (the per-target table) here")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario the policy flies (default: the shipped configs/apollo.toml)")
    p.add_argument("--rta", action="store_true",
                   help="fly policy + run-time assurance (<prefix>_rta_step; a directory from `rpod codegen --rta`)")
    p.add_argument("--open-loop", type=int, metavar="N",
                   help="no docking runs: N inputs of the C's envelope box (inside, faces, corners, outside; [-1, 1] "
                        "per input without one) and non-finite ones, for any controller (e.g. a foreign model)")
    _add_allow(p)
    _add_build_dir(p)
    _add_common(p)
    p.set_defaults(func=cmd_pil, outputs={"out": "dir"}, inputs=("config",))


def _add_report_command(sub: Any) -> None:
    p = sub.add_parser("report", help="the paper's results section regenerated: tables beside the paper's, figures")
    p.add_argument("--policy", default=str(DEFAULT_POLICY),
                   help="policy file (default: the shipped one, models/apollo/policy.pt)")
    p.add_argument("--out", default="build/report", help="output folder (default: %(default)s)")
    p.add_argument("--runs", type=int, default=1000,
                   help="Monte Carlo runs of the testing range (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2026, help="seed of the random draws (default: %(default)s)")
    p.add_argument("--optimal-dir", default="build/optimal",
                   help="folder with `rpod optimal --json` results reward.json / effort.json (default: %(default)s)")
    _add_common(p)
    p.set_defaults(func=cmd_report, outputs={"out": "dir"}, inputs=("policy",))


def _add_optimal_command(sub: Any) -> None:
    p = sub.add_parser("optimal", help="fixed-final-time optimal control on the nominal case (the paper's "
                                       "GPOPS-II comparison), by single shooting with SLSQP")
    p.add_argument("--case", default="nominal", help="initial state (only the paper's case: %(default)s)")
    p.add_argument("--objective", choices=("reward", "effort"), default="reward",
                   help="reward: the RL shaping terms; effort: sum |u| dt (default: %(default)s)")
    p.add_argument("--tf", type=float, default=105.0, help="final time in s (default: %(default)s)")
    p.add_argument("--max-iter", type=int, default=200, help="SLSQP iterations at most (default: %(default)s)")
    p.add_argument("--save", metavar="TRAJ.npz", help="save states and actions")
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="scenario TOML (default: the shipped configs/apollo.toml)")
    _add_common(p)
    p.set_defaults(func=cmd_optimal, outputs={"save": "file"}, inputs=("config",))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="rpod",
        description="Learned 6-DOF docking controllers: train (PPO), export (ONNX), codegen (C99), "
                    "SIL-verify and benchmark.")
    from rpod import __version__

    ap.add_argument("--version", action="version", version=f"rpod {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # one function per subcommand, in the order `rpod --help` lists them
    _add_train_command(sub)
    _add_ship_command(sub)
    _add_mc_command(sub)
    _add_export_command(sub)
    _add_envelope_command(sub)
    _add_codegen_command(sub)
    _add_sil_command(sub)
    _add_faults_command(sub)
    _add_rta_cost_command(sub)
    _add_rta_sound_command(sub)
    _add_certify_command(sub)
    _add_reach_command(sub)
    _add_pipeline_command(sub)
    _add_pil_command(sub)
    _add_report_command(sub)
    _add_optimal_command(sub)
    return ap


# ---------------------------------------------------------------------------- main
def check_arguments(args: argparse.Namespace) -> None:
    """What every command checks before it starts work: each output path (`--json` and the command's
    declared `outputs`) can be written as the kind it is (rpod.common.fileio.check_output_path) and is none of the
    command's input files; `--seed` is a non-negative integer."""
    from rpod.common.errors import InputError
    from rpod.common.fileio import check_output_path

    seed = getattr(args, "seed", None)
    if seed is not None and seed < 0:
        raise InputError(f"--seed must be a non-negative integer, got {seed}")
    inputs: list[str] = []  # an input option may be repeatable (a list of files)
    for dest in getattr(args, "inputs", ()):
        value = getattr(args, dest, None)
        if value:
            inputs.extend(value if isinstance(value, list) else [value])
    outputs = {**getattr(args, "outputs", {}), "json": "file", "build_dir": "dir"}
    for dest, kind in outputs.items():
        path = getattr(args, dest, None)
        if path is not None:
            check_output_path(path, kind, "--" + dest.replace("_", "-"), tuple(inputs))


def main(argv: list[str] | None = None) -> int:
    from rpod.common.errors import RpodError

    args = build_parser().parse_args(argv)
    try:
        check_arguments(args)
        if getattr(args, "build_dir", None):  # rpod.sil.cbuild's cache, for this process and its workers
            import os

            os.environ["RPOD_CACHE_DIR"] = str(args.build_dir)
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
    except KeyboardInterrupt as exc:  # from rpod.train.ppo: TrainingStopped, with its signal
        import signal

        signum = int(getattr(exc, "signum", signal.SIGINT))
        hint = (f"; continue with `rpod train --config {args.config} --out {args.out} --resume`"
                if args.command == "train" else "")
        print(f"rpod {args.command}: interrupted ({signal.Signals(signum).name}){hint}", file=sys.stderr)
        return 128 + signum
    if args.json:
        from rpod.common.fileio import write_json

        write_json(args.json, result)
    if isinstance(result, dict) and result.get("pass") is False:
        return 1
    return 0


if __name__ == "__main__":  # `python -m rpod.cli`, the same as `python -m rpod`
    sys.exit(main())
