"""The fault campaign (rpod.faults.campaign, `rpod faults`), short: the faults do what they say, and with the RTA
no run violates a constraint or collides in the cases CI flies; the table, JSON and figure are written."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from schemas import check_schema

from rpod.faults import campaign as faults


@pytest.fixture(scope="module")
def onnx(tmp_path_factory):
    from rpod.common.paths import DEFAULT_POLICY
    from rpod.export.onnx_export import export_policy

    p = tmp_path_factory.mktemp("faults_onnx") / "policy.onnx"
    export_policy(DEFAULT_POLICY, p, n_verify=256)
    return p


def test_defective_models_differ_as_described(onnx, tmp_path):
    import onnx as onnx_lib

    base = faults._actor_inits(onnx_lib.load(str(onnx)))
    flip = faults._actor_inits(onnx_lib.load(str(faults.defective_onnx(onnx, "sign_flip", tmp_path / "f.onnx", 1))))
    last = max(base, key=lambda k: int(k.split(".")[1]))
    for k in base:
        expect = -base[k] if k.split(".")[1] == last.split(".")[1] else base[k]
        np.testing.assert_array_equal(flip[k], expect)
    rnd = faults._actor_inits(onnx_lib.load(str(faults.defective_onnx(onnx, "random_weights", tmp_path / "r.onnx", 1))))
    mid = faults._actor_inits(onnx_lib.load(str(faults.defective_onnx(onnx, "under_trained", tmp_path / "u.onnx", 1))))
    for k in base:
        bound = 1 / np.sqrt(base[k.replace("bias", "weight")].shape[1])
        assert np.abs(rnd[k]).max() <= bound and not np.allclose(rnd[k], base[k])
        np.testing.assert_allclose(mid[k], 0.5 * (rnd[k] + base[k]), rtol=1e-6, atol=1e-7)


def test_seu_flips_exactly_one_bit():
    src = ("static const float k_l2_w[2][2] = {\n    1.00000000e+00f, -2.50000000e-01f,\n"
           "    0.00000000e+00f, 3.00000000e+00f\n};\n")
    rng = np.random.default_rng(0)
    for _ in range(20):
        out, info = faults.seu_variant(src, rng)
        a = np.array([float(v[:-1]) for v in faults._LIT.findall(src)], dtype=np.float32).view(np.uint32)
        b = np.array([float(v[:-1]) for v in faults._LIT.findall(out)], dtype=np.float32).view(np.uint32)
        diff = a ^ b
        assert (diff != 0).sum() == 1 and bin(int(diff[diff != 0][0])).count("1") == 1
        assert diff[diff != 0][0] == 1 << info["bit"]


def test_sensor_faults(sc):
    x = np.tile(np.arange(13.0), (4, 1))
    idx = np.arange(4)
    nan = faults.make_measure("sensor_nan", 4, np.random.default_rng(1), sc)
    frozen = faults.make_measure("sensor_frozen", 4, np.random.default_rng(1), sc)
    bias = faults.make_measure("sensor_bias", 4, np.random.default_rng(1), sc)
    bad_steps = sum(int((~np.isfinite(nan(t, idx, x))).any(1).sum()) for t in range(130))
    assert bad_steps == 4 * 5
    held = [frozen(t, idx, x + t) for t in range(130)]
    stale = sum(int((h != x + t).any(1).sum()) for t, h in enumerate(held))
    assert stale == 4 * 14  # 15 frozen periods per run, the first of which is still the true value
    b = bias(125, idx, x) - x
    np.testing.assert_allclose(np.linalg.norm(b[:, 0:3], axis=1), 0.1)


def test_the_dispersions_case_needs_the_table(sc):
    import dataclasses

    from rpod.common.errors import InputError

    bare = dataclasses.replace(sc, dispersions=None)
    with pytest.raises(InputError, match=r"has no \[dispersions\] table"):
        faults.make_plant("dispersions", 3, np.random.default_rng(0), bare)
    p = faults.make_plant("dispersions", 400, np.random.default_rng(0), sc)
    lo, hi = sc.dispersions.mass_scale
    assert lo * sc.mass <= p.mass.min() < p.mass.max() <= hi * sc.mass and p.mass.max() > (hi - 0.01) * sc.mass
    angles = np.degrees(np.arccos((np.trace(p.misalignment, axis1=1, axis2=2) - 1) / 2))
    np.testing.assert_allclose(angles, sc.dispersions.thrust_misalignment_deg, rtol=1e-9)


def _output_layer_upset(c_src: str, rng: np.random.Generator) -> tuple[str, dict]:
    """A single-event upset known to bite: bit 30 (the exponent's top bit) of the first non-zero weight of the
    output layer, so that one command saturates whenever its hidden unit is active. The random upsets of the
    campaign mostly land where the network masks them (a hidden tanh saturates), which proves nothing about
    the counters."""
    arrays = list(re.finditer(r"static const float (k_l(\d+)_w)\[[^;]*?;", c_src, re.S))
    last = max(arrays, key=lambda m: int(m.group(2)))
    lit = next(m for m in re.finditer(r"-?\d\.\d+e[+-]\d+f", c_src[last.start():last.end()])
               if float(m.group(0)[:-1]) != 0.0)
    v = np.float32(float(lit.group(0)[:-1]))
    nv = np.array([v], np.float32).view(np.uint32) ^ np.uint32(1 << 30)
    new = float(nv.view(np.float32)[0])
    start, end = last.start() + lit.start(), last.start() + lit.end()
    return c_src[:start] + f"{new:.9e}f" + c_src[end:], {"array": last.group(1), "bit": 30, "old": float(v), "new": new}


@pytest.fixture(scope="module")
def former_onnx(tmp_path_factory):
    """The former PPO policy (tests/support/policies.py): the upset below is known to make it collide
    (on the shipped warm-started policy the same bit leaves a command that flies it away from the LM)."""
    from policies import FORMER_POLICY

    from rpod.export.onnx_export import export_policy

    p = tmp_path_factory.mktemp("former_faults_onnx") / "policy.onnx"
    export_policy(FORMER_POLICY, p, n_verify=256)
    return p


@pytest.mark.parametrize("policy", ["shipped", "former"])
def test_short_campaign_rta_keeps_every_constraint(policy, onnx, former_onnx, tmp_path, sc, monkeypatch):
    cases = ("nominal", "sign_flip", "seu", "sensor_nan", "sensor_frozen", "dispersions")
    monkeypatch.setattr(faults, "seu_variant", _output_layer_upset)
    model = onnx if policy == "shipped" else former_onnx
    campaign = faults.run_campaign(model, "configs/apollo.toml", 12, 2026, tmp_path / "work", cases=cases,
                                   seu_variants=1)
    res = campaign.to_json()
    for case in cases:
        r = res["cases"][case]["policy+rta"]
        assert r["violating_runs"] == 0 and r["collisions"] == 0, (case, r)
        # an upset that saturates a command keeps the RTA switching; safety holds, docking is not promised
        assert r["docked"] == 12 or (case == "seu" and r["docked"] > 0), (case, r)
    # the faults bite without the RTA, counted by the same run that counts zero with it: the counters can count
    # (the upset saturates one command of the policy: it collides without the RTA)
    assert res["cases"]["sign_flip"]["policy"]["docked"] == 0
    assert res["cases"]["sign_flip"]["policy"]["violating_runs"] > 0
    if policy == "former":
        assert res["cases"]["seu"]["policy"]["collisions"] > 0 and res["cases"]["seu"]["policy"]["violating_runs"] > 0
    assert res["cases"]["nominal"]["policy"]["violating_runs"] == 0  # the shipped policy keeps them on its own
    if policy == "shipped":  # ... and under the dispersions (fitted on measured states; fitted on exact ones,
        # the same recipe broke the plume limit in 197 of 200 runs)
        assert res["cases"]["dispersions"]["policy"]["violating_runs"] == 0, res["cases"]["dispersions"]["policy"]
    assert res["cases"]["nominal"]["policy+rta"]["switches_to_backup"] == 0  # ... and the RTA stays out of the way
    files = faults.write_outputs(campaign, tmp_path / "out")
    table = (tmp_path / "out" / "faults.md").read_text()
    assert table.count("| policy+rta |") == len(cases)
    written = json.loads((tmp_path / "out" / "faults.json").read_text())
    check_schema("faults", written)
    assert written["runs"] == 12
    assert (tmp_path / "out" / "faults_modes.png").stat().st_size > 10000
    assert files["figure"].endswith("faults_modes.png")


def test_cli_faults_and_bad_case(onnx, tmp_path):
    r = subprocess.run([sys.executable, "-m", "rpod", "faults", "--onnx", str(onnx), "--runs", "3", "--cases",
                        "nominal,actuator_50", "--out", str(tmp_path / "o"), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "| actuator_50 | policy+rta |" in r.stdout
    r = subprocess.run([sys.executable, "-m", "rpod", "faults", "--onnx", str(onnx), "--runs", "3", "--cases",
                        "nominal,cosmic_rays", "--out", str(tmp_path / "p"), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 1 and "unknown fault case(s) cosmic_rays" in r.stderr and r.stderr.count("\n") == 1
