"""`rpod certify` on int16 C (certify/fixed_error.py, sil/qcertificate.py) against the compiled C and the
network in float64: the certifier's integer evaluator equals the C bit for bit, its bound holds on sampled,
corner and adversarial states of the envelope and of small boxes (where it is tight), it follows the
integers (a planted wrong shift raises the bound with the error), and edited C is refused."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from codegen_helpers import LIMITS, policy_model, save

from rpod.certify import fixed_error as FE
from rpod.certify.netread import CertifyError, evaluate, read_net
from rpod.common.errors import RpodError
from rpod.export.codegen.generate import generate
from rpod.sil.certificate import certify
from rpod.sil.controllers import CController
from rpod.sil.qcertificate import integer_model

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def q16(tmp_path_factory):
    root = tmp_path_factory.mktemp("cert_q16")
    onnx_path = save(policy_model(seed=4), root / "p.onnx")
    generate(onnx_path, root / "c", precision="int16")
    man = json.loads((root / "c" / "manifest.json").read_text())
    net = read_net(onnx_path)
    lo, hi = net.envelope
    return {"onnx": onnx_path, "dir": root / "c", "man": man, "net": net, "lo": lo, "hi": hi,
            "model": integer_model(onnx_path, root / "c", man), "c": CController(root / "c")}


def _inside(m, x: np.ndarray) -> np.ndarray:
    """States whose hemisphere test clears the flip margin (the certified region)."""
    w = m["net"].ops[0].weight[:, 0]
    margin = FE.flip_margin(m["model"], w, m["lo"], m["hi"])
    return x[np.abs(x.astype(np.float64) @ w) > margin]


def _adversarial(m, lo, hi) -> np.ndarray:
    """Corners of [lo, hi] pushing each first-layer unit and each output's linearisation to its extremes."""
    net = m["net"]
    first = next(op for op in net.ops if op.kind == "dense" and op.weight.shape[1] > 1)
    xs = []
    for j in range(first.weight.shape[1]):
        for s in (1.0, -1.0):
            xs.append(np.where(s * first.weight[:, j] > 0, hi, lo))
    mid = (lo + hi) / 2
    eps = 1e-3 * (hi - lo)
    base = evaluate(net, mid[None])[0]
    grad = np.array([(evaluate(net, (mid + eps[i] * np.eye(len(mid))[i])[None])[0] - base) for i in range(len(mid))])
    for k in range(net.n_out):
        for s in (1.0, -1.0):
            xs.append(np.where(s * grad[:, k] > 0, hi, lo))
    return np.clip(np.array(xs), lo, hi).astype(np.float32)


def _errors(m, x: np.ndarray) -> np.ndarray:
    out, status = m["c"].run(x)
    assert np.all(status == 0)
    return np.abs(out.astype(np.float64) - evaluate(m["net"], x.astype(np.float64)))


def test_integer_evaluator_is_bit_identical_to_the_c(q16):
    rng = np.random.default_rng(1)
    lo, hi = q16["lo"], q16["hi"]
    x = np.concatenate([rng.uniform(lo, hi, (20000, lo.size)), rng.uniform(2 * lo, 2 * hi, (2000, lo.size))])
    x = x.astype(np.float32)
    out, _ = q16["c"].run(x)
    assert np.array_equal(out.view(np.uint32), FE.run(q16["model"], x).astype(np.float32).view(np.uint32))


def test_certificate_of_an_int16_directory_holds_and_refines_the_manifests_bound(q16, tmp_path):
    d = tmp_path / "c"
    shutil.copytree(q16["dir"], d)
    cert = certify(q16["onnx"], d, samples=4000, int16_leaves=32)
    fp = cert["fixed_point"]
    bound = np.array(fp["C_minus_N"])
    assert cert["model"]["precision"] == "int16" and fp["bit_identical_states"] >= 4000
    man = json.loads((d / "manifest.json").read_text())
    assert man["certificate"]["precision"] == "int16" and "certificate.json" in man["files"]
    assert json.loads((d / "certificate.json").read_text()) == cert
    lo, hi = q16["lo"], q16["hi"]
    rng = np.random.default_rng(6)
    corners = np.where(rng.random((5000, lo.size)) < 0.5, lo, hi)
    x = _inside(q16, np.concatenate([rng.uniform(lo, hi, (30000, lo.size)), corners]).astype(np.float32))
    x = np.concatenate([x, _inside(q16, _adversarial(q16, lo, hi))])
    x = x[np.all((x >= lo) & (x <= hi), axis=1)]
    err = _errors(q16, x).max(0)
    assert np.all(err <= bound) and np.all(err > 0)
    stated = np.array(man["fixed_point"]["certified_bound"])  # the same engine on the envelope as one box ...
    assert np.all(bound <= stated) and fp["manifest_bound"] == stated.tolist()  # ... which the sub-boxes refine
    assert np.all(np.array(fp["at_a_point"]) < bound)


def test_the_manifests_bound_is_the_certifiers_on_the_envelope(q16):
    """One bound engine: the number `rpod codegen --precision int16` writes is certify/fixed_error's on the
    binary32 envelope as one box, for the integers the directory's C holds."""
    env = q16["man"]["envelope"]
    lo32, hi32 = (np.array(env[k], dtype=np.float32).astype(np.float64) for k in ("lo", "hi"))
    stated = np.array(q16["man"]["fixed_point"]["certified_bound"])
    assert np.array_equal(stated, FE.box_bound(q16["net"], q16["model"], lo32, hi32))
    assert q16["man"]["fixed_point"]["flip_margin"] == FE.flip_margin(q16["model"], q16["net"].ops[0].weight[:, 0],
                                                                     lo32, hi32)


def test_bound_holds_and_is_tight_on_small_boxes(q16):
    """On boxes of 1 % of the envelope's width the bound is within a small factor of the worst sampled
    error (the sampled worst, not the average, and the bound must still cover it)."""
    rng = np.random.default_rng(3)
    lo, hi = q16["lo"], q16["hi"]
    ratios = []
    for _ in range(6):
        c = rng.uniform(lo, hi)
        blo, bhi = np.maximum(c - 0.005 * (hi - lo), lo), np.minimum(c + 0.005 * (hi - lo), hi)
        bound = FE.bound_over_box(q16["net"], q16["model"], blo, bhi, LIMITS, max_leaves=1)["bound"]
        x = rng.uniform(blo, bhi, (4000, lo.size)).astype(np.float32)
        x = _inside(q16, x[np.all((x >= blo) & (x <= bhi), axis=1)])
        x = np.concatenate([x, _inside(q16, _adversarial(q16, blo, bhi))])
        err = _errors(q16, x[np.all((x >= blo) & (x <= bhi), axis=1)]).max(0)
        assert np.all(err <= bound)
        live = err > 0  # an output saturated on the whole box has no error at all
        ratios.append((bound[live] / err[live]).max(initial=0.0))
    assert 1.0 < max(ratios) < 25  # affine forms: about 10 on the policy-shaped test model


def _shifted(model: FE.IntModel, layer: int, channel: int) -> FE.IntModel:
    from dataclasses import replace

    layers = list(model.layers)
    sh = layers[layer].shift.copy()
    sh[channel] += 1
    layers[layer] = replace(layers[layer], shift=sh)
    return replace(model, layers=layers, _seg_err=None, _range=None)


def test_a_wrong_shift_in_the_integers_raises_the_bound_with_the_error(q16):
    """The bound is computed from the integers: with one hidden channel's shift one too large, the error
    grows and the certified bound grows with it and still holds."""
    lo, hi = q16["lo"], q16["hi"]
    good = FE.bound_over_box(q16["net"], q16["model"], lo, hi, LIMITS, max_leaves=1)["bound"]
    bad_model = _shifted(q16["model"], 1, 0)
    bad = FE.bound_over_box(q16["net"], bad_model, lo, hi, LIMITS, max_leaves=1)["bound"]
    rng = np.random.default_rng(9)
    x = _inside(q16, rng.uniform(lo, hi, (20000, lo.size)).astype(np.float32))
    x = x[np.all((x >= lo) & (x <= hi), axis=1)]
    real = evaluate(q16["net"], x.astype(np.float64))
    err_bad = np.abs(FE.run(bad_model, x) - real).max(0)
    err_good = np.abs(FE.run(q16["model"], x) - real).max(0)
    assert np.all(err_bad <= bad) and np.any(err_bad > 5 * err_good)
    assert np.all(bad > good)


def test_a_planted_defect_in_the_integers_fails_the_bit_identity_or_the_bound(q16):
    """A wrong weight code in the integer model: the certifier's evaluator no longer equals the C (the
    check every certificate runs). A wrong requantisation shift, evaluated as the integers say: its error
    breaks the correct integers' certified bound on a small box (the bound is tight there)."""
    from dataclasses import replace

    from rpod.sil.qcertificate import check_against_c

    lo, hi = q16["lo"], q16["hi"]
    rng = np.random.default_rng(12)
    x = _inside(q16, rng.uniform(lo, hi, (4000, lo.size)).astype(np.float32))
    check_against_c(q16["model"], q16["dir"], x)  # the correct integers pass
    layers = list(q16["model"].layers)
    wq = layers[1].wq.copy()
    wq[3, 7] += 64
    bad_weight = replace(q16["model"], layers=layers[:1] + [replace(layers[1], wq=wq)] + layers[2:])
    with pytest.raises(CertifyError, match="differs from the integer model"):
        check_against_c(bad_weight, q16["dir"], x)
    bad_shift = _shifted(q16["model"], 2, 0)
    c = rng.uniform(lo, hi)
    blo, bhi = np.maximum(c - 0.005 * (hi - lo), lo), np.minimum(c + 0.005 * (hi - lo), hi)
    bound = FE.box_bound(q16["net"], q16["model"], blo, bhi)
    xs = _inside(q16, rng.uniform(blo, bhi, (2000, lo.size)).astype(np.float32))
    xs = xs[np.all((xs >= blo) & (xs <= bhi), axis=1)]
    real = evaluate(q16["net"], xs.astype(np.float64))
    assert np.all(np.abs(FE.run(q16["model"], xs) - real).max(0) <= bound)
    assert np.any(np.abs(FE.run(bad_shift, xs) - real).max(0) > bound)


def test_edited_c_is_refused(q16, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(q16["dir"], d)
    src = d / "rpod_policy.c"
    text = src.read_text()
    m = re.search(r"static const uint8_t k_l2_sh\[\d+\] = \{\s*(\d+)u", text)
    src.write_text(text[:m.start(1)] + str(int(m.group(1)) + 1) + text[m.end(1):])
    # first line of defence: the file no longer matches its manifest
    with pytest.raises(RpodError, match="rpod_policy.c"):
        certify(q16["onnx"], d, samples=100, int16_leaves=1)
    # second, with the manifest re-hashed to match the edit: the certifier regenerates the C from the
    # quantiser's integers and refuses a directory that is not what they generate
    man = json.loads((d / "manifest.json").read_text())
    man["files"]["rpod_policy.c"] = hashlib.sha256(src.read_bytes()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(CertifyError, match="is not what `rpod codegen --precision int16` generates"):
        certify(q16["onnx"], d, samples=100, int16_leaves=1)
    assert not (d / "certificate.json").exists()


def test_cli_certifies_an_int16_directory(q16, tmp_path):
    import subprocess

    d = tmp_path / "c"
    shutil.copytree(q16["dir"], d)
    r = subprocess.run([str(ROOT / ".venv" / "bin" / "rpod"), "certify", str(q16["onnx"]), "--c-dir", str(d),
                        "--int16-boxes", "1", "--samples", "500", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "int16 certificate over" in r.stdout and "certified |C-N|" in r.stdout
    cert = json.loads((d / "certificate.json").read_text())
    assert cert["model"]["precision"] == "int16" and cert["sub_boxes"] == 1
    r = subprocess.run([str(ROOT / ".venv" / "bin" / "rpod"), "certify", str(q16["onnx"]), "--c-dir", str(d),
                        "--int16-boxes", "0"], capture_output=True, text=True)
    assert r.returncode != 0 and "--int16-boxes" in r.stderr and "Traceback" not in r.stderr
