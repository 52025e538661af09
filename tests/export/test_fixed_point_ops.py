"""`rpod codegen --precision int16` beyond rpod's own network: every MLP the float generator accepts.

Models: three synthetic MLPs that between them use every new op (LeakyRelu, Sigmoid hidden and as output,
Relu, a bias-free MatMul, a diagonal pre-scale MatMul, Clip / Min / Max after an activation and on the
output, an output scale and shift after tanh; a linear hidden layer is refused: certify/fixed_error does not
bound it), the ARCH-COMP 2024 docking network
(configs/reach/arch_docking, its initial set as the envelope) and untrained Stable-Baselines3 PPO, SAC and
TD3 actors exported by rpod's SB3 import. References, independent of the code under test:

- ONNX Runtime for the real-arithmetic network the quantiser lowers to (the folds are exact);
- the numpy integer model (quantize.run) for the C, bit for bit, on the host and on Cortex-M3/M4F/M7;
- the real network in float64 (and the certifier's ONNX reading, certify/netread) for the certified bound
  that the manifest states (certify/fixed_error over the envelope as one box);
- `rpod sil`'s own open-loop comparison with ONNX Runtime, for its int16 tolerance and the certified bound.
"""

from __future__ import annotations

import copy
import json
import re
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
from codegen_helpers import STRICT_FLAGS, act_mlp_model, ort_run, save

from rpod.export.codegen import passes
from rpod.export.codegen import quantize as Q
from rpod.export.codegen.generate import generate
from rpod.export.codegen.ir import CodegenError
from rpod.export.codegen.parse import build_program, load_model
from rpod.sil.controllers import CController

ROOT = Path(__file__).resolve().parents[2]
ARCH = ROOT / "configs" / "reach" / "arch_docking" / "model.onnx"

SYNTHETIC = {
    # front Sub/Div, bias-free MatMul + LeakyRelu, Sigmoid hidden, Relu + Clip, Tanh output, then 2.5 y - 0.5
    "mixed": dict(n_in=5, env_hi=[2, 1, 3, 0.5, 1], seed=1,
                  front=[("Sub", [0.1, -0.2, 0, 0.05, 0]), ("Div", [2, 1, 3, 0.5, 1])],
                  layers=[(12, "LeakyRelu", {"alpha": 0.1, "dense": "MatMul"}, []), (10, "Sigmoid", {}, []),
                          (8, "Relu", {}, [("Clip", 0.0, 0.8)]), (3, "Tanh", {}, [])],
                  tail=[("Mul", 2.5), ("Add", -0.5)]),
    # diagonal pre-scale MatMul, Relu + Min, Tanh + Max, linear output, Sub, Max, Min
    "linear": dict(n_in=4, env_hi=[50, 50, 0.5, 0.5], seed=2, front=[("Diag", [0.02, 0.02, 2, 2])],
                   layers=[(16, "Relu", {}, [("Min", 1.5)]), (8, "Tanh", {}, [("Max", -0.9)]), (2, "", {}, [])],
                   tail=[("Sub", 0.25), ("Max", -0.9), ("Min", 0.75)]),
    # Tanh hidden, Sigmoid output with a Clip
    "sigmoid": dict(n_in=3, env_hi=[1, 1, 8], seed=3,
                    layers=[(10, "Tanh", {}, []), (4, "Sigmoid", {}, [("Clip", 0.1, 0.9)])]),
}
# name: (algorithm, seed, environment, extra arguments); ppo_squash: tanh then the unscaling of a [-1, 1] box,
# which composes to the identity (the bound engine keeps it as a diagonal affine layer)
SB3 = {"ppo": ("PPO", 11, "Pendulum-v1", {"policy_kwargs": {"net_arch": [16, 16]}}),
       "sac": ("SAC", 12, "Pendulum-v1", {"policy_kwargs": {"net_arch": [16, 16]}}),
       "td3": ("TD3", 13, "Pendulum-v1", {"policy_kwargs": {"net_arch": [16, 16]}}),
       "ppo_squash": ("PPO", 14, "MountainCarContinuous-v0",
                      {"use_sde": True, "policy_kwargs": {"squash_output": True, "net_arch": [16]}})}
NAMES = [*SYNTHETIC, "arch", *SB3]


def _onnx_for(name: str, root: Path) -> Path:
    if name in SYNTHETIC:
        return save(act_mlp_model(**SYNTHETIC[name]), root / f"{name}.onnx")
    if name == "arch":  # the ARCH-COMP network with its initial set as the envelope (`rpod envelope`)
        from rpod.export.annotate import annotate_file

        box = root / "arch_box.json"
        box.write_text(json.dumps({"lo": [70, 70, -0.28, -0.28], "hi": [106, 106, 0.28, 0.28],
                                   "output_limits": [1.0, 1.0]}))
        annotate_file(ARCH, box=box, out=root / "arch.onnx")
        return root / "arch.onnx"
    import stable_baselines3 as sb3
    import torch

    from rpod.export.sb3 import export_sb3

    algo, seed, env_id, kwargs = SB3[name]
    torch.set_num_threads(1)
    getattr(sb3, algo)("MlpPolicy", env_id, seed=seed, **kwargs).save(root / f"{name}.zip")
    export_sb3(root / f"{name}.zip", root / f"{name}.onnx", n_verify=256)
    return root / f"{name}.onnx"


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """name -> the model's ONNX, int16 C directory, manifest, real network, integer model and certificate."""
    from rpod.certify.netread import read_net

    root = tmp_path_factory.mktemp("q16ops")
    out = {}
    for name in NAMES:
        onnx_path = _onnx_for(name, root)
        manifest = generate(onnx_path, root / f"c_{name}", precision="int16")
        net = Q.lower(passes.optimise(build_program(load_model(onnx_path))))
        env = manifest["envelope"]
        lo = np.array(env["lo"], dtype=np.float32).astype(np.float64)
        hi = np.array(env["hi"], dtype=np.float32).astype(np.float64)
        q, cert = Q.choose(net, lo, hi, read_net(onnx_path))
        out[name] = {"onnx": onnx_path, "dir": root / f"c_{name}", "manifest": manifest, "net": net, "q": q,
                     "cert": cert, "lo": lo, "hi": hi}
    return out


def _inputs(m, n: int, seed: int) -> np.ndarray:
    """Uniform samples and corners of the envelope (binary32)."""
    rng = np.random.default_rng(seed)
    lo, hi = m["lo"], m["hi"]
    corners = np.where(rng.integers(0, 2, (max(n // 10, 16), len(lo))).astype(bool), hi, lo)
    return np.concatenate([rng.uniform(lo, hi, (n, len(lo))), corners]).astype(np.float32)


def _adversarial(m) -> np.ndarray:
    """Per output, the corners that push its finite-difference gradient at the centre to either extreme."""
    net, lo, hi = m["net"], m["lo"], m["hi"]
    mid, eps = (lo + hi) / 2, 1e-3 * (hi - lo)
    base = net.forward(mid[None])[0]
    xs = []
    for k in range(net.n_out):
        g = np.array([net.forward((mid + eps * np.eye(len(mid))[i])[None])[0, k] - base[k] for i in range(len(mid))])
        xs += [np.where(g > 0, hi, lo), np.where(g < 0, hi, lo)]
    return np.array(xs, dtype=np.float32)


# ------------------------------------------------------------------------------------------ lowering
@pytest.mark.parametrize("name", NAMES)
def test_lowered_network_equals_onnxruntime(models, name):
    """Catches a wrong lowering or fold (a sign of Sub, the sigmoid's halving, a selection MatMul's columns,
    a Min taken as Max, the output scale and shift composed in the wrong order)."""
    m = models[name]
    x = _inputs(m, 3000, 1)
    got = m["net"].forward(x.astype(np.float64))
    want = ort_run(m["onnx"], x)
    assert np.abs(got - want).max() <= 1e-5 * max(1.0, float(np.abs(want).max()))


def test_arch_comp_network_lowers_to_three_tanh_layers_with_the_exact_folds(models):
    """The pre-scale MatMul diag(0.01, 0.01, 2, 2) becomes the input normalisation and the selection MatMul
    the output layer's columns 0 and 2 (exact); nothing else changes."""
    net = models["arch"]["net"]
    assert [L.act for L in net.layers] == ["tanh", "tanh", "tanh"]
    assert np.array_equal(net.front.a, np.array([0.01, 0.01, 2.0, 2.0], dtype=np.float32).astype(np.float64))
    from onnx import numpy_helper

    w = {i.name: numpy_helper.to_array(i).astype(np.float64) for i in onnx.load(str(ARCH)).graph.initializer}
    w_out = w["model/model/fc_out/MatMul/ReadVariableOp:0"]
    assert np.array_equal(net.layers[-1].w, w_out[:, [0, 2]])


def test_folds_are_done_only_where_exact():
    """fold_for_fixed_point leaves an add whose sum is not a binary64 number (1 + 2^-60) and a dense op
    whose matrix mixes columns; it folds a power-of-two division, an exact add and c - y (-W, c - b)."""
    from rpod.export.codegen.ir import Const, Op, Program, Ref, Value

    def prog(ops, n_vals):
        return Program([Value(2, "float")] * n_vals, ops, n_vals - 1, "x", "y", 17, "t", {})

    w = np.eye(2) * 3.0 + np.array([[0.0, 1.0], [0.0, 0.0]])
    dense = Op("dense", 1, [Ref(0)], "d", "MatMul", {"origin": "w"}, weight=w.copy(), bias=np.array([1.0, 1.0]))
    inexact = Op("add", 2, [Ref(1), Const(np.array([2.0**-60]), "c")], "a", "Add")
    p = passes.fold_for_fixed_point(prog([copy.deepcopy(dense), inexact], 3))
    assert [op.kind for op in p.ops] == ["dense", "add"]
    div = Op("div", 2, [Ref(1), Const(np.array([4.0]), "c")], "q", "Div")
    add = Op("add", 3, [Ref(2), Const(np.array([0.5, -0.25]), "c")], "a", "Add")
    p = passes.fold_for_fixed_point(prog([copy.deepcopy(dense), div, add], 4))
    assert [op.kind for op in p.ops] == ["dense"] and p.ops[0].out == 3
    assert np.array_equal(p.ops[0].weight, w / 4) and np.array_equal(p.ops[0].bias, [0.75, 0.0])
    rsub = Op("sub", 2, [Const(np.array([0.5, 2.0]), "c"), Ref(1)], "r", "Sub")  # c - y: -W, c - b
    p = passes.fold_for_fixed_point(prog([copy.deepcopy(dense), rsub], 3))
    assert [op.kind for op in p.ops] == ["dense"]
    assert np.array_equal(p.ops[0].weight, -w) and np.array_equal(p.ops[0].bias, [-0.5, 1.0])
    mix = Op("dense", 2, [Ref(1)], "e", "MatMul", {"origin": "v"}, weight=np.ones((2, 2)))
    p = passes.fold_for_fixed_point(prog([copy.deepcopy(dense), mix], 3))
    assert [op.kind for op in p.ops] == ["dense", "dense"]


# ------------------------------------------------------------------------------------------ the C
@pytest.mark.parametrize("name", NAMES)
def test_c_is_bit_identical_to_the_integer_model(models, name):
    """Catches any kernel that differs from the integer model (a clamp bound, the leaky slope's rounding,
    sigmoid's 2^fh offset, the output affine's rounding, a padded channel left uninitialised)."""
    m = models[name]
    rng = np.random.default_rng(3)
    n = len(m["lo"])
    wild = (rng.normal(size=(2000, n)) * 10.0 ** rng.integers(-40, 38, (2000, n))).astype(np.float32)
    x = np.concatenate([_inputs(m, 10000, 4), wild, _adversarial(m)])
    x[-1, 0] = np.nan
    out, status = CController(m["dir"]).run(x)
    ref, ref_status = Q.run(m["q"], x)
    assert np.array_equal(out.view(np.uint32), ref.view(np.uint32))
    assert np.array_equal(status, ref_status) and {-1, 0, 1} <= set(status.tolist())


@pytest.mark.parametrize("name", ["mixed", "linear", "sigmoid", "sac"])
def test_strict_flags_no_float_and_only_the_kernels_used(models, name, require_tool, tmp_path):
    d = models[name]["dir"]
    for cc in ("gcc", "clang"):
        require_tool(cc)
        subprocess.run([cc, *STRICT_FLAGS, "-O2", "-c", str(d / "rpod_policy.c"), "-o", str(tmp_path / f"{cc}.o")],
                       check=True, capture_output=True, text=True)
    require_tool("arm-none-eabi-gcc")
    obj = tmp_path / "m3.o"
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m3", "-mthumb", *STRICT_FLAGS, "-O2", "-c",
                    str(d / "rpod_policy.c"), "-o", str(obj)], check=True, capture_output=True, text=True)
    assert subprocess.run(["arm-none-eabi-nm", "-u", str(obj)], capture_output=True, text=True).stdout.strip() == ""
    text = re.sub(r"/\*.*?\*/", "", (d / "rpod_policy.c").read_text() + (d / "rpod_qmlp.h").read_text(), flags=re.S)
    assert not re.findall(r"\bstatic\s+(?!const\b|inline\b)", text) and "malloc" not in text
    acts = {L.act for L in models[name]["q"].layers if L.generic}
    for act, kernel in (("leaky_relu", "rpod_q_leaky1"), ("sigmoid", "rpod_q_sigmoid1"), ("relu", "rpod_q_requant1")):
        assert (kernel in text) == (act in acts or (act == "relu" and "linear" in acts)), kernel
    assert ("rpod_q_dense_tanh" in text) == any(L.act == "tanh" and not L.generic for L in models[name]["q"].layers)


# ------------------------------------------------------------------------------------------ the bound
@pytest.mark.parametrize("name", NAMES)
def test_the_manifests_certified_bound_holds(models, name):
    """The manifest's bound is certify/fixed_error's over the envelope as one box (the format's choice, on the
    certifier's reading of the ONNX file): |integer controller - network| within it on samples, corners and
    adversarial inputs, against both the lowered network and the certifier's own evaluation (float64). Catches
    an error rule that drops a term (a requantisation's half code, leaky relu's slope rounding, the output
    affine's coefficient roundings, a clamp gap, a ball left out where a general layer carries the error)."""
    from rpod.certify.netread import evaluate, read_net

    m = models[name]
    x = np.concatenate([_inputs(m, 20000, 5), _adversarial(m)])
    out, _ = Q.run(m["q"], x)
    bound = np.array(m["manifest"]["fixed_point"]["certified_bound"])
    assert m["manifest"]["fixed_point"]["certified_bound"] == [float(v) for v in m["cert"]["bound"]]
    assert np.all(np.isfinite(bound)) and m["manifest"]["fixed_point"]["method"].startswith("certify/fixed_error")
    for ref in (m["net"].forward(x.astype(np.float64)), evaluate(read_net(m["onnx"]), x.astype(np.float64))):
        meas = np.abs(out.astype(np.float64) - ref).max(0)
        assert np.all(meas <= bound), (meas, bound)


# ------------------------------------------------------------------------------------------ SIL and PIL
BOUND_ABOVE_SIL_TOLERANCE = {"linear", "arch"}  # the manifest's bound (one box) > 0.5 % of a limit


@pytest.mark.parametrize("name", NAMES)
def test_sil_passes_and_its_measured_error_is_within_the_certified_bound(models, name):
    from rpod.sil.foreign import run_foreign_sil

    m = models[name]
    r = run_foreign_sil(m["onnx"], m["dir"], samples=2000, latency_calls=200, seed=7)
    ol = r["open_loop"]
    assert r["precision"] == "int16" and ol["pass"], r["failed"]
    assert "(int16), inside the envelope" in ol["tolerance_basis"]
    # |C - ONNX Runtime| <= |C - N| + |N - ONNX Runtime| (float32 inference, far below 1e-5)
    bound = np.array(m["manifest"]["fixed_point"]["certified_bound"])
    assert np.all(np.array(ol["max_abs_err_c_vs_onnx"]) <= bound + 1e-5)
    # a fact, not hidden: over the envelope as one box the bound of these two is above the SIL's tolerance
    # (linear 1.56 x, ARCH-COMP 1.98 x; measured 0.04 x, 0.08 x); `rpod certify` on sub-boxes refines it
    # (ARCH-COMP: under 0.005 with --int16-boxes 256, not with 64)
    assert bool(np.any(bound > np.array(ol["tolerance"]))) == (name in BOUND_ABOVE_SIL_TOLERANCE), bound


def test_sil_fails_a_c_with_a_wrong_activation_clamp(models, tmp_path):
    """A planted defect: the relu layer's clamp in the C starts at int16's bottom instead of 0 (relu gone);
    `rpod sil` (allowing modified C) fails its open-loop check."""
    import shutil

    from rpod.sil.foreign import run_foreign_sil

    m = models["mixed"]
    bad = tmp_path / "bad"
    shutil.copytree(m["dir"], bad)
    c = (bad / "rpod_policy.c").read_text()
    k = [i for i, L in enumerate(m["q"].layers, start=1) if L.act == "relu"][0]
    head, rest = c.split(f"k_l{k}_lo[", 1)
    body, tail = rest.split("};", 1)
    assert re.search(r"\b0\b", body)
    (bad / "rpod_policy.c").write_text(head + f"k_l{k}_lo[" + re.sub(r"\b0\b", "-32767", body) + "};" + tail)
    r = run_foreign_sil(m["onnx"], bad, samples=2000, latency_calls=200, seed=7, allow_modified_c=True)
    assert not r["pass"] and "open_loop.max_abs_err_c_vs_onnx" in r["failed"]


@pytest.mark.parametrize("name", ["mixed", "arch", "sac", "ppo"])
def test_bit_identical_on_cortex_m_through_pil(models, name, require_tool):
    """`rpod pil --open-loop` (run_pil with input vectors: these are not docking policies) on M3, M4F, M7:
    every call's status and output bits equal the host build's, and the host's equal the integer model."""
    from rpod.sil.pil.runner import run_pil

    require_tool("arm-none-eabi-gcc")
    require_tool("qemu-system-arm")
    m = models[name]
    x = np.concatenate([_inputs(m, 40, 8), _adversarial(m)[:8]])
    x[0, 0] = np.inf
    host, host_status = CController(m["dir"]).run(x)
    ref, ref_status = Q.run(m["q"], x)
    assert np.array_equal(host.view(np.uint32), ref.view(np.uint32)) and np.array_equal(host_status, ref_status)
    for target in ("cortex-m3", "cortex-m4f", "cortex-m7"):
        r = run_pil(m["dir"], target, vectors=x)
        assert r["pass"] and r["calls"] == len(x) and r["mismatches"] == 0, (target, r["failed"])


# ------------------------------------------------------------------------------------------ refusals
def _refused(model: onnx.ModelProto, tmp_path: Path, words: str) -> None:
    from rpod.cli import main

    p = save(model, tmp_path / "m.onnx")
    with pytest.raises(CodegenError, match=words):
        generate(p, tmp_path / "c", precision="int16")
    assert not (tmp_path / "c").exists()
    assert main(["codegen", str(p), "--out", str(tmp_path / "c"), "--precision", "int16", "--quiet"]) == 1


@pytest.mark.parametrize("layers, tail, words", [
    ([(6, "LeakyRelu", {"alpha": 1.5}, []), (2, "", {}, [])], None,
     r"op LeakyRelu at node 'fc0/LeakyRelu' is not supported \(LeakyRelu alpha 1.5 outside \[0, 1\]\)"),
    ([(6, "Tanh", {}, [("Mul", 2.0)]), (2, "", {}, [])], None,
     r"op MatMul\+Add at node 'fc1/MatMul \+ fc1/Add' is not supported \(a dense layer after elementwise "
     r"arithmetic on an activation\)"),
    ([(6, "Tanh", {}, []), (2, "Tanh", {}, [])], [("Mul", 0.1), ("Mul", 0.3), ("Mul", 0.7)],
     r"the output scale and shift do not compose exactly in binary64"),
    ([(6, "Tanh", {}, []), (2, "Tanh", {}, [])], [("Add", 1.0), ("Clip", -1.0, 1.0), ("Mul", 2.0)],
     r"op Mul at node 'tail2/Mul' is not supported \(arithmetic after the output clip\)"),
    ([(6, "Relu", {}, []), (2, "", {}, [("Clip", -2.0, 2.0)])], [("Tanh",)],  # SB3 SAC with gSDE
     r"op Tanh at node 'tail0/Tanh' is not supported \(an activation after a clip"),
])
def test_unsupported_patterns_are_refused_naming_the_op(tmp_path, capsys, layers, tail, words):
    _refused(act_mlp_model(layers, 3, [1.0, 1.0, 1.0], tail=tail), tmp_path, words)
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--precision int16" in err


def test_a_min_of_two_run_time_values_is_refused(tmp_path):
    model = act_mlp_model([(4, "Relu", {}, []), (2, "", {}, [])], 3, [1.0, 1.0, 1.0])
    g = model.graph
    mn = onnx.helper.make_node("Min", ["fc1/Add", "fc1/Add"], ["mn"], name="self_min")
    g.node.insert(len(g.node) - 1, mn)
    g.node[-1].input[0] = "mn"
    _refused(model, tmp_path, r"op Min at node 'self_min' is not supported \(Min of two run-time values\)")


# ------------------------------------------------------------------------------------------ rpod certify
@pytest.mark.parametrize("name", ["mixed", "sigmoid", "arch", "ppo", "sac", "ppo_squash"])
def test_rpod_certify_bounds_the_general_shapes(models, name, tmp_path):
    """`rpod certify` (certify/fixed_error's affine forms on sub-boxes) on the new shapes: its integer model
    equals the C bit for bit, its bound holds on fresh samples, corners and adversarial inputs against the
    ONNX network read by the certifier (float64), and splitting never raises it above the manifest's (the same
    engine on the envelope as one box)."""
    import shutil

    from rpod.certify import fixed_error as FE
    from rpod.certify.netread import evaluate, read_net
    from rpod.sil.qcertificate import certify_int16

    m = models[name]
    d = tmp_path / "c"
    shutil.copytree(m["dir"], d)
    net = read_net(m["onnx"])
    env = m["manifest"]["envelope"]
    cert = certify_int16(m["onnx"], d, net, m["manifest"], np.array(env["lo"]), np.array(env["hi"]), "envelope",
                         max_leaves=32, samples=2000)
    fp = cert["fixed_point"]
    bound = np.array(fp["C_minus_N"])
    assert fp["bit_identical_states"] > 2000 and np.all(np.isfinite(bound))
    x = np.concatenate([_inputs(m, 20000, 21), _adversarial(m)])
    model = FE.IntModel.from_data(Q.integer_model_data(m["q"]))
    meas = np.abs(FE.run(model, x) - evaluate(net, x.astype(np.float64))).max(0)
    assert np.all(meas <= bound), (meas, bound)
    assert np.all(bound <= np.array(m["manifest"]["fixed_point"]["certified_bound"]))


def test_a_linear_hidden_layer_is_refused_without_a_bound(tmp_path, capsys):
    """The bound engine merges a linear hidden layer into the next, so certify/fixed_error cannot bound its
    integers: codegen refuses the network (one line, nothing written) rather than state no bound or another's."""
    model = act_mlp_model([(8, "Relu", {}, []), (6, "", {}, []), (2, "", {}, [])], 3, [1.0, 1.0, 1.0])
    _refused(model, tmp_path, r"--precision int16: no sound error bound for this network \(int16 certification: "
                              r"a linear hidden layer")
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "a linear hidden layer" in err


def test_rpod_certify_catches_a_changed_integer_model(models):
    """A planted defect in the integer model (leaky relu's slope one code off) is caught against the C before
    any bound is given."""
    from rpod.certify import fixed_error as FE
    from rpod.certify.netread import CertifyError
    from rpod.sil.qcertificate import check_against_c

    mixed = models["mixed"]
    model = FE.IntModel.from_data(Q.integer_model_data(mixed["q"]))
    assert check_against_c(model, mixed["dir"], _inputs(mixed, 3000, 22)) > 3000
    leaky = next(L for L in model.layers if L.act == "leaky_relu")
    leaky.leaky_a += 1
    with pytest.raises(CertifyError, match="the C differs from the integer model"):
        check_against_c(model, mixed["dir"], _inputs(mixed, 3000, 22))


@pytest.mark.parametrize("act, attrs", [("LeakyRelu", {"alpha": 0.3}), ("Sigmoid", {}), ("Relu", {})])
def test_rpod_certify_activation_rules_hold_and_are_tight(act, attrs, tmp_path):
    """certify/fixed_error's rule for one activation, alone: a hidden layer whose pre-activations the integers
    hold exactly (weights, bias and input grid exact), then an output layer that copies it (identity weights,
    whose own rounding is negligible in its 24-bit codes). The certified |C - N| must hold on every input code
    and the largest measured error reach at least a quarter of it (the bound also carries the input stage's
    rounding, which these exact inputs do not incur). Catches a rule applied to the wrong pre-activation (the
    sigmoid's halving forgotten: tried) and a grossly loose rule; a single dropped half code is within that
    slack."""
    from onnx import numpy_helper

    from rpod.certify import fixed_error as FE
    from rpod.certify.netread import evaluate, read_net
    from rpod.sil.qcertificate import certify_int16

    model = act_mlp_model([(4, act, attrs, []), (4, "", {}, [])], 1, [4.0], seed=9)
    exact = {"W0": [[1.0, 0.75, -1.5, 0.5]], "b0": [0.0, 0.125, 0.25, -0.5], "W1": np.eye(4), "b1": np.zeros(4)}
    for init in model.graph.initializer:
        if init.name in exact:
            init.CopyFrom(numpy_helper.from_array(np.asarray(exact[init.name], np.float32), init.name))
    p = save(model, tmp_path / "m.onnx")
    man = generate(p, tmp_path / "c", precision="int16")
    net = read_net(p)
    cert = certify_int16(p, tmp_path / "c", net, man, np.array([-4.0]), np.array([4.0]), "envelope",
                         max_leaves=64, samples=500)
    bound = np.array(cert["fixed_point"]["C_minus_N"])
    q, _ = Q.choose(Q.lower(passes.optimise(build_program(model))), np.array([-4.0]), np.array([4.0]), net)
    x = (np.arange(-4 * 2**q.inp.fz, 4 * 2**q.inp.fz + 1) * 2.0 ** -q.inp.fz).astype(np.float32)[:, None]
    meas = np.abs(FE.run(FE.IntModel.from_data(Q.integer_model_data(q)), x) - evaluate(net, x.astype(np.float64)))
    assert np.all(meas.max(0) <= bound) and meas.max() >= 0.25 * bound.max(), (act, meas.max(0), bound)
