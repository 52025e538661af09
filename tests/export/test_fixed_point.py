"""`rpod codegen --precision int16`: the integer controller against independent references.

- the real-arithmetic network the quantiser works from equals ONNX Runtime on the same model;
- the generated C equals the numpy integer model bit for bit (host, and Cortex-M3/M4F/M7 in QEMU,
  the M4 DSP path (__smlad) and its portable fallback alike);
- |C - network in float64| stays within the certified bound on sampled, box-corner and per-layer
  adversarial inputs of the envelope; the integer tanh's stated error holds over every input code;
- accumulators stay inside their proven bounds, and within int32, at box corners and far outside;
- the status contract (NaN/Inf, NULL, out of envelope), strict flags, no floating-point call;
- closed loop: the shipped policy's int16 C docks from the testing range.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from codegen_helpers import LIMITS, STRICT_FLAGS, ort_run, policy_model, relu_sigmoid_model, save

from rpod.certify.netread import read_net
from rpod.export.codegen import emit_int16 as qcodegen
from rpod.export.codegen import passes
from rpod.export.codegen import quantize as Q
from rpod.export.codegen.generate import generate
from rpod.export.codegen.ir import CodegenError
from rpod.export.codegen.parse import build_program, load_model
from rpod.sil.controllers import CController

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "apollo" / "policy.pt"


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """The exporter's contract (flip, normalisation, clip, 13-130-88-60-6 tanh MLP, clip, limits) as int16 C."""
    root = tmp_path_factory.mktemp("q16")
    onnx_path = save(policy_model(seed=4), root / "p.onnx")
    manifest = generate(onnx_path, root / "c", precision="int16")
    prog = passes.optimise(build_program(load_model(onnx_path)))
    net = Q.lower(prog)
    env = manifest["envelope"]
    lo = np.array(env["lo"], dtype=np.float32).astype(np.float64)
    hi = np.array(env["hi"], dtype=np.float32).astype(np.float64)
    q, cert = Q.choose(net, lo, hi, read_net(onnx_path))
    return {"onnx": onnx_path, "dir": root / "c", "manifest": manifest, "net": net, "q": q, "cert": cert,
            "lo": lo, "hi": hi, "c": CController(root / "c")}


def _samples(m, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(m["lo"], m["hi"], (n, len(m["lo"]))).astype(np.float32)


def _corners(m, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, 2, (n, len(m["lo"]))).astype(bool)
    return np.where(pick, m["hi"], m["lo"]).astype(np.float32)


def _adversarial(m) -> np.ndarray:
    """Per first-layer unit, the two envelope corners that maximise and minimise its pre-activation
    (flip branch taken into account by trying both signs of the quaternion part), and the corners that
    push each output's linearisation at the box centre to its extremes."""
    net, lo, hi = m["net"], m["lo"], m["hi"]
    xs = []
    w1 = net.layers[0].w * net.front.a[:, None]  # d pre / d x through the normalisation
    for j in range(w1.shape[1]):
        for s in (1.0, -1.0):
            xs.append(np.where(s * w1[:, j] > 0, hi, lo))
    mid = (lo + hi) / 2
    eps = 1e-3 * (hi - lo)
    base = net.forward(mid[None])[0]
    for k in range(net.n_out):
        g = np.array([(net.forward((mid + eps * np.eye(len(mid))[i])[None])[0, k] - base[k]) for i in range(len(mid))])
        for s in (1.0, -1.0):
            xs.append(np.where(s * g > 0, hi, lo))
    return np.array(xs, dtype=np.float32)


def _away_from_flip(m, x: np.ndarray) -> np.ndarray:
    """Inputs whose hemisphere test is clear of the certified flip margin (where the bound is stated)."""
    f = m["net"].front
    if f.flip_w is None:
        return x
    return x[np.abs(x.astype(np.float64) @ f.flip_w) > m["cert"]["flip_margin"]]


# ------------------------------------------------------------------------------------------ references
def test_real_network_equals_onnxruntime(model):
    x = np.concatenate([_samples(model, 4000, 1), _corners(model, 500, 2)])
    got = model["net"].forward(x.astype(np.float64))
    want = ort_run(model["onnx"], x)
    assert np.all(np.abs(got - want) <= 1e-5 * LIMITS)


def test_c_is_bit_identical_to_the_integer_model(model):
    rng = np.random.default_rng(3)
    wild = (rng.normal(size=(3000, 13)) * 10.0 ** rng.integers(-40, 38, (3000, 13))).astype(np.float32)
    special = np.array([[0.0] * 13, [-0.0] * 13, [np.float32(3.4e38)] * 13, [-np.float32(3.4e38)] * 13,
                        [1e-45] * 13, [np.nan] + [0.0] * 12, [0.0] * 12 + [np.inf]], dtype=np.float32)
    x = np.concatenate([_samples(model, 20000, 4), _corners(model, 2000, 5), wild, special])
    out, status = model["c"].run(x)
    ref, ref_status = Q.run(model["q"], x)
    assert np.array_equal(out.view(np.uint32), ref.view(np.uint32))
    assert np.array_equal(status, ref_status)
    assert set(status.tolist()) == {-1, 0, 1}


def test_the_64_bit_input_shift_gives_the_same_bits_as_the_high_word(model, monkeypatch, tmp_path):
    """The input map's two forms (rpod_q_affine): a model whose shifts are all >= 32 gets the high-word
    form (the one every other test runs); the 64-bit shift, generated when some shift is below 32, forced on
    the same model must give the integer model's bits too."""
    assert np.all(model["q"].inp.S >= 32) and qcodegen.input_hi_word(model["q"])
    assert "int32_t rpod_q_affine" in (model["dir"] / "rpod_qmlp.h").read_text()
    monkeypatch.setattr(qcodegen, "input_hi_word", lambda q: False)
    generate(model["onnx"], tmp_path / "c", precision="int16")
    assert "int64_t rpod_q_affine" in (tmp_path / "c" / "rpod_qmlp.h").read_text()
    x = np.concatenate([_samples(model, 4000, 21), _corners(model, 500, 22),
                        _samples(model, 500, 23) * np.float32(40.0)])  # far outside: the clamp
    out, status = CController(tmp_path / "c").run(x)
    ref, ref_status = Q.run(model["q"], x)
    assert np.array_equal(out.view(np.uint32), ref.view(np.uint32)) and np.array_equal(status, ref_status)


def test_integer_tanh_error_is_the_stated_one_over_every_code():
    """Against math.tanh independently, at every Q16 code of [-8.5, 8.5] (the function is odd, saturated
    beyond 8): the worst error equals the stated number, which is within the analytic budget: half an
    output code + linear interpolation h^2/8 max|tanh''| (h = 2^-6, max|tanh''| = 4/(3 sqrt 3)) + half a
    Q15 table code."""
    import math

    for frac in (12, 15):
        z = np.arange(-(17 << 15), (17 << 15) + 1, dtype=np.int64)
        y = Q.tanh_q(z, frac)
        exact = np.array([math.tanh(v) for v in (z[::97] / 65536.0)])
        err_sampled = np.abs(y[::97] / 2.0**frac - exact).max()
        err_all = np.abs(y / 2.0**frac - np.tanh(z / 65536.0)).max()
        stated = Q.tanh_q_error(frac)
        assert err_sampled <= stated + 1e-15 and abs(err_all - stated) <= 1e-12
        assert stated <= 2.0 ** -(frac + 1) + 2.0**-12 / 8 * 4 / (3 * math.sqrt(3)) + 2.0**-16
        assert np.array_equal(Q.tanh_q(-z, frac), -y)  # odd


def test_c_tanh_kernel_equals_the_model_over_every_code(model, tmp_path):
    """rpod_q_tanh1 of the generated rpod_qmlp.h with the generator's tables (base with the rounding
    constant, slopes, |z| clamped below 8.0), driven over all Q16 codes in [-9, 9], equals tanh_q."""
    prog = tmp_path / "t.c"
    prog.write_text("""
#include <stdio.h>
#include "rpod_qmlp.h"
int main(void) {
    static int32_t tab[1024];
    uint32_t out_shift; int32_t z; unsigned long long sum = 0u; int k;
    if (scanf("%u", &out_shift) != 1) return 2;
    for (k = 0; k < 1024; ++k) { if (scanf("%d", &tab[k]) != 1) return 2; }
    for (z = -(9 << 16); z <= (9 << 16); ++z) {
        /* acc >> 1 = z: the per-channel requantisation shift of the kernel */
        const int16_t a = rpod_q_tanh1(2 * z, 1u, out_shift, tab);
        const int16_t b = rpod_q_tanh1(-2 * z, 1u, out_shift, tab);
        sum = sum * 1000003ull + (unsigned long long)(uint16_t)a + 7ull * (uint16_t)b;
    }
    printf("%llu\\n", sum);
    return 0;
}
""")
    exe = tmp_path / "t"
    subprocess.run(["gcc", "-O2", *STRICT_FLAGS, "-Wno-missing-prototypes", f"-I{model['dir']}", str(prog), "-o",
                    str(exe)],
                   check=True, capture_output=True, text=True)
    z = np.arange(-(9 << 16), (9 << 16) + 1, dtype=np.int64)
    # the kernel is generated for the model's hidden format (here Q12: out_shift 3)
    for out_shift in (15 - model["q"].fh,):
        base, slope, _ = qcodegen._tanh_tables(out_shift)
        table = " ".join(str(v) for v in [out_shift, *[e for pair in zip(base, slope) for e in pair]])
        got = subprocess.run([str(exe)], input=table, check=True, capture_output=True, text=True).stdout.strip()
        a, b = Q.tanh_q(z, 15 - out_shift) & 0xFFFF, Q.tanh_q(-z, 15 - out_shift) & 0xFFFF
        want = 0
        for u, v in zip(a.tolist(), b.tolist()):
            want = (want * 1000003 + u + 7 * v) % 2**64
        assert int(got) == want


# ------------------------------------------------------------------------------------------ error bound
def test_certified_bound_holds_on_sampled_corner_and_adversarial_inputs(model):
    bound = np.array(model["manifest"]["fixed_point"]["certified_bound"])
    assert np.allclose(bound, model["cert"]["bound"]) and np.all(bound > 0)
    x = _away_from_flip(model, np.concatenate([_samples(model, 30000, 6), _corners(model, 5000, 7),
                                               _adversarial(model)]))
    assert len(x) > 30000
    out, status = model["c"].run(x)
    assert np.all(status == 0)
    err = np.abs(out.astype(np.float64) - model["net"].forward(x.astype(np.float64)))
    assert np.all(err <= bound), (err.max(0), bound)
    assert np.all(err.max(0) > 0)  # the comparison is not vacuous: the controllers differ, within the bound


def test_measured_error_is_far_inside_the_bound_and_small(model):
    x = _samples(model, 20000, 8)
    out, _ = model["c"].run(x)
    err = np.abs(out.astype(np.float64) - model["net"].forward(x.astype(np.float64))).max(0)
    assert np.all(err <= 2e-3 * LIMITS)


def test_accumulators_proven_and_actual_within_int32(model):
    q = model["q"]
    for ql in q.layers:  # the proof, redone in Python integers from the emitted parameters
        inputs = ql.n_in_pad
        assert ql.wq.shape == (inputs, ql.n_out_pad)
        for j in range(ql.n_out_pad):
            assert int(abs(int(ql.bq[j]))) + sum(abs(int(w)) * 32768 for w in ql.wq[:, j]) >= int(ql.acc_bound[j])
        assert int(ql.acc_bound.max()) <= 2**31 - 1
        assert np.abs(ql.wq).max() <= 32767
    x = np.concatenate([_corners(model, 4000, 9), _samples(model, 2000, 10) * np.float32(1e6)])
    _, _, trace = Q.run(q, x, with_layers=True)
    h = trace[0]
    for ql, nxt in zip(q.layers, trace[1:]):
        hp = np.zeros((len(h), ql.n_in_pad), dtype=np.int64)
        hp[:, :ql.n_in] = h[:, :ql.n_in]
        acc = hp @ ql.wq + ql.bq
        assert np.all(np.abs(acc) <= ql.acc_bound)
        h = nxt
    assert np.abs(trace[0]).max() <= 32767


# ------------------------------------------------------------------------------------------ contract
def test_status_contract_and_saturation(model):
    c = model["c"]
    x = _samples(model, 4, 11)
    x[0, 3], x[1, 7], x[2, 12] = np.nan, np.inf, -np.inf
    out, st = c.run(x)
    assert st.tolist()[:3] == [-1, -1, -1] and st[3] == 0 and np.all(out[:3] == 0.0)
    far = _samples(model, 500, 12) * np.float32(1e4)
    far[:, 6:10] = _samples(model, 500, 13)[:, 6:10]
    out, st = c.run(far)
    assert np.all(st == 1) and np.all(np.isfinite(out)) and np.all(np.abs(out) <= LIMITS.astype(np.float32))
    big = np.full((1, 13), np.finfo(np.float32).max, dtype=np.float32)
    out, st = c.run(big)
    assert st[0] == 1 and np.all(np.abs(out) <= LIMITS.astype(np.float32))
    lib, ffi = c.lib, c.ffi
    o = ffi.new("float[6]", [1.0] * 6)
    assert lib.rpod_policy_step(ffi.NULL, o) == -3 and list(o) == [0.0] * 6
    assert lib.rpod_policy_step(ffi.new("float[13]"), ffi.NULL) == -3


def test_manifest_and_files(model):
    m = model["manifest"]
    assert m["options"]["precision"] == "int16"
    assert set(m["files"]) >= {"rpod_policy.c", "rpod_policy.h", "rpod_qmlp.h", "Makefile"}
    assert "rpod_mlp.h" not in m["files"]
    fp = m["fixed_point"]
    assert fp["weight_bytes"] <= 40 * 1024 and fp["tanh"]["max_abs_err"] == Q.tanh_q_error(fp["formats"]["hidden"])
    assert len(fp["certified_bound"]) == 6 and all(v > 0 for v in fp["certified_bound"])
    assert json.loads((model["dir"] / "manifest.json").read_text()) == m
    import re

    text = (model["dir"] / "rpod_policy.c").read_text() + (model["dir"] / "rpod_qmlp.h").read_text()
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)  # code only
    assert "malloc" not in text and "double" not in text
    assert not re.findall(r"\bstatic\s+(?!const\b|inline\b)", text)  # no mutable static state
    assert not re.findall(r"\bfloat\s+\w+\s*[*/+-]=|\(float\)", text)  # no float arithmetic or casts


def test_strict_flags_no_undefined_symbols_and_no_float_arithmetic(model, require_tool, tmp_path):
    d = model["dir"]
    for cc in ("gcc", "clang"):
        require_tool(cc)
        subprocess.run([cc, *STRICT_FLAGS, "-O2", "-c", str(d / "rpod_policy.c"), "-o", str(tmp_path / f"{cc}.o")],
                       check=True, capture_output=True, text=True)
    r = subprocess.run(["make", "-C", str(d), "check-symbols"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    require_tool("arm-none-eabi-gcc")
    obj = tmp_path / "m3.o"
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m3", "-mthumb", *STRICT_FLAGS, "-O2", "-c",
                    str(d / "rpod_policy.c"), "-o", str(obj)], check=True, capture_output=True, text=True)
    undefined = subprocess.run(["arm-none-eabi-nm", "-u", str(obj)], capture_output=True, text=True).stdout
    assert undefined.strip() == ""  # no __aeabi_f* soft-float routine, no libc
    obj4 = tmp_path / "m4.o"
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard",
                    *STRICT_FLAGS, "-O2", "-c", str(d / "rpod_policy.c"), "-o", str(obj4)], check=True)
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(obj4)], capture_output=True, text=True).stdout
    ops = [ln.split("\t")[2].split()[0] for ln in dis.splitlines() if ln.count("\t") >= 2]
    assert "smlad" in ops
    assert not [o for o in ops if o.startswith("v") and o not in ("vmov",)]  # no FPU arithmetic at all


def test_refuses_unsupported_graphs_and_a_model_without_envelope(tmp_path):
    bad = relu_sigmoid_model()
    bad.graph.node[2].op_type, bad.graph.node[2].name = "Abs", "act0_abs"  # a hidden |x|: not an MLP op
    with pytest.raises(CodegenError, match="--precision int16: op Abs at node 'act0_abs' is not supported"):
        generate(save(bad, tmp_path / "r.onnx"), tmp_path / "r", precision="int16")
    with pytest.raises(CodegenError, match="needs the validated input envelope"):
        generate(save(relu_sigmoid_model(), tmp_path / "s.onnx"), tmp_path / "s", precision="int16")
    with pytest.raises(CodegenError, match="needs the validated input envelope"):
        generate(save(policy_model(metadata=False), tmp_path / "n.onnx"), tmp_path / "n", precision="int16")
    assert not (tmp_path / "r").exists() and not (tmp_path / "n").exists() and not (tmp_path / "s").exists()
    r = subprocess.run([str(ROOT / ".venv" / "bin" / "rpod"), "codegen", str(tmp_path / "n.onnx"), "--out",
                        str(tmp_path / "n"), "--precision", "int16"], capture_output=True, text=True)
    assert r.returncode != 0 and "envelope" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------------------ targets
@pytest.fixture(scope="module")
def arm_inputs(model):
    rng = np.random.default_rng(14)
    x = np.concatenate([_samples(model, 40, 15), _corners(model, 10, 16),
                        (rng.normal(size=(10, 13)) * 1e3).astype(np.float32)])
    x[-1, 2] = np.nan
    return x


@pytest.mark.parametrize("target", ["cortex-m3", "cortex-m4f", "cortex-m4f-portable", "cortex-m7"])
def test_bit_identical_on_cortex_m(model, arm_inputs, target, tmp_path, require_tool):
    import qemu_arm

    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-system-arm")
    host = qemu_arm.host_lines(model["dir"], arm_inputs, tmp_path / "host")
    got = qemu_arm.run(qemu_arm.build(model["dir"], arm_inputs, tmp_path / target, target), target)
    assert got == host
    ref, st = Q.run(model["q"], arm_inputs)
    want = [" ".join([str(int(s))] + [f"{u:08x}" for u in r.view(np.uint32)]) for r, s in zip(ref, st)]
    assert host == want


def test_instructions_per_call_on_cortex_m(model, arm_inputs, tmp_path, require_tool):
    """Goals: <= 40,000 instructions per call on Cortex-M3 and <= 22,000 on Cortex-M4F and M7 (the paper's
    130-88-60 network, here with random weights; the shipped policy in tests/sil/test_pil.py; the
    load-multiple kernels give about 36,200 and 20,900, the kernels before them 57,700 and 23,800); the DSP
    build costs less than half its portable fallback."""
    import qemu_arm

    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-system-arm")
    x = arm_inputs[:3]
    m3 = qemu_arm.count_instructions(model["dir"], x, tmp_path / "m3", "cortex-m3")
    m4 = qemu_arm.count_instructions(model["dir"], x, tmp_path / "m4", "cortex-m4f")
    m4p = qemu_arm.count_instructions(model["dir"], x, tmp_path / "m4p", "cortex-m4f-portable")
    assert len(m3) == len(m4) == len(m4p) == 3
    m7 = qemu_arm.count_instructions(model["dir"], x, tmp_path / "m7", "cortex-m7")
    assert max(m3) <= 40000
    assert max(m4) <= 22000 and max(m7) <= 22000
    assert max(m4) < 0.5 * min(m4p)


# ------------------------------------------------------------------------------------------ closed loop
@pytest.fixture(scope="module")
def shipped_q16(tmp_path_factory):
    """The shipped policy exported to ONNX and generated as int16 C: (onnx path, C directory)."""
    assert SHIPPED.exists(), f"the shipped policy {SHIPPED} is part of the repository"
    from rpod.export.onnx_export import export_policy

    root = tmp_path_factory.mktemp("shipped_q16")
    export_policy(SHIPPED, root / "p.onnx", n_verify=256)
    generate(root / "p.onnx", root / "c", precision="int16")
    return root / "p.onnx", root / "c"


def test_shipped_policy_int16_docks_in_closed_loop(sc, shipped_q16):
    from rpod.dynamics.initial import edge_cases, initial_states
    from rpod.sim.montecarlo import simulate, summarize

    c = CController(shipped_q16[1])
    x0 = np.concatenate([initial_states(sc, "test", 24, 2026), edge_cases(sc)[::16]])
    res = simulate(c, x0, sc, sc.test_episode_s)
    assert res.docked.all() and not res.collided.any()
    assert summarize(res, sc)["constraint_violations"] == 0  # and keeps every path constraint (issue 12)


def _error_search(c: CController, net, lo: np.ndarray, hi: np.ndarray, margin: float, w: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """max |C - N| per output (N: the ONNX network in float64) over uniform states, box corners and, from
    the 4 worst states of each output, a coordinate search on that output's error (steps of 2^-1 .. 2^-12
    of the box along every input, both ways, the better state kept); states inside the hemisphere test's
    flip margin do not count."""
    from rpod.certify.netread import evaluate

    def err(x):
        x = np.clip(x, lo, hi).astype(np.float32)
        out, status = c.run(x)
        assert np.all(status == 0)
        e = np.abs(out.astype(np.float64) - evaluate(net, x.astype(np.float64)))
        return np.where((np.abs(x.astype(np.float64) @ w) > margin)[:, None], e, 0.0)

    x = np.concatenate([rng.uniform(lo, hi, (20000, lo.size)), np.where(rng.random((4000, lo.size)) < 0.5, lo, hi)])
    e = err(x)
    worst = e.max(0)
    eye = np.eye(lo.size)
    for j in range(e.shape[1]):
        top = np.argsort(-e[:, j])[:4]
        pts, best = x[top].copy(), e[top, j].copy()
        for t in range(1, 13):
            cand = np.concatenate([pts[:, None, :] + sg * (hi - lo) * 2.0 ** -t * eye[None] for sg in (1.0, -1.0)], 1)
            cand = np.clip(cand, lo, hi)
            ce = err(cand.reshape(-1, lo.size))[:, j].reshape(len(pts), -1)
            k = ce.argmax(1)
            better = ce[np.arange(len(pts)), k] > best
            pts[better] = cand[np.arange(len(pts)), k][better]
            best = np.maximum(best, ce.max(1))
        worst[j] = max(worst[j], best.max())
    return worst


def test_shipped_policy_bound_holds_under_search_and_is_within_50x_of_it(shipped_q16):
    """The shipped policy's int16 bound (the manifest's: certify/fixed_error on the envelope as one box)
    contains |C - N| on sampled, corner and searched states, is at most 50x the worst found, and at most
    9 % of the force and 10 % of the torque limits (its level on the shipped policy)."""
    from rpod.certify import fixed_error as FE
    from rpod.sil.qcertificate import integer_model

    onnx_path, c_dir = shipped_q16
    man = json.loads((c_dir / "manifest.json").read_text())
    bound = np.array(man["fixed_point"]["certified_bound"])
    net = read_net(onnx_path)
    lo, hi = (np.array(man["envelope"][k], dtype=np.float32).astype(np.float64) for k in ("lo", "hi"))
    w = net.ops[0].weight[:, 0]
    margin = FE.flip_margin(integer_model(onnx_path, c_dir, man), w, lo, hi)
    worst = _error_search(CController(c_dir), net, lo, hi, margin, w, np.random.default_rng(31))
    assert np.all(worst > 0) and np.all(worst <= bound), (worst, bound)
    assert np.all(bound <= 50 * worst), bound / worst
    # its level on the shipped (warm-started) policy: 3.5-8.3 % of the force and 8.5-9.6 % of the torque limits
    # (the former PPO policy's: 0.67 % and 2.1 %); the goal is 1 %
    assert np.all(bound[:3] <= 0.09 * LIMITS[:3]) and np.all(bound[3:] <= 0.10 * LIMITS[3:]), bound / LIMITS


def _plant_wrong_shift(c_dir: Path, dest: Path, array: str, channel: int) -> Path:
    """A copy of the generated directory whose requantisation shift `array`[channel] is one too large (the
    accumulator of that channel is halved once more: a quantiser that got one scale wrong)."""
    import re
    import shutil

    shutil.copytree(c_dir, dest)
    src = dest / "rpod_policy.c"
    text = src.read_text()
    m = re.search(rf"static const uint8_t {array}\[\d+\] = {{([^}}]*)}}", text)
    values = [int(v.strip().rstrip("u")) for v in m.group(1).split(",")]
    values[channel] += 1
    body = ", ".join(f"{v}u" for v in values)
    src.write_text(text[:m.start(1)] + body + text[m.end(1):])
    return dest


def test_sil_int16_tolerance_is_a_fixed_fraction_that_a_wrong_shift_fails(shipped_q16, tmp_path):
    """rpod sil on an int16 directory: open-loop tolerance = INT16_TOLERANCE_FRACTION x limit, whatever bound
    the manifest states; the shipped C passes it, and the same C with one hidden channel's requantisation
    shift one too large fails it (with a manifest claiming a bound a million times the limits), and its
    error breaks the manifest's certified bound of the correct C as well."""
    from rpod.common.onnx_metadata import INT16_TOLERANCE_FRACTION, TOLERANCE_FRACTION
    from rpod.sil.harness import run_sil

    onnx_path, c_dir = shipped_q16
    r = run_sil(SHIPPED, c_dir, onnx=onnx_path, runs=2, samples=400, latency_calls=50)
    ol = r["open_loop"]
    assert np.allclose(ol["tolerance"], INT16_TOLERANCE_FRACTION * LIMITS)
    assert ol["pass"]
    err = np.array(ol["max_abs_err_c_vs_torch"])
    assert np.any(err > TOLERANCE_FRACTION * LIMITS)  # the float tolerance alone would fail
    bad_dir = _plant_wrong_shift(c_dir, tmp_path / "bad", "k_l2_sh", 0)
    man = json.loads((bad_dir / "manifest.json").read_text())
    certified = np.array(man["fixed_point"]["certified_bound"])
    man["fixed_point"]["certified_bound"] = (1e6 * LIMITS).tolist()
    (bad_dir / "manifest.json").write_text(json.dumps(man))
    bad = run_sil(SHIPPED, bad_dir, onnx=onnx_path, runs=2, samples=400, latency_calls=50,
                  allow_modified_c=True)
    assert not bad["pass"] and not bad["open_loop"]["pass"]
    assert "open_loop.c_vs_torch" in bad["failed"]
    assert np.allclose(bad["open_loop"]["tolerance"], INT16_TOLERANCE_FRACTION * LIMITS)
    bad_err = np.array(bad["open_loop"]["max_abs_err_c_vs_torch"])
    assert np.any(bad_err > certified)  # a check against the certified bound catches the defect too


def test_outside_the_envelope_the_integer_input_saturates_only_where_the_network_clips(model, sc):
    """States outside the envelope (sil.equivalence.outside_states) get WARN and an action as close to
    the network's as inside: the int32 input codes and the Q(fz) first-layer format cover the input clip."""
    from rpod.sil.equivalence import outside_states

    env = model["manifest"]["envelope"]
    x = outside_states(sc, env, 2000, np.random.default_rng(17)).astype(np.float32)
    out, st = model["c"].run(x)
    assert np.all(st == 1)
    inside = _samples(model, 2000, 18)
    e_in = np.abs(model["c"].run(inside)[0] - model["net"].forward(inside.astype(np.float64))).max(0)
    e_out = np.abs(out - model["net"].forward(x.astype(np.float64))).max(0)
    assert np.all(e_out <= 2e-3 * LIMITS) and np.all(e_out <= 10 * e_in)


def test_cortex_m3_replays_a_whole_closed_loop_docking_run_bit_for_bit(sc, shipped_q16, tmp_path, require_tool):
    """Processor-in-the-loop by replay: every state of a SIL docking run of the shipped policy's int16
    controller, fed to the Cortex-M3 build in QEMU, gives the very action (bits) the SIL run applied, so
    the closed loop on the target is the SIL closed loop (the plant is deterministic)."""
    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-system-arm")
    import qemu_arm

    from rpod.dynamics.initial import initial_states
    from rpod.sim.montecarlo import simulate

    c_dir = shipped_q16[1]
    c = CController(c_dir)
    res = simulate(c, initial_states(sc, "test", 1, 7), sc, sc.test_episode_s)
    assert res.docked[0]
    n = int(res.lengths[0])
    states = res.states[0, :n].astype(np.float32)
    got = qemu_arm.run(qemu_arm.build(c_dir, states, tmp_path / "m3", "cortex-m3"), "cortex-m3")
    applied = res.actions[0, :n].astype(np.float32)
    want = [" ".join(["0"] + [f"{u:08x}" for u in a.view(np.uint32)]) for a in applied]
    assert len(got) == n > 50 and got == want
