"""The rpod command line: end-to-end train/resume/ship on a tiny config, and clear errors on bad input."""

import json
import re
import subprocess
import sys

import pytest

from rpod.scenario.config import DEFAULT_CONFIG


def rpod(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rpod", *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


@pytest.fixture
def tiny_config(tmp_path):
    text = DEFAULT_CONFIG.read_text()
    for key, val in (("num_envs", 32), ("rollout_steps", 16), ("minibatches", 2), ("checkpoint_every", 1),
                     ("imitation_iterations", 0)):  # PPO alone: the warm start takes minutes
        text = re.sub(rf"^{key} = .*$", f"{key} = {val}", text, flags=re.M)
    p = tmp_path / "tiny.toml"
    p.write_text(text)
    return p


def test_train_resume_and_refuse_overwrite(tmp_path, tiny_config):
    out = tmp_path / "run"
    r = rpod("train", "--config", tiny_config, "--out", out, "--total-steps", 1024, "--seed", 3, "--quiet",
             "--json", tmp_path / "t.json")
    assert r.returncode == 0, r.stderr
    first = json.loads((tmp_path / "t.json").read_text())
    assert first["env_steps"] == 1024 and (out / "policy.pt").exists() and (out / "learning_kl.png").exists()
    r = rpod("train", "--config", tiny_config, "--out", out, "--total-steps", 1024, "--quiet")
    assert r.returncode == 1 and "--resume" in r.stderr
    r = rpod("train", "--config", tiny_config, "--out", out, "--resume", "--total-steps", 2048, "--quiet",
             "--json", tmp_path / "t2.json")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "t2.json").read_text())["env_steps"] == 2048
    hist = json.loads((out / "history.json").read_text())
    assert [h["update"] for h in hist] == [1, 2, 3, 4]


def test_bad_config_names_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("mass_kg = 30322.9", "mass_kg = -1.0"))
    r = rpod("mc", "--config", bad, "--runs", 2)
    assert r.returncode == 1 and "chaser.mass_kg" in r.stderr and "Traceback" not in r.stderr
    bad.write_text(DEFAULT_CONFIG.read_text().replace("num_envs = 512", "num_envz = 512"))
    r = rpod("train", "--config", bad, "--out", tmp_path / "x", "--quiet")
    assert r.returncode == 1 and "train.num_envz" in r.stderr


def test_bad_inputs_are_refused_cleanly(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    r = rpod("mc", "--controller", "torch", "--policy", junk, "--runs", 1)
    assert r.returncode == 1 and "not a readable torch checkpoint" in r.stderr and "Traceback" not in r.stderr
    r = rpod("mc", "--runs", 0)
    assert r.returncode == 1 and "--runs must be positive" in r.stderr
    r = rpod("mc", "--controller", "c")
    assert r.returncode == 1 and "--c-dir" in r.stderr
    r = rpod("codegen", junk, "--out", tmp_path / "c")
    assert r.returncode == 1 and "not an ONNX model" in r.stderr and not (tmp_path / "c").exists()
    r = rpod("export", "--policy", junk, "--out", tmp_path / "p.onnx")
    assert r.returncode == 1 and not (tmp_path / "p.onnx").exists()


def test_help_lists_every_command():
    r = rpod("--help")
    for cmd in ("train", "ship", "mc", "export", "envelope", "codegen", "sil", "certify", "pipeline", "pil",
                "optimal", "report"):
        assert re.search(rf"^\s+{cmd}\s", r.stdout, flags=re.M), cmd


def test_every_user_facing_error_derives_from_rpod_error():
    from rpod.common.errors import InputError, RpodError
    from rpod.common.onnx_metadata import MetadataError
    from rpod.export.annotate import AnnotateError
    from rpod.export.codegen.parse import CodegenError
    from rpod.export.onnx_export import ExportError
    from rpod.export.provenance import ProvenanceError
    from rpod.export.sb3 import SB3ExportError
    from rpod.qualify.misra import DeviationError
    from rpod.scenario.config import ConfigError
    from rpod.sil.cbuild import CBuildError
    from rpod.sil.foreign import ForeignSilError
    from rpod.sil.pil.targets import PilError
    from rpod.train.checkpoint import CheckpointError

    for cls in (ConfigError, CheckpointError, CBuildError, ExportError, CodegenError, InputError, MetadataError,
                AnnotateError, ProvenanceError, SB3ExportError, ForeignSilError, PilError, DeviationError):
        assert issubclass(cls, RpodError) and not issubclass(cls, ValueError), cls


@pytest.mark.parametrize("argv, message", [
    (["mc", "--runs", "0"], "--runs must be positive, got 0"),
    (["mc", "--controller", "onnx", "--onnx", "/nonexistent/p.onnx", "--runs", "1"],
     "/nonexistent/p.onnx: no such file"),
    (["optimal", "--tf", "0.01", "--quiet"], "--tf must be at least one step"),
    (["optimal", "--case", "edge"], "unknown case 'edge'"),
    (["export", "--vecnormalize", "s.pkl", "--out", "x.onnx"], "--vecnormalize and --envelope go with --from-sb3"),
    (["export", "--policy", "p.pt", "--from-sb3", "m.zip", "--out", "x.onnx"], "either --policy or --from-sb3"),
    (["sil", "--c-dir", "c", "--episodes", "3"], "--env and --episodes compare C with ONNX Runtime"),
    (["sil", "--policy", "p.pt", "--onnx", "m.onnx", "--c-dir", "c", "--env", "Pendulum-v1"],
     "give --onnx MODEL without --policy"),
    (["envelope", "/nonexistent/m.onnx", "--from-env", "Pendulum-v1"], "/nonexistent/m.onnx: no such file"),
])
def test_a_user_error_is_one_line_and_exit_1(argv, message, capsys):
    from rpod.cli import main

    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"rpod {argv[0]}: error: ") and message in err, err


def test_a_binary_config_file_is_a_user_error(tmp_path, capsys):
    from rpod.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe\x00binary")
    assert main(["mc", "--config", str(bad), "--runs", "1"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a text file" in err, err


def test_a_bug_is_not_swallowed(monkeypatch):
    import rpod.cli

    def broken(args):
        raise ValueError("operands could not be broadcast together")  # what a numpy defect raises

    monkeypatch.setattr(rpod.cli, "cmd_mc", broken)
    with pytest.raises(ValueError, match="broadcast"):
        rpod.cli.main(["mc", "--runs", "1"])


def test_a_bug_in_a_stage_shows_its_traceback():
    code = ("import sys, rpod.sim.montecarlo\n"
            "def broken(*a, **k):\n"
            "    raise ValueError('shapes (3,) and (4,) not aligned')\n"
            "rpod.sim.montecarlo.mc_summary = broken\n"
            "from rpod.cli import main\n"
            "sys.exit(main(['mc', '--runs', '2', '--quiet']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 1
    assert "Traceback (most recent call last)" in r.stderr and "in cmd_mc" in r.stderr
    assert r.stderr.rstrip().endswith("ValueError: shapes (3,) and (4,) not aligned")
    assert "rpod mc: error" not in r.stderr


def test_pil_rta_reaches_its_runner(tmp_path):
    # `rpod pil --rta` imports its stage lazily; a wrong import path is only seen when the command runs
    r = rpod("pil", "--rta", "--c-dir", tmp_path, "--runs", 1, "--quiet")
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "manifest.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1
