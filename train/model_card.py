"""`rpod ship`: copy a run's best policy into models/<name>/ with its curves and a model card.

The card records how the policy was trained (command, config, seed, env steps, wall time, machine) and
what it does: the Monte Carlo table on the testing range (1000 runs, seed 2026), the edge cases and the
training range, beside the paper's numbers and the classical baseline's on the same initial conditions.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from rpod.common.errors import InputError
from rpod.common.fileio import atomic_output, output_dir, write_json, write_text_atomic
from rpod.scenario.paper import MONTE_CARLO, TRAINING
from rpod.sim.evaluation import EVALUATIONS, evaluate_policy
from rpod.sim.montecarlo import TABLE_ROWS, format_table, format_value, summarize
from rpod.train.checkpoint import load_policy
from rpod.train.curves import copy_learning_curves
from rpod.train.policy import TorchPolicyController
from rpod.train.population import ship_source


def evaluate(policy: str | Path, progress: bool = False) -> dict:
    """The card's results: rpod.sim.evaluation.evaluate_policy over EVALUATIONS, summarised per range."""
    ctrl = TorchPolicyController(policy)
    return {rng: e.summary(ctrl.sc) for rng, e in evaluate_policy(ctrl, ctrl.sc, EVALUATIONS, progress).items()}


def _curve_row(history: list[dict], best_update: int) -> dict:
    for h in history:
        if h["update"] == best_update:
            return h
    return {}


HISTORY_DIR = "history"
# (range, runs, seed) on which a replaced policy is re-measured with the new policy's scenario
REMEASURE = ("test", 1000, 2026)


def same_policy(a: Path, b: Path) -> bool:
    """True if two policy files hold the same network and input scaling bit for bit (a run re-trained from
    its command: only the file's metadata, such as the wall time, differs)."""
    pa, pb = load_policy(a), load_policy(b)
    same = lambda x, y: x.dtype == y.dtype and x.shape == y.shape and bool((x == y).all())  # noqa: E731
    return (pa.actor_state.keys() == pb.actor_state.keys()
            and all(same(pa.actor_state[k], pb.actor_state[k]) for k in pa.actor_state)
            and same(pa.obs_mean, pb.obs_mean) and same(pa.obs_std, pb.obs_std) and pa.obs_clip == pb.obs_clip
            and same(pa.action_limit, pb.action_limit) and pa.scenario_hash == pb.scenario_hash)


def archive_previous(out: Path, new_sha256: str, new_policy: Path | None = None) -> None:
    """If `out` holds the card of another policy, keep it: its results.json, MODEL_CARD.md and policy.pt
    are copied to out/history/<sha256[:12]>/ (listed, oldest first, in out/history/index.json). Nothing
    happens when the card already describes the new file (re-shipping) or the new file holds the same
    weights (`same_policy`: the shipped policy re-trained from its command)."""
    card = out / "results.json"
    if not card.exists():
        return
    old = json.loads(card.read_text())
    if old["sha256"] == new_sha256:
        return
    if new_policy is not None and (out / "policy.pt").exists() and same_policy(out / "policy.pt", new_policy):
        return
    dest = out / HISTORY_DIR / old["sha256"][:12]
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("results.json", "MODEL_CARD.md", "policy.pt"):
        if (out / name).exists():
            shutil.copyfile(out / name, dest / name)
    index = out / HISTORY_DIR / "index.json"
    order = json.loads(index.read_text()) if index.exists() else []
    if dest.name not in order:
        write_json(index, order + [dest.name])


def _remeasure(old_policy: Path, new_policy: Path, progress: bool) -> dict:
    """The old policy flown on REMEASURE with the new policy's scenario (same scenario hash required)."""
    sc = TorchPolicyController(new_policy).sc
    rng, runs, seed = REMEASURE
    ctrl = TorchPolicyController(old_policy, sc)
    res = evaluate_policy(ctrl, sc, ((rng, runs, seed),), progress)[rng]
    return {"range": rng, "runs": runs, "seed": seed, "policy": summarize(res.policy, sc)}


def collect_history(out: Path, new_policy: Path, progress: bool = False) -> list[dict]:
    """One compact entry per archived card (oldest first): what it was and what it measured, as shipped and
    re-measured on the testing range under the current policy's scenario, so that constraints it was never
    scored on are measured too (computed once, cached in history/<sha>/remeasured.json)."""
    index = out / HISTORY_DIR / "index.json"
    entries = []
    for tag in (json.loads(index.read_text()) if index.exists() else []):
        d = out / HISTORY_DIR / tag / "results.json"
        old = json.loads(d.read_text())
        again = d.parent / "remeasured.json"
        stale = again.exists() and any(k not in json.loads(again.read_text())["policy"] for k, _, _ in TABLE_ROWS)
        if (stale or not again.exists()) and (d.parent / "policy.pt").exists():  # stale: written before a row existed
            write_json(again, _remeasure(d.parent / "policy.pt", new_policy, progress))
        entries.append({
            "sha256": old["sha256"], "folder": str(d.parent.relative_to(out)), "command": old["command"],
            "selected_env_steps": old["selected_env_steps"], "run_wall_time_s": old["run_wall_time_s"],
            "train_config": old["train_config"], "scenario_hash": old["scenario_hash"],
            "as_shipped": {k: old["results"][k]["policy"] for k in ("test", "edge", "train")},
            "remeasured": json.loads(again.read_text()) if again.exists() else None,
        })
    return entries


def write_model_card(run_dir: str | Path, out_dir: str | Path, config: str = "configs/apollo.toml",
                     progress: bool = False, force: bool = False) -> dict:
    """Evaluate the run's best policy, then write it, its curves, results.json and MODEL_CARD.md to out_dir.
    A folder that already holds a policy is replaced only with `force`, and the replaced policy's card,
    results and file move to out_dir/history/; the result's "warnings" say when the policy does not dock
    every run of a range. A population folder (`rpod train --seeds`) ships its selected member
    (rpod.train.population.ship_source)."""
    run_dir, population = ship_source(run_dir)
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
        "command": _train_command(config, run_dir, meta.get("seed"), train_cfg, final.get("env_steps")),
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
    if population is not None:
        info["population"] = population
    if (run / "imitation.json").exists():
        info["imitation"] = json.loads((run / "imitation.json").read_text())
    info["warnings"] = dock_warnings(results)
    with output_dir(out):
        archive_previous(out, bundle.sha256, src)  # only now: nothing moves if the evaluation fails
        info["history"] = collect_history(out, src, progress)  # the new file: out/policy.pt is still the old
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


def _train_command(config: str, run_dir: str | Path, seed: object, train_cfg: dict, run_steps: int | None) -> str:
    """The command that reproduces the run; with --total-steps when the run did not stop where [train]
    total_steps would (stopped early, or resumed with --resume --total-steps to train longer). Runs with the
    same config and seed make the same updates; each tests the edge cases after its own last update."""
    cmd = f"rpod train --config {config} --out {run_dir} --seed {seed}"
    batch = train_cfg.get("num_envs", 0) * train_cfg.get("rollout_steps", 0)
    if run_steps and batch and run_steps != (train_cfg.get("total_steps", 0) // batch) * batch:
        cmd += f" --total-steps {run_steps}"
    return cmd


def _warm_start_lines(info: dict) -> list[str]:
    """The card's line on the warm start by imitation (rpod.train.imitation), when the run had one."""
    im = info.get("imitation")
    if not im or not im.get("iterations"):
        return []
    last = im["iterations"][-1]
    noise = float(info.get("train_config", {}).get("imitation_nav_noise", 0.0))
    seen = (f" (the actor on measured states: {noise:g} x the [dispersions] navigation errors, the expert on "
            "the true ones)" if noise > 0 else "")
    return [f"- Warm start: DAgger of the `{im['expert']}` controller into the actor{seen}, {last['iteration']} "
            f"iterations after the expert's own rollout, {last['samples']:,} labelled states, final mean squared error "
            f"{last['mse']:.2e} (rms {100 * last['mse'] ** 0.5:.1f} % of the actuator limits), "
            f"{last['wall_time_s']:.0f} s; then PPO (update 0 is the warm start itself)."]


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "-"


def render_card(info: dict) -> str:
    r = info["results"]
    t = r["test"]
    steps_sel = info["selected_env_steps"] or 0
    lines = [
        f"# Model card: `{Path(info['policy']).name}` — Apollo transposition and docking",
        "",
        f"A {'warm-started ' if info.get('imitation') else ''}PPO docking policy for the paper's Apollo CSM/LM "
        "scenario (Oestreich, Linares, Gondhalekar), trained",
        "with `rpod train` on one 2-core CPU machine. It maps the 13-dim SI state to force and torque in the LM",
        "frame; `rpod export` / `rpod codegen` turn it into ONNX and C99.",
        "",
        "## Training",
        "",
        f"- Command: `{info['command']}` (the `[train]` table of the config; seed {info['seed']}).",
        f"- Selected policy (most of the 128 edge cases docked, then fewest collisions, then the higher score): update "
        f"{info['selected_update']}, **{steps_sel:,} env steps**, {_num(info['selected_wall_time_s'], '.0f')} s of "
        "training "
        f"wall time; edge test at selection: {info['edge_test_at_selection']}.",
        *([f"- Population: seeds {info['population']['seeds']}; seed {info['population']['selected_seed']} selected by "
           "the same rule on each member's best edge test (edge tests: " +
           ", ".join(f"seed {k}: {v['docks']} docks, {v['collided']} collisions, {v['violated']} violating"
                     for k, v in info['population']['members'].items()) + ")."] if info.get("population") else []),
        *_warm_start_lines(info),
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
              *_history_lines(info, t["policy"]),
              "## Limits", "",
              "- Validated on the paper's testing and training ranges with nominal dynamics (no noise, no",
              "  disturbances, perfect state knowledge, continuous thrust); the exported controller flags inputs",
              "  outside the envelope it was validated on.",
              "- Docking accuracy comes from the docking bonus; cross-track errors and the final attitude error",
              "  sit inside the gates but not at zero (as in the paper).", ""]
    return "\n".join(lines)


def _mean(s: dict, key: str) -> str:
    return format_value(s[key]["mean"]) if key in s else "not measured"  # a row added after the file was shipped


def _violations(s: dict | None, name: str) -> str:
    if s is None or "constraints" not in s:
        return "not measured"
    c = s["constraints"][name]
    worst = "" if c["worst_margin"] is None else f" (worst {c['worst_margin']:.3g} {c['units']})"
    return f"{c['runs_violated']}/{s['runs']}{worst}"


def _history_lines(info: dict, now: dict) -> list[str]:
    """The card's history: each replaced policy beside this one, on the testing range (1000 runs, seed 2026)
    as shipped and re-measured under this policy's scenario (its constraints), with edge and training counts."""
    hist = info.get("history") or []
    if not hist:
        return []
    from rpod.dynamics.constraints import NAMES

    lines = ["## History", "",
             "Policies this one replaced (their files and cards: `history/<sha>/`). Testing range, 1000 runs, seed",
             "2026, means; \"re-measured\": the old file flown again with this card's scenario, whose path",
             "constraints it was not trained on.", ""]
    head = "| quantity | this policy |"
    sep = "|---|---|"
    cols = []
    for h in hist:
        tag = h["sha256"][:12]
        cols.append((h["as_shipped"]["test"], (h["remeasured"] or {}).get("policy")))
        head += f" `{tag}` as shipped | `{tag}` re-measured |"
        sep += "---|---|"
    lines += [head, sep]

    def row(label: str, fmt) -> None:
        cells = [fmt(now)] + [c for a, b in cols for c in (fmt(a), fmt(b) if b is not None else "-")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    row("docked", lambda s: f"{s['docked']}/{s['runs']}")
    row("collisions", lambda s: str(s["collided"]))
    for name in NAMES[1:]:
        row(f"{name} violated (runs)", lambda s, n=name: _violations(s, n))
    for key, label, unit in TABLE_ROWS:
        row(f"{label} ({unit})", lambda s, k=key: _mean(s, k))
    lines.append("")
    for h in hist:
        sh = h["as_shipped"]
        lines += [f"- `{h['sha256'][:12]}`: `{h['command']}`, selected at {h['selected_env_steps']:,} env steps, "
                  f"run {h['run_wall_time_s']:.0f} s wall time; edge {sh['edge']['docked']}/{sh['edge']['runs']}, "
                  f"training range {sh['train']['docked']}/{sh['train']['runs']} docked "
                  f"({sh['train']['collided']} collisions); card: `{h['folder']}/MODEL_CARD.md`."]
    lines.append("")
    return lines


def ship_summary(info: dict) -> str:
    t = info["results"]["test"]["policy"]
    e = info["results"]["edge"]["policy"]
    return (f"shipped {info['policy']}: test {t['docked']}/{t['runs']} docked, {t['collided']} collisions; "
            f"edge {e['docked']}/128; selected at {info['selected_env_steps']:,} env steps")


__all__ = ["write_model_card", "evaluate", "ship_summary"]
