"""The rpod command line: end-to-end train/resume/ship on a tiny config, and clear errors on bad input."""

import json
import re
import subprocess
import sys

import pytest

from rpod.config import DEFAULT_CONFIG


def rpod(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rpod.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


@pytest.fixture
def tiny_config(tmp_path):
    text = DEFAULT_CONFIG.read_text()
    for key, val in (("num_envs", 32), ("rollout_steps", 16), ("minibatches", 2), ("checkpoint_every", 1)):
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
    for cmd in ("train", "ship", "mc", "export", "codegen", "sil", "pipeline", "optimal", "report"):
        assert re.search(rf"^\s+{cmd}\s", r.stdout, flags=re.M), cmd
