"""What a new user trips over (issue 9), each through the command line: resume targets and seeds, outputs
checked before the work, run counts that follow the range, unknown scenario keys, models of another size,
the report's numbers and links, and the figures' angles, colours and units."""

import hashlib
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rpod.common.paths import DEFAULT_POLICY, REPO_ROOT
from rpod.scenario.config import DEFAULT_CONFIG


def rpod(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rpod", *map(str, args)], capture_output=True, text=True,
                          timeout=900, cwd=cwd)


def one_line_error(r, command: str, *fragments: str) -> None:
    """Exit 1, exactly one stderr line `rpod CMD: error: ...` holding every fragment, no traceback."""
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"rpod {command}: error: "), r.stderr
    for f in fragments:
        assert f in r.stderr, (f, r.stderr)


def tiny_text() -> str:
    """The shipped config with a 32 x 16 = 512-step batch and a checkpoint after every update."""
    text = DEFAULT_CONFIG.read_text()
    for key, val in (("num_envs", 32), ("rollout_steps", 16), ("minibatches", 2), ("checkpoint_every", 1),
                     ("imitation_iterations", 0)):  # PPO alone: the warm start takes minutes
        text = re.sub(rf"^{key} = .*$", f"{key} = {val}", text, flags=re.M)
    return text


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    p.write_text(tiny_text())
    return p


@pytest.fixture(scope="module")
def tiny_run(tiny_config, tmp_path_factory):
    """A one-batch training run (its policy docks nothing): policy.pt, history.json, curves."""
    out = tmp_path_factory.mktemp("run") / "run"
    r = rpod("train", "--config", tiny_config, "--out", out, "--total-steps", 512, "--seed", 2, "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("steps", [0, -5, 1000])
def test_total_steps_below_one_batch_is_refused_before_anything_is_written(tmp_path, tiny_config, steps):
    out = tmp_path / "run"
    r = rpod("train", "--config", tiny_config, "--out", out, "--total-steps", steps, "--quiet")
    if steps == 1000:  # 1000 >= one 512-step batch: trains one batch, says why 512 and not 1000
        assert r.returncode == 0, r.stderr
        assert "trained 512 env steps (the target 1,000 rounded down to whole batches of 512)" in r.stdout
        assert (out / "policy.pt").exists()
        return
    one_line_error(r, "train", f"--total-steps {steps}", "less than one batch", "32 x 16 = 512 env steps")
    assert not out.exists()
    r = rpod("train", "--config", DEFAULT_CONFIG, "--out", out, "--total-steps", 1000, "--quiet")
    one_line_error(r, "train", "512 x 64 = 32,768 env steps")  # the shipped config's batch, named
    assert not out.exists()


def _stopped_run(out, config, sig):
    """`rpod train` (two 512-step batches) sent `sig` as soon as its first checkpoint exists (the trainer
    may still be importing tensorboard, where a KeyboardInterrupt could be swallowed): (exit code, stderr)."""
    cmd = [sys.executable, "-m", "rpod", "train", "--config", str(config), "--out", str(out),
           "--total-steps", "1200", "--seed", "4", "--quiet"]
    # SIGINT at its default in the child: a harness started in the background (`cmd &`) ignores it, and a
    # process started with SIGINT ignored keeps ignoring it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.pt").exists():  # written at once, before the first update
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_train_with_a_checkpoint_and_the_resume_hint(tmp_path, tiny_config, sig):
    out = tmp_path / "run"
    code, err = _stopped_run(out, tiny_config, sig)
    assert code == 128 + sig, err
    assert err.strip().splitlines()[-1] == (f"rpod train: interrupted ({signal.Signals(sig).name}); continue with "
                                            f"`rpod train --config {tiny_config} --out {out} --resume`"), err
    import torch

    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["meta"]["env_steps"] < 1024 and ck["meta"]["seed"] == 4 and ck["train_state"]["target_steps"] == 1200


def test_resume_keeps_the_runs_target_and_seed_and_says_when_there_is_nothing_to_do(tmp_path, tiny_config):
    out = tmp_path / "run"
    code, err = _stopped_run(out, tiny_config, signal.SIGINT)
    assert code == 130, err
    import torch

    one_line_error(rpod("train", "--config", tiny_config, "--out", out, "--resume", "--seed", 5, "--quiet"),
                   "train", "has seed 4, not 5")
    r = rpod("train", "--config", tiny_config, "--out", out, "--resume", "--quiet", "--json", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "r.json").read_text())
    # the run's own target (1200 -> two whole 512-step batches), not the config's 10 M steps; its own seed
    assert res["env_steps"] == 1024 and res["target_steps"] == 1200 and res["seed"] == 4
    assert "rounded down to whole batches of 512" in r.stdout and "seed 4" in r.stdout
    for f in ("policy.pt", "checkpoint.pt"):
        assert torch.load(out / f, weights_only=True)["meta"]["seed"] == 4, f

    before = sha(out / "checkpoint.pt")
    one_line_error(rpod("train", "--config", tiny_config, "--out", out, "--resume", "--quiet"),
                   "train", "at 1,024 env steps", "its target of 1,200", "nothing to do", "--total-steps 1536")
    one_line_error(rpod("train", "--config", tiny_config, "--out", out, "--resume", "--total-steps", 900, "--quiet"),
                   "train", "--total-steps 900 adds no whole batch", "nothing to do")
    assert sha(out / "checkpoint.pt") == before


def test_resume_without_a_checkpoint_says_what_to_do(tmp_path, tiny_config):
    one_line_error(rpod("train", "--config", tiny_config, "--out", tmp_path / "none", "--resume", "--quiet"),
                   "train", "no checkpoint", "start the run without --resume")
    assert not (tmp_path / "none").exists()


# ---------------------------------------------------------------------------------------------- outputs
@pytest.mark.parametrize("argv, option, problem", [
    (["mc", "--runs", "1", "--json", "{dir}"], "--json", "is a directory, expected a file path"),
    (["mc", "--runs", "1", "--save", "{dir}"], "--save", "is a directory, expected a file path"),
    (["mc", "--runs", "1", "--save", "{file}/runs.npz"], "--save", "is a file, not a directory"),
    (["optimal", "--save", "{dir}"], "--save", "is a directory"),
    (["train", "--out", "{file}"], "--out", "is a file, expected a directory"),
    (["ship", "{dir}", "--out", "{file}"], "--out", "is a file, expected a directory"),
    (["export", "--out", "{dir}"], "--out", "is a directory, expected a file path"),
    (["codegen", "{file}", "--out", "{file}/c"], "--out", "is a file, not a directory"),
    (["sil", "--c-dir", "{dir}", "--out", "{file}"], "--out", "is a file, expected a directory"),
    (["sil", "--c-dir", "{dir}", "--json", "{dir}"], "--json", "is a directory"),
    (["pipeline", "--out", "{file}"], "--out", "is a file, expected a directory"),
    (["certify", "{file}", "--c-dir", "{file}"], "--c-dir", "is a file, expected a directory"),
    (["certify", "{file}", "--c-dir", "{dir}", "--json", "{dir}"], "--json", "is a directory"),
    (["report", "--out", "{file}/r"], "--out", "is a file, not a directory"),
    (["report", "--json", "{file}/r.json"], "--json", "is a file, not a directory"),
])
def test_every_output_path_is_checked_before_the_work(tmp_path, argv, option, problem, capsys, monkeypatch):
    from rpod import cli

    # every command's work function raises if called: the refusal must come before any flight, training
    # or build (the parser looks the functions up when it is built, so it sees these)
    def never(args):
        raise AssertionError(f"rpod {args.command}: the work started before the output path was checked")
    commands = [name for name in vars(cli) if name.startswith("cmd_")]
    assert len(commands) >= 12
    for name in commands:
        monkeypatch.setattr(cli, name, never)
    d, f = tmp_path / "a_dir", tmp_path / "a_file"
    d.mkdir()
    f.write_text("keep me\n")
    argv = [a.format(dir=d, file=f) for a in argv]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"rpod {argv[0]}: error: {option} ") and problem in err, err
    assert f.read_text() == "keep me\n" and list(d.iterdir()) == []


def test_export_refuses_to_overwrite_its_input(tmp_path):
    pol = tmp_path / "policy.pt"
    shutil.copyfile(DEFAULT_POLICY, pol)
    before = sha(pol)
    one_line_error(rpod("export", "--policy", pol, "--out", pol), "export", "is also an input of this command")
    one_line_error(rpod("export", "--policy", pol, "--out", tmp_path / "." / "policy.pt"), "export", "also an input")
    assert sha(pol) == before


def test_ship_default_out_is_shown_refuses_to_replace_and_warns_on_a_policy_that_does_not_dock(
        tiny_run, tmp_path, monkeypatch, capsys):
    from rpod.cli import main
    from rpod.train import model_card

    r = rpod("ship", "--help")
    assert str(REPO_ROOT / "models" / "apollo") in r.stdout.replace("\n", "").replace(" ", "") or \
        "models/apollo" in r.stdout
    assert "--force" in r.stdout
    shipped = sha(DEFAULT_POLICY)
    one_line_error(rpod("ship", tiny_run), "ship", "already holds a policy", "--force")  # the default --out
    assert sha(DEFAULT_POLICY) == shipped
    one_line_error(rpod("ship", tiny_run, "--out", tiny_run), "ship", "is also an input of this command")

    monkeypatch.setattr(model_card, "EVALUATIONS", (("test", 3, 1), ("edge", 2, 0), ("train", 2, 1)))
    out = tmp_path / "models" / "tiny"
    assert main(["ship", str(tiny_run), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "rpod ship: warning: the policy docks only 0/3 runs of the test range" in err, err
    assert sha(out / "policy.pt") == sha(tiny_run / "policy.pt") and (out / "MODEL_CARD.md").exists()
    card = (out / "MODEL_CARD.md").read_text()
    assert main(["ship", str(tiny_run), "--out", str(out), "--quiet"]) == 1
    assert "--force" in capsys.readouterr().err and (out / "MODEL_CARD.md").read_text() == card
    assert main(["ship", str(tiny_run), "--out", str(out), "--quiet", "--force"]) == 0


@pytest.mark.parametrize("command", ["report", "pipeline"])
def test_a_bad_policy_leaves_no_output_folder(tmp_path, command):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    out = tmp_path / "deep" / "out"
    one_line_error(rpod(command, "--policy", junk, "--out", out), command, "not a readable torch checkpoint")
    assert not (tmp_path / "deep").exists()


def test_a_failure_after_the_output_folder_is_made_removes_it(tmp_path, monkeypatch, capsys):
    from rpod.cli import main
    from rpod.common.errors import InputError
    from rpod.train import paper_report

    def fails(*a, **k):
        raise InputError("simulated failure half-way")

    monkeypatch.setattr(paper_report, "evaluate_policy", fails)
    assert main(["report", "--runs", "2", "--out", str(tmp_path / "deep" / "r")]) == 1
    assert "simulated failure half-way" in capsys.readouterr().err and not (tmp_path / "deep").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "mine.txt").write_text("x")
    assert main(["report", "--runs", "2", "--out", str(kept)]) == 1
    assert [p.name for p in kept.iterdir()] == ["mine.txt"]  # a folder it did not make is left alone


# ---------------------------------------------------------------------------------------------- Monte Carlo
def test_mc_run_count_follows_the_range(tmp_path):
    r = rpod("mc", "--range", "edge", "--quiet", "--json", tmp_path / "e.json")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "e.json").read_text())["runs"] == 128 and "edge range, 128 runs" in r.stdout
    one_line_error(rpod("mc", "--range", "edge", "--runs", 200), "mc", "128 cases", "--runs 200")
    r = rpod("mc", "--range", "edge", "--runs", 5, "--json", tmp_path / "e5.json")
    assert r.returncode == 0 and "5 of the 128 edge cases" in r.stdout and "first 5 of the 128" in r.stderr
    assert json.loads((tmp_path / "e5.json").read_text())["runs"] == 5
    r = rpod("mc", "--range", "nominal", "--json", tmp_path / "n.json")
    assert r.returncode == 0 and "nominal range, 1 run," in r.stdout and "deterministic" in r.stderr
    assert json.loads((tmp_path / "n.json").read_text())["runs"] == 1
    r = rpod("mc", "--range", "nominal", "--runs", 3)
    assert r.returncode == 0 and "3 runs" in r.stdout and "the same flight" in r.stderr
    r = rpod("mc", "--range", "test", "--runs", 3, "--quiet")
    assert r.returncode == 0 and "test range, 3 runs" in r.stdout and r.stderr == ""


@pytest.mark.parametrize("command", ["mc", "train", "sil", "report"])
def test_a_negative_seed_names_the_option(command, tmp_path):
    extra = {"train": ["--out", tmp_path / "r"], "sil": ["--c-dir", tmp_path]}.get(command, [])
    one_line_error(rpod(command, "--seed", -1, *extra), command, "--seed must be a non-negative integer, got -1")


@pytest.mark.parametrize("edit, key, known", [
    (("mass_kg = 30322.9", "mass_kg = 30322.9\nmas_kg = 1.0"), "chaser.mas_kg", "mass_kg"),
    (("[time]", "[extra]\nfoo = 1\n\n[time]"), "'extra'", "lqr"),
    (("dt_s = ", "dt = 1.0\ndt_s = "), "time.dt'", "dt_s"),
    (("[ranges.test]", "[ranges.tset]\nr_m = 1.0\n\n[ranges.test]"), "ranges.tset", "test"),
    (("att_damping = 1.0", "att_dampnig = 1.0"), "baseline.att_dampnig", "att_damping"),
])
def test_unknown_scenario_keys_are_refused_naming_the_known_ones(tmp_path, edit, key, known):
    text = DEFAULT_CONFIG.read_text()
    assert text.count(edit[0]) == 1
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(edit[0], edit[1]))
    one_line_error(rpod("mc", "--config", bad, "--runs", 1), "mc", f"unknown key {key}" if key.startswith("'")
                   else f"unknown key '{key}", known)


def test_a_misspelt_required_key_is_named_with_the_typo(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("mass_kg = 30322.9", "mas_kg = 30322.9"))
    one_line_error(rpod("mc", "--config", bad, "--runs", 1), "mc", "unknown key 'chaser.mas_kg' (known: mass_kg, ",
                   "a typo of 'chaser.mass_kg'?")


def _plain_mlp(path: Path, n_in: int, n_out: int = 6) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(n_in, n_out)).astype(np.float32), "w")
    b = numpy_helper.from_array(np.zeros(n_out, np.float32), "b")
    g = helper.make_graph([helper.make_node("Gemm", ["x", "w", "b"], ["y"])], "mlp",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", n_in])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", n_out])], initializer=[w, b])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, path)
    return path


def test_a_model_of_another_input_size_is_a_clear_error(tmp_path):
    onnx12 = _plain_mlp(tmp_path / "m12.onnx", 12)
    one_line_error(rpod("mc", "--controller", "onnx", "--onnx", onnx12, "--runs", 1), "mc",
                   "takes 12 inputs", "13-number state")
    r = rpod("codegen", onnx12, "--out", tmp_path / "c12")
    assert r.returncode == 0, r.stderr
    one_line_error(rpod("mc", "--controller", "c", "--c-dir", tmp_path / "c12", "--runs", 1), "mc", "takes 12 inputs")
    one_line_error(rpod("sil", "--c-dir", tmp_path / "c12", "--runs", 1, "--samples", 10, "--latency-calls", 10),
                   "sil", "takes 12 inputs")


# ---------------------------------------------------------------------------------------------- report, figures
def test_report_prints_plain_numbers_and_links_its_own_policys_card(tmp_path):
    from rpod.control.lqr import lqr_reference
    from rpod.scenario.config import load_scenario

    out = tmp_path / "rep"
    r = rpod("report", "--runs", 2, "--out", out, "--optimal-dir", tmp_path / "none")
    assert r.returncode == 0, r.stderr
    md = (out / "report.md").read_text()
    assert "np.float64" not in md and "array(" not in md
    origin = lqr_reference(load_scenario(DEFAULT_CONFIG)).origin
    assert f"origin [{origin[0]:.4g}, {origin[1]:.4g}, {origin[2]:.4g}] m" in md
    card = json.loads((DEFAULT_POLICY.parent / "results.json").read_text())
    if card.get("sha256") == sha(DEFAULT_POLICY):  # the shipped card describes the shipped policy
        assert "MODEL_CARD.md](" in md and (out / "learning_scores.png").exists()
        link = re.search(r"MODEL_CARD\.md\]\(([^)]+)\)", md).group(1)
        assert (out / link).resolve() == (DEFAULT_POLICY.parent / "MODEL_CARD.md").resolve()

    other = tmp_path / "other" / "policy.pt"
    other.parent.mkdir()
    shutil.copyfile(DEFAULT_POLICY, other)
    (other.parent / "results.json").write_text(json.dumps({"sha256": "0" * 64}))  # a card of another file
    out2 = tmp_path / "rep2"
    r = rpod("report", "--policy", other, "--runs", 2, "--out", out2, "--optimal-dir", tmp_path / "none")
    assert r.returncode == 0, r.stderr
    md2 = (out2 / "report.md").read_text()
    assert "MODEL_CARD" not in md2 and "No model card describes this policy" in md2
    assert not (out2 / "learning_scores.png").exists()


def test_trajectory_figures_wrap_euler_angles():
    from rpod.dynamics.initial import initial_states
    from rpod.dynamics.rotations import euler321
    from rpod.scenario.config import load_scenario
    from rpod.sim.figures import trajectory_series, wrap_deg
    from rpod.sim.montecarlo import simulate
    from rpod.train.policy import TorchPolicyController

    sc = load_scenario(DEFAULT_CONFIG)
    res = simulate(TorchPolicyController(DEFAULT_POLICY, sc), initial_states(sc, "test", 3, 2026), sc, 250.0)
    for i in range(3):
        n = int(res.lengths[i])
        e = trajectory_series(res.states[i], res.actions[i], n, sc)["euler"]
        assert np.all(e > -180) and np.all(e <= 180)
        # an independent reference: the 3-2-1 angles themselves, each within (-180, 180] already
        ref = np.stack(euler321(res.states[i, : n + 1, 6:10]), -1)  # degrees
        ref = np.where(ref <= -180, ref + 360, ref)
        np.testing.assert_allclose(e, ref, atol=1e-9)
        assert abs(e[-1, 0] - (-60.0)) < 5 and abs(e[-1, 1]) < 5 and abs(e[-1, 2]) < 5  # docked: readable
    assert wrap_deg(300.0) == -60.0 and wrap_deg(-420.0) == -60.0 and wrap_deg(-180.0) == 180.0


def test_learning_scores_curves_have_distinct_colours(tiny_run):
    from matplotlib.colors import to_hex

    from rpod.train.curves import scores_figure

    hist = json.loads((tiny_run / "history.json").read_text())
    fig = scores_figure(hist)
    lines = [ln for ax in fig.axes for ln in ax.get_lines()]
    colours = [to_hex(ln.get_color()) for ln in lines]
    assert len(lines) == 7 and len(set(colours)) == 7, colours
    assert (tiny_run / "learning_scores.png").exists()


def test_sil_latency_figure_is_in_one_unit(tmp_path, monkeypatch):
    from rpod.sil import report

    captured = {}
    monkeypatch.setattr(report, "save_figure", lambda fig, path: captured.setdefault("fig", fig) and "x.png")
    rng = np.random.default_rng(0)
    samples = {k: rng.integers(1000, 5000, 500) for k in ("c_cffi", "c_native", "onnxruntime", "torch")}
    lat = {"c_native": {"median": 2000.0, "p99": 4000.0}}
    report.plot_latency(samples, lat, 1_000_000, tmp_path / "l.png")
    fig = captured["fig"]
    texts = [ax.get_xlabel() for ax in fig.axes] + [t.get_text() for ax in fig.axes
                                                     for t in ax.get_legend().get_texts()]
    assert all("µs" in ax.get_xlabel() for ax in fig.axes)
    assert not any(re.search(r"\bns\b|\bus\b", t) for t in texts), texts
    budget = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("budget")][0]
    assert budget.get_xdata()[0] == 1000.0 and "1,000 µs" in budget.get_label()  # 1 ms in µs
    median = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("C native median")][0]
    assert median.get_xdata()[0] == 2.0


def test_bench_summary_reports_load_and_spread():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_conftest", REPO_ROOT / "benchmarks" / "conftest.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    miss = bench.target_verdict(2300.0, 2000.0, 3.4, 2)
    assert "not met this run, 2.30 us at load 3.40 on 2 cores" in miss and "busy" in miss
    assert "NOT met" not in miss
    assert bench.target_verdict(1900.0, 2000.0, 0.1, 2) == "target <= 2 us: met (load 0.10 on 2 cores)"
    assert bench.spread({"q1": 2100.0, "q3": 2400.0}) == "[IQR 2.10-2.40 us]"
    assert bench.spread({"p99": 3100.0}) == "[p99 3.10 us]"
