"""`rpod ship`: copy a run's best policy into models/<name>/ with its curves and a model card.

The card records how the policy was trained (command, config, seed, env steps, wall time, machine) and
what it does: the Monte Carlo table on the testing range (1000 runs, seed 2026), the edge cases and the
training range, beside the paper's numbers and the classical baseline's on the same initial conditions.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from rpod.evaluation import EVALUATIONS, evaluate_policy
from rpod.errors import InputError
from rpod.fileio import atomic_output, output_dir, write_text_atomic
from rpod.montecarlo import format_table
from rpod.paper import MONTE_CARLO, TRAINING
from rpod.train.checkpoint import load_policy
from rpod.train.curves import copy_learning_curves
from rpod.train.policy import TorchPolicyController


def evaluate(policy: str | Path, progress: bool = False) -> dict:
    """The card's results: rpod.evaluation.evaluate_policy over EVALUATIONS, summarised per range."""
    ctrl = TorchPolicyController(policy)
    return {rng: e.summary(ctrl.sc) for rng, e in evaluate_policy(ctrl, ctrl.sc, EVALUATIONS, progress).items()}


def _curve_row(history: list[dict], best_update: int) -> dict:
    for h in history:
        if h["update"] == best_update:
            return h
    return {}


def write_model_card(run_dir: str | Path, out_dir: str | Path, config: str = "configs/apollo.toml",
                     progress: bool = False, force: bool = False) -> dict:
    """Evaluate the run's best policy, then write it, its curves, results.json and MODEL_CARD.md to out_dir.
    A folder that already holds a policy is replaced only with `force`; the result's "warnings" say when the
    policy does not dock every run of a range."""
    run = Path(run_dir)
    out = Path(out_dir)
    src = run / "policy.pt"
    if out.exists() and run.exists() and out.resolve() == run.resolve():
        raise InputError(f"--out {out} is the run folder itself: ship into another folder")
    if (out / "policy.pt").exists() and not force:
        raise InputError(f"--out {out} already holds a policy ({out / 'policy.pt'}): pass --force to replace it, "
                         f"or choose another --out")
    bundle = load_policy(src)
    history = json.loads((run / "history.json").read_text()) if (run / "history.json").exists() else []
    final = history[-1] if history else {}
    meta = bundle.meta
    results = evaluate(src, progress=progress)  # the same file, before anything is written
    train_cfg = meta.get("train_config", {})
    info = {
        "policy": str(out / "policy.pt"),
        "sha256": bundle.sha256,
        "scenario": bundle.scenario_name,
        "scenario_hash": bundle.scenario_hash,
        "command": f"rpod train --config {config} --out {run_dir} --seed {meta.get('seed')}",
        "seed": meta.get("seed"),
        "selected_update": meta.get("updates"),
        "selected_env_steps": meta.get("env_steps"),
        "selected_wall_time_s": meta.get("wall_time_s"),
        "run_env_steps": final.get("env_steps"),
        "run_wall_time_s": final.get("wall_time_s"),
        "run_episodes": final.get("episodes"),
        "edge_test_at_selection": meta.get("edge_test"),
        "machine": meta.get("machine"),  # the training machine, as recorded in the policy file
        "torch": meta.get("torch"),
        "git_commit": meta.get("git_commit"),
        "train_config": train_cfg,
        "results": results,
    }
    info["warnings"] = dock_warnings(results)
    with output_dir(out):
        with atomic_output(out / "policy.pt") as tmp:
            shutil.copyfile(src, tmp)
        copy_learning_curves(run, out)
        write_text_atomic(out / "results.json", json.dumps(info, indent=2, sort_keys=True) + "\n")
        write_text_atomic(out / "MODEL_CARD.md", render_card(info))
    return info


def dock_warnings(results: dict) -> list[str]:
    """One line per range where the policy does not dock every run (what `rpod ship` warns about)."""
    out = []
    for name, e in results.items():
        p = e["policy"]
        if p["docked"] < p["runs"]:
            out.append(f"the policy docks only {p['docked']}/{p['runs']} runs of the {name} range")
    return out


def _num(v: float | None, spec: str) -> str:
    """A number of the card, or "unknown" (a run stopped before its first history.json has no totals)."""
    return "unknown" if v is None else format(v, spec)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "-"


def render_card(info: dict) -> str:
    r = info["results"]
    t = r["test"]
    steps_sel = info["selected_env_steps"] or 0
    lines = [
        f"# Model card: `{Path(info['policy']).name}` — Apollo transposition and docking",
        "",
        "A PPO docking policy for the paper's Apollo CSM/LM scenario (Oestreich, Linares, Gondhalekar), trained",
        "with `rpod train` on one 2-core CPU machine. It maps the 13-dim SI state to force and torque in the LM",
        "frame; `rpod export` / `rpod codegen` turn it into ONNX and C99.",
        "",
        "## Training",
        "",
        f"- Command: `{info['command']}` (the `[train]` table of the config; seed {info['seed']}).",
        f"- Selected policy (most of the 128 edge cases docked, then fewest collisions, then the higher score): update "
        f"{info['selected_update']}, **{steps_sel:,} env steps**, {_num(info['selected_wall_time_s'], '.0f')} s of training "
        f"wall time; edge test at selection: {info['edge_test_at_selection']}.",
        f"- Whole run: {_num(info['run_env_steps'], ',')} env steps, {_num(info['run_episodes'], ',')} episodes, "
        f"{_num(info['run_wall_time_s'], '.0f')} s wall time (the paper: {TRAINING['episodes']:,} episodes, "
        f"≈ {TRAINING['env_steps_approx'] / 1e6:.0f} M steps, on a cluster).",
        f"- Machine: {info['machine']}; torch {info['torch']}; commit {info['git_commit']}.",
        f"- Scenario `{info['scenario']}`, hash `{info['scenario_hash']}`; file sha256 `{info['sha256']}`.",
        "- Hyper-parameters: " + ", ".join(f"{k}={v}" for k, v in sorted(info["train_config"].items())) + ".",
        "",
        "Training curves (like the paper's two learning figures): `learning_scores.png`, `learning_kl.png`.",
        "",
        "## Monte Carlo results",
        "",
        "Deterministic mean action, test episodes of 250 s, `rpod mc --controller torch --policy "
        "models/apollo/policy.pt --range R --runs N --seed S`. The baseline (LQR translation + quaternion PD,",
        "`--controller baseline`) flies the same initial conditions.",
        "",
        "| range (runs, seed) | policy docked | policy collisions | baseline docked | baseline collisions |",
        "|---|---|---|---|---|",
    ]
    for name in ("test", "edge", "train"):
        e = r[name]
        p, b = e["policy"], e["baseline"]
        lines.append(f"| {name} ({e['runs']}, {e['seed']}) | {p['docked']}/{p['runs']} | {p['collided']} | "
                     f"{b['docked']}/{b['runs']} | {b['collided']} |")
    lines += ["", "### Testing range, 1000 runs, seed 2026 — policy, with the paper's Table beside it", "",
              format_table(t["policy"], MONTE_CARLO), "",
              "### Same runs — classical baseline", "", format_table(t["baseline"], MONTE_CARLO), "",
              "### Expenditure against the paper and the baseline (testing range, means)", "",
              "| | policy | baseline | paper | policy / paper | policy / baseline |", "|---|---|---|---|---|---|"]
    for key, label in (("thrust_Ns", "thrust (N·s)"), ("torque_Nms", "torque (N·m·s)"), ("time_s", "time (s)")):
        pv, bv, ppv = t["policy"][key]["mean"], t["baseline"][key]["mean"], MONTE_CARLO[key]["mean"]
        lines.append(f"| {label} | {pv:,.1f} | {bv:,.1f} | {ppv:,.1f} | {_ratio(pv, ppv)} | {_ratio(pv, bv)} |")
    lines += ["", "### Training range, 1000 runs, seed 2026 — policy", "", format_table(r["train"]["policy"]), "",
              "## Limits", "",
              "- Validated on the paper's testing and training ranges with nominal dynamics (no noise, no",
              "  disturbances, perfect state knowledge, continuous thrust); the exported controller flags inputs",
              "  outside the envelope it was validated on.",
              "- Docking accuracy comes from the docking bonus; cross-track errors and the final attitude error",
              "  sit inside the gates but not at zero (as in the paper).", ""]
    return "\n".join(lines)


def ship_summary(info: dict) -> str:
    t = info["results"]["test"]["policy"]
    e = info["results"]["edge"]["policy"]
    return (f"shipped {info['policy']}: test {t['docked']}/{t['runs']} docked, {t['collided']} collisions; "
            f"edge {e['docked']}/128; selected at {info['selected_env_steps']:,} env steps")


__all__ = ["write_model_card", "evaluate", "ship_summary"]
