"""VNN-LIB properties (sil/vnnlib.py) and `rpod certify` end to end: the Apollo properties are proved on the
former PPO policy and a planted wrong weight turns the braking property into a refutation whose
counterexample the generated C confirms; the shipped policy proves it, its warm start fitted without
navigation errors refutes it off the states it flies; the CLI
writes certificate.json (listed in the manifest) or fails cleanly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from certify_nets import mlp_onnx, random_weights
from onnx import numpy_helper

from rpod.certify import vnnlib
from rpod.certify.netread import CertifyError, read_net
from rpod.certify.torchnet import TorchNet
from rpod.cli import main
from rpod.common.paths import REPO_ROOT
from rpod.export.codegen.generate import generate
from rpod.sil.certificate import Runner, _check_property

PROPS = REPO_ROOT / "configs" / "properties"


def test_vnnlib_parse_write_roundtrip_and_semantics():
    lo, hi = np.array([-1.0, 0.0]), np.array([1.0, 2.5])
    dis = [[(np.array([1.0, 0.0, 0.0]), -3.0)], [(np.array([0.0, -2.0, 1.0]), 0.5), (np.array([0.0, 0.0, 1.0]), 4.0)]]
    spec = vnnlib.parse(vnnlib.write(lo, hi, dis, comment="two\nlines"), 2, 3)
    assert np.array_equal(spec.boxes[0][0], lo) and np.array_equal(spec.boxes[0][1], hi)
    assert len(spec.disjuncts) == 2
    y = np.array([[-3.5, 0, 0], [0, 1.0, 2.0], [0, 0, 1.0], [0, 1.0, 5.0]])
    assert spec.output_unsafe(y).tolist() == [True, True, False, False]
    assert np.all((spec.margin(y) <= 0) == spec.output_unsafe(y))
    # the VNN-COMP style: (or (and ...)) over input boxes, >= with the variable on the right, arithmetic
    text = """(declare-const X_0 Real)(declare-const Y_0 Real)(declare-const Y_1 Real)
    (assert (or (and (>= X_0 0.0) (<= X_0 1.0)) (and (>= X_0 2.0) (<= X_0 3.0))))
    (assert (>= Y_0 (+ Y_1 (* 2 0.5)))) ; comment"""
    s = vnnlib.parse(text, 1, 2)
    assert len(s.boxes) == 2 and s.output_unsafe(np.array([[2.0, 1.0], [1.5, 1.0]])).tolist() == [True, False]


@pytest.mark.parametrize("text, msg", [
    ("(declare-const X_0 Real)(assert (<= X_0 1.0))", "no lower and upper bound"),
    ("(declare-const X_0 Real)(declare-const Y_0 Real)(assert (<= X_0 1))(assert (>= X_0 0))"
     "(assert (<= (* Y_0 X_0) 1))", "not linear"),
    ("(declare-const X_0 Real)(assert (<= X_0 1)", "unbalanced"),
    ("(declare-const X_0 Real)(declare-const Y_3 Real)(assert (<= X_0 1))(assert (>= X_0 0))(assert (<= Y_3 1))",
     "outputs"),
    ("(declare-const X_0 Real)(assert (<= X_0 1))(assert (>= X_0 0))(assert (<= Y_0 1))", "not declared"),
])
def test_vnnlib_rejects_bad_input(text, msg):
    with pytest.raises(CertifyError, match=msg):
        vnnlib.parse(text, 1, 1)


def _braking(net):
    return vnnlib.load(PROPS / "apollo_dock_braking.vnnlib", net.n_in, net.n_out)


def test_the_properties_are_proved_or_vacuous_on_the_former_policy(former_c_dir):
    """On the PPO-alone policy the braking property is proved; the envelope-limits one cannot be violated by
    any input (the model's output clip bounds every command by its limit), and is reported as vacuous."""
    onnx_path, c_dir = former_c_dir
    net = read_net(onnx_path)
    tn = TorchNet(net, torch.float64)
    with Runner(net, 1) as run:
        for name, verdict in (("apollo_dock_braking", "proved"), ("apollo_envelope_limits", "vacuous")):
            spec = vnnlib.load(PROPS / f"{name}.vnnlib", net.n_in, net.n_out)
            res = _check_property(spec, net, run, tn, c_dir, 512, 0, lambda s: None)
            assert res["verdict"] == verdict, res


def test_the_shipped_policy_is_proved_and_its_quiet_warm_start_refuted(apollo_c_dir, quiet_warm_start_c_dir):
    """The same recipe with and without navigation errors in the warm start's fit: the shipped policy (fitted
    on measured states) is proved on the braking property; the one fitted on exact states flies its final
    approach within millimetres and 1e-4 rad/s of the docked state and, over the property's wider box
    (0.15 m, 0.05 m/s across, 0.005 rad/s), extrapolates to braking beyond 450 N: refuted, with a
    counterexample the generated C confirms."""
    onnx_path, c_dir = apollo_c_dir
    net = read_net(onnx_path)
    with Runner(net, 1) as run:
        res = _check_property(_braking(net), net, run, TorchNet(net, torch.float64), c_dir, 512, 0, lambda s: None)
    assert res["verdict"] == "proved" and "counterexample" not in res, res
    onnx_path, c_dir = quiet_warm_start_c_dir
    net = read_net(onnx_path)
    spec = _braking(net)
    with Runner(net, 1) as run:
        res = _check_property(spec, net, run, TorchNet(net, torch.float64), c_dir, 512, 0, lambda s: None)
    assert res["verdict"] == "refuted", res
    cex = res["counterexample"]
    lo, hi = spec.boxes[0]
    assert np.all(np.array(cex["x"]) >= lo) and np.all(np.array(cex["x"]) <= hi)
    assert cex["confirmed_by_C"] is True and cex["y_C"][0] <= -450.0


def test_planted_wrong_weight_turns_a_proof_into_a_confirmed_counterexample(former_c_dir, tmp_path):
    onnx_path, c_dir = former_c_dir
    net0 = read_net(onnx_path)
    with Runner(net0, 1) as run:
        before = _check_property(_braking(net0), net0, run, TorchNet(net0, torch.float64), c_dir, 512, 0,
                                 lambda s: None)
    assert before["verdict"] == "proved" and "counterexample" not in before
    m = onnx.load(str(onnx_path))
    last = [t for t in m.graph.initializer if t.name.endswith("bias")][-1]   # the output layer's bias
    b = numpy_helper.to_array(last).copy()
    b[0] -= 0.25                                                             # F_x pushed 198 N toward braking
    last.CopyFrom(numpy_helper.from_array(b, last.name))
    planted = tmp_path / "planted.onnx"
    onnx.save(m, str(planted))
    generate(planted, tmp_path / "c", prefix="rpod_policy", precision="float")
    net = read_net(planted)
    spec = _braking(net)
    with Runner(net, 1) as run:
        res = _check_property(spec, net, run, TorchNet(net, torch.float64), tmp_path / "c", 512, 0, lambda s: None)
    assert res["verdict"] == "refuted", res
    cex = res["counterexample"]
    lo, hi = spec.boxes[0]
    x = np.array(cex["x"])
    assert np.all(x >= lo) and np.all(x <= hi)
    assert cex["confirmed_by_C"] is True and cex["c_status"] == 0
    assert cex["y_C"][0] <= -450.0 and cex["y_N"][0] <= -450.0


TINY_BOX = ([-1.0, -1.0, -0.5], [1.0, 0.5, 0.5])


def _tiny_model(tmp_path: Path) -> tuple[Path, Path]:
    rng = np.random.default_rng(2)
    env = {"lo": TINY_BOX[0], "hi": TINY_BOX[1]}
    onnx_path = mlp_onnx(tmp_path / "tiny.onnx", random_weights([3, 8, 6, 2], rng, scale=2.0), act="Tanh",
                         flip=True, out_clip=1.0, scale=np.array([5.0, 2.0]), envelope=env)
    generate(onnx_path, tmp_path / "c", prefix="tiny", precision="float")
    return onnx_path, tmp_path / "c"


def test_cli_writes_the_certificate_and_lists_it_in_the_manifest(tmp_path, capsys):
    onnx_path, c_dir = _tiny_model(tmp_path)
    prop = tmp_path / "p.vnnlib"
    # y0 <= -4: inside the output clip's range [-5, 5] (reachable by the outputs), not by this network on this
    # box (sampled minimum -3.83; the proof is tested by moving the threshold past it below)
    prop.write_text(vnnlib.write(*TINY_BOX, [[(np.array([1.0, 0.0]), -4.0)]]))
    out = tmp_path / "cert.json"
    rc = main(["certify", str(onnx_path), "--c-dir", str(c_dir), "--property", str(prop), "--workers", "1",
               "--max-boxes", "64", "--samples", "2000", "--json", str(out), "--quiet"])
    assert rc == 0
    cert = json.loads((c_dir / "certificate.json").read_text())
    assert json.loads(out.read_text())["floating_point"] == cert["floating_point"]
    man = json.loads((c_dir / "manifest.json").read_text())
    import hashlib

    assert man["files"]["certificate.json"] == hashlib.sha256((c_dir / "certificate.json").read_bytes()).hexdigest()
    assert man["certificate"]["properties"] == {"p": "proved"}
    fp = cert["floating_point"]
    assert all(s <= c for s, c in zip(fp["sampled_max_C_minus_Torch"], fp["C_minus_Torch"]))
    assert cert["sub_boxes"] <= 64 and cert["box"]["lo"] == [-1.0, -1.0, -0.5]
    assert "certified |C-Torch|" in capsys.readouterr().out


def _tiny_verdict(tmp_path: Path, d: float) -> dict:
    onnx_path, c_dir = _tiny_model(tmp_path)
    net = read_net(onnx_path)
    spec = vnnlib.parse(vnnlib.write(*TINY_BOX, [[(np.array([1.0, 0.0]), d)]]), net.n_in, net.n_out)
    with Runner(net, 1) as run:
        return _check_property(spec, net, run, TorchNet(net, torch.float64), c_dir, 512, 0, lambda s: None)


def test_a_threshold_past_the_reachable_minimum_is_refuted(tmp_path):
    """The proof of y0 <= -4 above is not vacuous: at -3.7 (above the sampled minimum) it is refuted by a
    counterexample the generated C confirms."""
    res = _tiny_verdict(tmp_path, -3.7)
    assert res["verdict"] == "refuted" and res["counterexample"]["confirmed_by_C"] is True, res
    assert res["counterexample"]["y_C"][0] <= -3.7


def test_an_unreachable_property_is_vacuous_not_proved(tmp_path):
    """y0 <= -5 (1 + 1e-6) lies beyond the output clip (|y0| <= 5 for every input): reported as vacuous."""
    res = _tiny_verdict(tmp_path, -5.0 * (1 + 1e-6))
    assert res["verdict"] == "vacuous" and res["sub_boxes"] == 0, res
    # just inside the clip's range the property is checked again (and proved: the network stays above -3.83)
    assert _tiny_verdict(tmp_path, -4.99)["verdict"] == "proved"


def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, apollo_c_dir):
    onnx_path, c_dir = _tiny_model(tmp_path)
    bad_box = tmp_path / "box.json"
    bad_box.write_text('{"lo": [0, 0], "hi": [1, 1]}')
    other_onnx = apollo_c_dir[0]
    for argv, msg in (
        (["certify", str(onnx_path), "--c-dir", str(c_dir), "--box", str(bad_box)], "need 3 numbers"),
        (["certify", str(other_onnx), "--c-dir", str(c_dir)], "generated from another model"),
        (["certify", str(tmp_path / "nope.onnx"), "--c-dir", str(c_dir)], "no such file"),
        (["certify", str(onnx_path), "--c-dir", str(c_dir), "--property", str(tmp_path / "nope.vnnlib")],
         "cannot read"),
    ):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("rpod certify: error:") and msg in err and "\n" not in err, err
        assert not (c_dir / "certificate.json").exists()


def test_certificate_does_not_depend_on_the_worker_count(tmp_path):
    from rpod.sil.certificate import certify

    onnx_path, c_dir = _tiny_model(tmp_path)
    a = certify(onnx_path, c_dir, workers=1, max_leaves=80, samples=1000)
    b = certify(onnx_path, c_dir, workers=2, max_leaves=80, samples=1000)
    assert a["run"]["workers"] == 1 and b["run"]["workers"] == 2 and a["sub_boxes"] > 32
    a.pop("run"), b.pop("run")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_cli_unreachable_ray_cluster_is_a_one_line_error(tmp_path, capsys, ray_module):
    onnx_path, c_dir = _tiny_model(tmp_path)
    assert main(["certify", str(onnx_path), "--c-dir", str(c_dir), "--ray", "127.0.0.1:1", "--samples", "200"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("rpod certify: error: cannot reach the Ray cluster at 127.0.0.1:1") and "\n" not in err
    assert not (c_dir / "certificate.json").exists()


def test_certificate_section_in_the_c_readme_is_refreshed_and_codegen_still_replaces_the_dir(tmp_path):
    from rpod.certify.cert_summary import README_BEGIN, README_END, markdown
    from rpod.sil.certificate import certify

    onnx_path, c_dir = _tiny_model(tmp_path)
    generated = (c_dir / "README.md").read_text()
    for _ in range(2):  # a second run replaces the section, it does not add one
        cert = certify(onnx_path, c_dir, workers=1, max_leaves=40, samples=500)
    readme = (c_dir / "README.md").read_text()
    assert readme.startswith(generated.rstrip("\n")) and readme.count(README_BEGIN) == 1 == readme.count(README_END)
    assert "certificate.json" in readme.split(README_BEGIN)[1]
    man = json.loads((c_dir / "manifest.json").read_text())
    import hashlib

    for name in ("README.md", "certificate.json"):
        assert man["files"][name] == hashlib.sha256((c_dir / name).read_bytes()).hexdigest()
    assert man["certificate"]["C_minus_N_over_tolerance_max"] == pytest.approx(
        max(c / t for c, t in zip(cert["floating_point"]["C_minus_N"], cert["floating_point"]["tolerance"])))
    # the directory is still an unchanged output of the generator: regenerating replaces it (certificate dropped)
    generate(onnx_path, c_dir, prefix="tiny", precision="float")
    assert not (c_dir / "certificate.json").exists() and (c_dir / "README.md").read_text() == generated
    # the SIL report's section names every output with its certified bounds and the property verdicts
    text = markdown(cert)
    fp = cert["floating_point"]
    for j, name in enumerate(cert["model"]["outputs"]):
        assert f"| {name} | {fp['tolerance'][j]:.3g} | {fp['C_minus_Torch'][j]:.3g} |" in text
    assert fp["sil_tolerance"]["statement"] in text and f"{cert['sub_boxes']:,} sub-boxes" in text


def test_navigation_errors_are_the_scenarios(apollo_c_dir):
    """The certificate's navigation-error perturbation is the scenario file's [dispersions] (read here with
    tomllib), per input by its unit: r, v, omega per axis, the attitude as a rotation."""
    import math
    import tomllib

    from rpod.certify.jacobian import quaternion_step
    from rpod.common.paths import DEFAULT_CONFIG
    from rpod.sil.certificate import _nav_perturbation

    d = tomllib.loads(DEFAULT_CONFIG.read_text())["dispersions"]
    nav = _nav_perturbation(read_net(apollo_c_dir[0]))
    want = [d["nav_position_m"]] * 3 + [d["nav_velocity_m_s"]] * 3 + [0.0] * 4 + [math.radians(d["nav_rate_deg_s"])] * 3
    np.testing.assert_array_equal(nav["per_axis"], want)
    assert nav["quaternion"] == [6, 7, 8, 9] and nav["quaternion_step"] == quaternion_step(d["nav_attitude_deg"])
