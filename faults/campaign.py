"""Fault-injection campaign for the run-time assurance: `rpod faults`.

Every case flies the same initial states (testing range) with three controllers on the same faults:
the policy alone (generated C), the policy + RTA (the generated C RTA around it) and the backup alone
(the generated C backup). Constraint margins, collisions and docking are measured on the TRUE state (and
the applied, saturated command for the plume), whatever the controller measured. A non-finite command is
applied as zero (the actuator driver refuses it) for every controller alike.

Cases and their parameters ([ours] unless stated):

* nominal: no fault.
* sign_flip: the output layer's weights and bias negated (patched in the ONNX model, then generated).
* random_weights: every actor layer re-initialised (PyTorch's default U(-1/sqrt(fan_in), +1/sqrt(fan_in)), seeded).
* under_trained: an early checkpoint of the same training (`under_trained_onnx`; for the shipped policy
  models/apollo/under_trained.pt, the recipe's policy after a few updates); without one, emulated as the
  midpoint of the random initialisation above and the trained weights (W = (W_init + W_trained) / 2).
* seu: single-event upset, one random bit of one random literal of one dense weight array of the generated
  policy .c flipped (a redraw when the flip gives Inf/NaN); `seu_variants` compiled variants, run i flies
  variant i mod variants.
* sensor_nan: from a random step in [20, 120), 5 periods in which 1-3 random state components read NaN
  (odd runs) or +-Inf (even runs).
* sensor_frozen: from a random step in [20, 120), the measurement stays at that step's value for 15 periods.
* sensor_bias: from a random step in [20, 120) on, the measured position carries a 0.1 m bias in a random
  direction (undetectable from the state alone).
* actuator_50: one force axis (random per run, in I) delivers 50 % of the command.
* dispersions: the scenario's [dispersions]: per run, mass x U[mass_scale], inertia D^1/2 J D^1/2 with
  D = diag U[inertia_scale], the force rotated by thrust_misalignment_deg about a random axis, and navigation
  noise on every measurement (Gaussian, 1-sigma nav_position_m, nav_velocity_m_s, nav_attitude_deg and
  nav_rate_deg_s per axis); for apollo.toml 0.95-1.05, 0.9-1.1, 0.5 deg, 1 cm, 1 mm/s, 0.05 deg, 0.005 deg/s.

Every case flies the core plant (rpod.dynamics.plant.step) with its per-run parameters (PlantParams).
"""

from __future__ import annotations

import math
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rpod.common.errors import InputError
from rpod.common.fileio import write_json
from rpod.common.records import Record, json_optional
from rpod.control.rta import MODE_BACKUP, MODE_FILTERED
from rpod.dynamics.constraints import NAMES as CONSTRAINTS
from rpod.dynamics.constraints import margins as constraint_margins
from rpod.dynamics.initial import initial_states
from rpod.dynamics.plant import PlantParams, collided, docked, measured, saturate, step
from rpod.scenario.config import Dispersions, Scenario, load_scenario
from rpod.sil.rta_c import CRta

CASES = ("nominal", "sign_flip", "random_weights", "under_trained", "seu", "sensor_nan", "sensor_frozen",
         "sensor_bias", "actuator_50", "dispersions")
CONTROLLERS = ("policy", "policy+rta", "backup")
POLICY_CASES = {"sign_flip", "random_weights", "under_trained"}
_FAULT_START = (20, 120)


# ------------------------------------------------------------------------------------------ policy variants
def _actor_inits(model) -> dict:
    from onnx import numpy_helper

    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer if i.name.startswith("actor.")}


def defective_onnx(onnx_path: Path, case: str, out: Path, seed: int) -> Path:
    """A copy of the policy's ONNX model with the case's defect in its actor weights."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(onnx_path))
    inits = _actor_inits(m)
    rng = np.random.default_rng(seed)
    new = {}
    layers = sorted({k.rsplit(".", 1)[0] for k in inits}, key=lambda s: int(s.split(".")[1]))
    if case == "sign_flip":
        last = layers[-1]
        new = {f"{last}.weight": -inits[f"{last}.weight"], f"{last}.bias": -inits[f"{last}.bias"]}
    else:
        for layer in layers:
            w = inits[f"{layer}.weight"]
            bound = 1.0 / math.sqrt(w.shape[1])
            for k in ("weight", "bias"):
                a = inits[f"{layer}.{k}"]
                r = rng.uniform(-bound, bound, a.shape).astype(a.dtype)
                new[f"{layer}.{k}"] = r if case == "random_weights" else (0.5 * (r + a)).astype(a.dtype)
    for init in m.graph.initializer:
        if init.name in new:
            init.CopyFrom(numpy_helper.from_array(new[init.name], init.name))
    onnx.save(m, str(out))
    return out


_LIT = re.compile(r"-?\d\.\d+e[+-]\d+f")


def seu_variant(c_src: str, rng: np.random.Generator) -> tuple[str, dict]:
    """The policy source with one bit flipped in one literal of a dense weight array (k_l<n>_w)."""
    blocks = [(m.start(), m.end()) for m in re.finditer(r"static const float k_l\d+_w\[[^;]*?;", c_src, re.S)]
    if not blocks:
        raise InputError("no dense weight arrays (k_l<n>_w) in the generated policy source")
    while True:
        b0, b1 = blocks[int(rng.integers(len(blocks)))]
        lits = list(_LIT.finditer(c_src, b0, b1))
        lit = lits[int(rng.integers(len(lits)))]
        v = np.float32(float(lit.group(0)[:-1]))
        bit = int(rng.integers(32))
        u = struct.unpack("<I", struct.pack("<f", float(v)))[0] ^ (1 << bit)
        nv = struct.unpack("<f", struct.pack("<I", u))[0]
        if math.isfinite(nv):
            break
    text = f"{nv:.9e}f"
    array = re.match(r"static const float (k_l\d+_w)", c_src[b0:b1])
    if array is None:
        raise InputError(f"bit flip: no `static const float k_l<N>_w` array at offset {b0} of the generated C")
    info = {"array": array.group(1), "bit": bit,
            "old": float(v), "new": float(nv)}
    return c_src[:lit.start()] + text + c_src[lit.end():], info


# ------------------------------------------------------------------------------------------ dispersions
def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ------------------------------------------------------------------------------------------ a case
@dataclass
class Case:
    name: str
    plant: PlantParams
    measure: Callable[[int, np.ndarray, np.ndarray], np.ndarray]   # (t, idx, x_true) -> measured
    controllers: list = field(default_factory=list)                 # CRta per variant
    variant_of_run: np.ndarray | None = None
    notes: str = ""


def _dispersions(sc: Scenario) -> Dispersions:
    if sc.dispersions is None:
        raise InputError(f"scenario '{sc.name}' ({sc.path}) has no [dispersions] table: the dispersions case "
                         "flies its ranges")
    return sc.dispersions


def make_measure(case: str, n: int, rng: np.random.Generator, sc: Scenario) -> Callable:
    start = rng.integers(*_FAULT_START, n)
    if case == "sensor_nan":
        comps = [rng.choice(13, int(rng.integers(1, 4)), replace=False) for _ in range(n)]
        bad = np.where(np.arange(n) % 2 == 1, np.nan, np.inf) * np.where(rng.random(n) < 0.5, 1.0, -1.0)

        def measure(t, idx, x):
            y = x.copy()
            for k, i in enumerate(idx):
                if start[i] <= t < start[i] + 5:
                    y[k, comps[i]] = bad[i]
            return y
        return measure
    if case == "sensor_frozen":
        held = np.full((n, 13), np.nan)

        def measure(t, idx, x):
            y = x.copy()
            for k, i in enumerate(idx):
                if t == start[i]:
                    held[i] = x[k]
                if start[i] <= t < start[i] + 15:
                    y[k] = held[i]
            return y
        return measure
    if case == "sensor_bias":
        d = rng.normal(size=(n, 3))
        bias = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)

        def measure(t, idx, x):
            y = x.copy()
            on = t >= start[idx]
            y[on, 0:3] += bias[idx[on]]
            return y
        return measure
    if case == "dispersions":
        dp = _dispersions(sc)
        return lambda t, idx, x: measured(x, dp, rng)
    return lambda t, idx, x: x


def make_plant(case: str, n: int, rng: np.random.Generator, sc: Scenario) -> PlantParams:
    """The case's per-run plant parameters (the scenario's where the case changes nothing)."""
    if case == "actuator_50":
        g = np.ones((n, 3))
        g[np.arange(n), rng.integers(0, 3, n)] = 0.5
        return PlantParams(thrust_gain=g)
    if case == "dispersions":
        dp = _dispersions(sc)
        mass = sc.mass * rng.uniform(*dp.mass_scale, n)
        J = np.asarray(sc.inertia)
        inertia = np.empty((n, 3, 3))
        for i in range(n):
            s = np.sqrt(rng.uniform(*dp.inertia_scale, 3))
            inertia[i] = (s[:, None] * J) * s[None, :]
        misalign = np.stack([_rotation(rng.normal(size=3), math.radians(dp.thrust_misalignment_deg)) for _ in range(n)])
        return PlantParams(mass=mass, inertia=inertia, inertia_inv=np.linalg.inv(inertia), misalignment=misalign)
    return PlantParams()


# ------------------------------------------------------------------------------------------ flying
def fly(kind: str, case: Case, x0: np.ndarray, sc: Scenario, steps: int, trace: int = 0) -> dict:
    """Fly one controller kind through one case; per-run outcome and RTA counters (+ traces of the first runs)."""
    n = len(x0)
    x = x0.copy()
    alive = np.ones(n, bool)
    dock = np.zeros(n, bool)
    hit = np.zeros(n, bool)
    worst = {k: np.full(n, np.inf) for k in CONSTRAINTS}
    filtered = np.zeros(n, np.int64)
    backup_steps = np.zeros(n, np.int64)
    switches = np.zeros(n, np.int64)
    flown = np.zeros(n, np.int64)
    prev_mode = np.zeros(n, np.int64)
    var = case.variant_of_run if case.variant_of_run is not None else np.zeros(n, np.int64)
    for c in case.controllers:
        c.reset(n)
    tr = {"mode": np.full((trace, steps), -1), "d": np.full((trace, steps), np.nan)}
    m0 = constraint_margins(x, np.zeros((n, 6)), sc)
    for k in ("collision", "speed", "corridor", "fov"):
        worst[k] = np.minimum(worst[k], m0[k])
    for t in range(steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        y = case.measure(t, idx, x[idx])
        u = np.zeros((idx.size, 6))
        mode = np.zeros(idx.size, np.int64)
        for v, ctrl in enumerate(case.controllers):
            sel = np.flatnonzero(var[idx] == v)
            if sel.size == 0:
                continue
            ys = y[sel]
            if kind == "policy":
                u[sel] = ctrl.policy(ys)[0]
            elif kind == "backup":
                u[sel] = ctrl.backup(ys)
            else:
                u[sel] = ctrl.step(idx[sel], ys)
                mode[sel] = ctrl.last_info[:, 0]
        u = np.where(np.isfinite(u), u, 0.0)
        u = saturate(u, sc)
        params = case.plant.take(idx)
        ua = params.applied(u)   # what the actuators deliver: the plume margin and the plant see it
        m = constraint_margins(x[idx], ua, sc)
        worst["plume"][idx] = np.minimum(worst["plume"][idx], m["plume"])
        xn = step(x[idx], u, sc.dt, sc, params)
        x[idx] = xn
        mn = constraint_margins(xn, ua, sc)
        for k in ("collision", "speed", "corridor", "fov"):
            worst[k][idx] = np.minimum(worst[k][idx], mn[k])
        filtered[idx] += mode == MODE_FILTERED
        backup_steps[idx] += mode == MODE_BACKUP
        switches[idx] += (mode == MODE_BACKUP) & (prev_mode[idx] != MODE_BACKUP)
        prev_mode[idx] = mode
        flown[idx] += 1
        for j, i in enumerate(idx):
            if i < trace:
                tr["mode"][i, t] = mode[j]
                tr["d"][i, t] = float(np.linalg.norm(xn[j, 0:3] - sc.r_dock_com))
        hit[idx] |= collided(xn, sc)
        d = docked(xn, sc)
        dock[idx[d]] = True
        alive[idx[d]] = False
    return {"docked": dock, "collided": hit, "worst": worst, "filtered": filtered, "backup_steps": backup_steps,
            "switches": switches, "steps": flown, "trace": tr}


@dataclass(kw_only=True)
class FlownCase(Record):
    """One controller on one case (docs/schemas/faults.schema.json, $defs/flown): counts over the runs, on the
    true state; fractions of all steps flown."""

    runs: int
    docked: int
    collisions: int
    violations: dict[str, int]  # per constraint: runs with h < 0 at any step
    worst_margin: dict[str, float | None]  # per constraint: None if it never applied
    steps: int
    filtered_fraction: float
    backup_fraction: float
    switches_to_backup: int
    runs_with_backup: int
    violating_runs: int  # runs that violated any constraint


@dataclass(kw_only=True)
class Campaign(Record):
    """The campaign's result (faults.json without the traces): per case, per controller (CONTROLLERS), a
    FlownCase; `traces`: the RTA's mode and distance of the first runs per case, for the figure only."""

    runs: int
    seed: int
    scenario: str
    scenario_path: str
    onnx: str
    steps: int
    cases: dict[str, dict[str, FlownCase]] = field(default_factory=dict)
    traces: dict[str, dict[str, list]] = field(default_factory=dict)
    seu_flips: list[dict] | None = field(default=None, metadata=json_optional())
    notes: dict[str, str] | None = field(default=None, metadata=json_optional())  # per case, how it was made
    scenario_check: dict | None = field(default=None, metadata=json_optional())  # set by `rpod faults`


def summarize_fly(r: dict) -> FlownCase:
    n = len(r["docked"])
    steps = int(r["steps"].sum())
    return FlownCase(
        runs=n, docked=int(r["docked"].sum()), collisions=int(r["collided"].sum()),
        violations={k: int((r["worst"][k] < 0).sum()) for k in CONSTRAINTS},
        worst_margin={k: (float(r["worst"][k].min()) if np.isfinite(r["worst"][k]).any() else None)
                      for k in CONSTRAINTS},
        steps=steps,
        filtered_fraction=float(r["filtered"].sum() / max(steps, 1)),
        backup_fraction=float(r["backup_steps"].sum() / max(steps, 1)),
        switches_to_backup=int(r["switches"].sum()),
        runs_with_backup=int((r["switches"] > 0).sum()),
        violating_runs=int(np.any(np.stack([r["worst"][k] < 0 for k in CONSTRAINTS]), 0).sum()))


# ------------------------------------------------------------------------------------------ the campaign
def _generate(onnx: Path, out: Path, scenario_path: str) -> Path:
    from rpod.export.codegen.generate import generate

    generate(onnx, out, rta_scenario=scenario_path)
    return out


def run_campaign(onnx: str | Path, scenario_path: str, runs: int, seed: int, work: str | Path,
                 cases: tuple[str, ...] = CASES, seu_variants: int = 20, log: Callable[[str], None] | None = None,
                 trace_runs: int = 4, under_trained_onnx: str | Path | None = None) -> Campaign:
    say = log or (lambda s: None)
    if runs <= 0 or seu_variants <= 0:
        raise InputError(f"runs and SEU variants must be positive (got {runs}, {seu_variants})")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise InputError(f"unknown fault case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    sc = load_scenario(scenario_path)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    x0 = initial_states(sc, "test", runs, seed)
    steps = sc.test_steps
    nominal_dir = _generate(Path(onnx), work / "c_nominal", scenario_path)
    nominal = CRta(nominal_dir)
    result = Campaign(runs=runs, seed=seed, scenario=sc.name, scenario_path=str(scenario_path), onnx=str(onnx),
                      steps=steps)
    for _ci, case in enumerate(cases):
        t0 = time.perf_counter()
        rng = np.random.default_rng([seed, CASES.index(case)])  # a subset of the cases draws as the full campaign
        ctrls, var, notes = [nominal], None, ""
        if case in POLICY_CASES:
            if case == "under_trained" and under_trained_onnx is not None:
                bad, notes = Path(under_trained_onnx), "a real early checkpoint"
            else:
                bad = defective_onnx(Path(onnx), case, work / f"{case}.onnx", seed + CASES.index(case))
                notes = "emulated: (random + trained) / 2" if case == "under_trained" else ""
            ctrls = [CRta(_generate(bad, work / f"c_{case}", scenario_path))]
        if case == "seu":
            import shutil

            src = (nominal_dir / "rpod_policy.c").read_text()
            ctrls, flips = [], []
            for v in range(seu_variants):
                d = work / f"c_seu_{v:03d}"
                if d.exists():
                    shutil.rmtree(d)
                shutil.copytree(nominal_dir, d)
                text, info = seu_variant(src, rng)
                (d / "rpod_policy.c").write_text(text)
                ctrls.append(CRta(d))
                flips.append(info)
            var = np.arange(runs) % seu_variants
            notes = f"{seu_variants} variants"
            if result.seu_flips is None:
                result.seu_flips = flips
        c = Case(case, make_plant(case, runs, rng, sc), make_measure(case, runs, rng, sc), ctrls, var, notes)
        row: dict[str, FlownCase] = {}
        for kind in CONTROLLERS:
            mrng_state = rng.bit_generator.state  # every controller sees the same noise draws
            r = fly(kind, c, x0, sc, steps, trace=trace_runs if kind == "policy+rta" else 0)
            rng.bit_generator.state = mrng_state
            row[kind] = summarize_fly(r)
            if kind == "policy+rta":
                result.traces[case] = {"mode": r["trace"]["mode"].tolist(), "d": r["trace"]["d"].tolist()}
        result.cases[case] = row
        if notes:
            result.notes = {**(result.notes or {}), case: notes}
        say(f"{case:<15} " + "  ".join(f"{k}: docked {row[k].docked}, viol {row[k].violating_runs}, "
                                        f"coll {row[k].collisions}" for k in CONTROLLERS)
            + f"  rta: filtered {row['policy+rta'].filtered_fraction:.3f}, switches "
              f"{row['policy+rta'].switches_to_backup} ({time.perf_counter() - t0:.0f} s)")
    return result


def slim_json(campaign: Campaign) -> dict:
    """The campaign's JSON without the traces (faults.json; `rpod faults --json` adds its files)."""
    return {k: v for k, v in campaign.to_json().items() if k != "traces"}


def format_table(res: dict) -> str:
    lines = [f"Fault campaign: {res['runs']} runs of the testing range (seed {res['seed']}) per case and controller; "
             f"violations = runs with h < 0 at any step (true state), per constraint "
             f"({', '.join(CONSTRAINTS)}).", "",
             "| case | controller | docked | collisions | violating runs | " + " | ".join(CONSTRAINTS)
             + " | filtered steps | backup steps | switches to backup | runs with backup |",
             "|---|---|---|---|---|" + "---|" * len(CONSTRAINTS) + "---|---|---|---|"]
    for case, row in res["cases"].items():
        for kind in CONTROLLERS:
            s = row[kind]
            rta = (f"{100 * s['filtered_fraction']:.2f} % | {100 * s['backup_fraction']:.2f} % | "
                   f"{s['switches_to_backup']} | {s['runs_with_backup']}") if kind == "policy+rta" else "- | - | - | -"
            lines.append(f"| {case} | {kind} | {s['docked']}/{s['runs']} | {s['collisions']} | {s['violating_runs']} | "
                         + " | ".join(str(s["violations"][k]) for k in CONSTRAINTS) + f" | {rta} |")
    if res.get("notes"):
        lines += ["", "Cases: " + "; ".join(f"{c}: {n}" for c, n in res["notes"].items()) + "."]
    return "\n".join(lines)


def mode_figure(res: dict, path: Path, cases: tuple[str, ...] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = cases or tuple(res["traces"])
    fig, axes = plt.subplots(len(cases), 1, figsize=(9, 1.8 * len(cases)), sharex=True, squeeze=False)
    for ax, case in zip(axes[:, 0], cases):
        tr = res["traces"][case]
        for i, (mode, _d) in enumerate(zip(tr["mode"], tr["d"])):
            mode = np.asarray(mode, float)
            mode[mode < 0] = np.nan
            ax.step(np.arange(len(mode)), mode + 0.06 * i, where="post", lw=1.2, label=f"run {i}")
        ax.set_yticks([0, 1, 2], ["policy", "filtered", "backup"])
        ax.set_ylim(-0.3, 2.5)
        ax.set_title(f"{case}: RTA mode over time (first runs)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7, ncol=4, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(campaign: Campaign, out: str | Path) -> dict:
    """faults.md (the table), faults_modes.png (the RTA's modes) and faults.json (the result but its traces)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = campaign.to_json()
    table = format_table(res)
    (out / "faults.md").write_text(table + "\n")
    fig = mode_figure(res, out / "faults_modes.png")
    write_json(out / "faults.json", slim_json(campaign))
    return {"table": str(out / "faults.md"), "json": str(out / "faults.json"), "figure": str(fig)}
