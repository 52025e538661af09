"""Helpers for tests/test_codegen.py: ONNX test models built with onnx.helper, and a
compile-and-load path for generated C (ctypes through a small batch wrapper)."""

from __future__ import annotations

import ctypes
import importlib
import json
import subprocess
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ROOT = Path(__file__).resolve().parents[2]

STRICT_FLAGS = [
    "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Wconversion", "-Wshadow", "-Wdouble-promotion",
    "-Wstrict-prototypes", "-Wmissing-prototypes", "-Wvla", "-Wundef", "-Werror", "-ffp-contract=off",
]

# Docking policy contract (docs/architecture.md): 13 SI states in, 6 saturated actuator commands out.
LIMITS = np.array([790.8] * 3 + [2534.91] * 3)
POLICY_DIMS = (13, 130, 88, 60, 6)
Q_SLOTS = slice(6, 10)


def codegen_module() -> types.ModuleType:
    """rpod.export.codegen.generate (the package is installed by `make setup`)."""
    return importlib.import_module("rpod.export.codegen.generate")


# ---------------------------------------------------------------------------------------------
# models


def _init(name: str, arr: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(arr, dtype=np.float32), name)


def _model(nodes, inits, n_in: int, n_out: int, metadata: dict[str, str] | None = None,
           in_name: str = "x", out_name: str = "y", opset: int = 17) -> onnx.ModelProto:
    g = helper.make_graph(
        nodes, "test", [helper.make_tensor_value_info(in_name, TensorProto.FLOAT, ["N", n_in])],
        [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, ["N", n_out])], initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], producer_name="rpod-tests")
    m.ir_version = 8
    for k, v in (metadata or {}).items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    return m


def _scalar_const(name: str, value: float) -> onnx.NodeProto:
    return helper.make_node("Constant", [], [name], name=f"const_{name}",
                            value=numpy_helper.from_array(np.array(value, np.float32)))


def q_ref() -> np.ndarray:
    """normalize(q0 + q_des): q0 = 180 deg pitch, q_des = -60 deg roll (docs/architecture.md)."""
    q = np.array([0.0, 0.0, 1.0, 0.0]) + np.array([np.cos(np.radians(-30)), np.sin(np.radians(-30)), 0.0, 0.0])
    return q / np.linalg.norm(q)


def policy_metadata() -> dict[str, str]:
    names = [("r_x", "m"), ("r_y", "m"), ("r_z", "m"), ("v_x", "m/s"), ("v_y", "m/s"), ("v_z", "m/s"),
             ("q_w", "1"), ("q_x", "1"), ("q_y", "1"), ("q_z", "1"),
             ("omega_x", "rad/s"), ("omega_y", "rad/s"), ("omega_z", "rad/s")]
    outs = [("F_x", "N"), ("F_y", "N"), ("F_z", "N"), ("L_x", "N*m"), ("L_y", "N*m"), ("L_z", "N*m")]
    lo = [-40.0] * 3 + [-1.0] * 3 + [-1.0] * 4 + [-0.05] * 3
    return {
        "rpod.scenario": "apollo-test",
        "rpod.scenario_hash": "0123abcd",
        "rpod.inputs": json.dumps([{"name": n, "unit": u} for n, u in names]),
        "rpod.outputs": json.dumps([{"name": n, "unit": u} for n, u in outs]),
        "rpod.output_limits": json.dumps(LIMITS.tolist()),
        "rpod.envelope": json.dumps({"lo": lo, "hi": [-v for v in lo]}),
        "rpod.checkpoint_sha256": "f" * 64,
        "rpod.version": "0.1.0",
    }


def policy_model(seed: int = 0, metadata: bool = True, dims: tuple[int, ...] = POLICY_DIMS) -> onnx.ModelProto:
    """The exporter's contract: flip DAG -> (x - mean) / std -> Clip(+-10) -> Gemm/Tanh MLP
    13-130-88-60-6 (or `dims`) -> Clip(+-1) -> Mul(limits)."""
    rng = np.random.default_rng(seed)
    w_ref = np.zeros((13, 1))
    w_ref[Q_SLOTS, 0] = q_ref()
    flip = np.ones(13)
    flip[Q_SLOTS] = -1.0
    mean = rng.normal(0, 0.3, 13)
    std = np.concatenate([rng.uniform(5, 20, 3), rng.uniform(0.05, 0.5, 3), rng.uniform(0.2, 0.6, 4),
                          rng.uniform(0.005, 0.05, 3)])
    inits = [_init("w_ref", w_ref), _init("flip", flip), _init("mean", mean), _init("std", std),
             _init("limits", LIMITS)]
    nodes = [
        helper.make_node("MatMul", ["state", "w_ref"], ["d"], name="/flip/MatMul"),
        _scalar_const("zero", 0.0),
        helper.make_node("Less", ["d", "zero"], ["neg_hemi"], name="/flip/Less"),
        helper.make_node("Mul", ["state", "flip"], ["flipped"], name="/flip/Mul"),
        helper.make_node("Where", ["neg_hemi", "flipped", "state"], ["x0"], name="/flip/Where"),
        helper.make_node("Sub", ["x0", "mean"], ["x1"], name="/norm/Sub"),
        helper.make_node("Div", ["x1", "std"], ["x2"], name="/norm/Div"),
        _scalar_const("lo10", -10.0), _scalar_const("hi10", 10.0),
        helper.make_node("Clip", ["x2", "lo10", "hi10"], ["h0"], name="/norm/Clip"),
    ]
    h = "h0"
    for k, (a, b) in enumerate(zip(dims, dims[1:])):
        inits += [_init(f"net.{2 * k}.weight", rng.normal(0, 1.6 / np.sqrt(a), (b, a))),
                  _init(f"net.{2 * k}.bias", rng.normal(0, 0.2, b))]
        nodes.append(helper.make_node("Gemm", [h, f"net.{2 * k}.weight", f"net.{2 * k}.bias"], [f"g{k}"],
                                      name=f"/net/net.{2 * k}/Gemm", alpha=1.0, beta=1.0, transB=1))
        h = f"g{k}"
        if k < len(dims) - 2:
            nodes.append(helper.make_node("Tanh", [h], [f"t{k}"], name=f"/net/net.{2 * k + 1}/Tanh"))
            h = f"t{k}"
    nodes += [
        _scalar_const("lo1", -1.0), _scalar_const("hi1", 1.0),
        helper.make_node("Clip", [h, "lo1", "hi1"], ["a_unit"], name="/act/Clip"),
        helper.make_node("Mul", ["a_unit", "limits"], ["action"], name="/act/Mul"),
    ]
    return _model(nodes, inits, 13, 6, policy_metadata() if metadata else None, "state", "action")


def cast_flip_model(seed: int = 6) -> onnx.ModelProto:
    """The hemisphere flip written arithmetically, as another exporter might:
    x * (1 - 2 Cast(d < 0) qmask): Cast, run-time [N,1] x constant [13] broadcast,
    run-time x run-time Mul, constant-left Sub; then Gemm + Sigmoid."""
    rng = np.random.default_rng(seed)
    w_ref = np.zeros((13, 1))
    w_ref[Q_SLOTS, 0] = q_ref()
    qmask = np.zeros(13)
    qmask[Q_SLOTS] = 1.0
    nodes = [
        helper.make_node("MatMul", ["x", "w_ref"], ["d"], name="dot"), _scalar_const("zero", 0.0),
        helper.make_node("Less", ["d", "zero"], ["neg"], name="less"),
        helper.make_node("Cast", ["neg"], ["negf"], name="cast", to=TensorProto.FLOAT),
        _scalar_const("two", 2.0), helper.make_node("Mul", ["negf", "two"], ["n2"], name="times2"),
        helper.make_node("Mul", ["n2", "qmask"], ["n3"], name="on_q"), _scalar_const("one", 1.0),
        helper.make_node("Sub", ["one", "n3"], ["sign"], name="sign"),
        helper.make_node("Mul", ["x", "sign"], ["xf"], name="apply"),
        helper.make_node("Gemm", ["xf", "W", "b"], ["g"], name="fc", transB=1),
        helper.make_node("Sigmoid", ["g"], ["y"], name="sig"),
    ]
    inits = [_init("w_ref", w_ref), _init("qmask", qmask), _init("W", rng.normal(0, 0.5, (5, 13))),
             _init("b", rng.normal(0, 0.3, 5))]
    return _model(nodes, inits, 13, 5)


def relu_sigmoid_model(seed: int = 1) -> onnx.ModelProto:
    """7 -> 64 Relu -> 32 Relu -> 3 Sigmoid through MatMul + Add, no metadata."""
    rng = np.random.default_rng(seed)
    dims, acts = (7, 64, 32, 3), ("Relu", "Relu", "Sigmoid")
    nodes, inits, h = [], [], "x"
    for k, (a, b) in enumerate(zip(dims, dims[1:])):
        inits += [_init(f"W{k}", rng.normal(0, 1.5 / np.sqrt(a), (a, b))), _init(f"b{k}", rng.normal(0, 0.3, b))]
        nodes += [helper.make_node("MatMul", [h, f"W{k}"], [f"m{k}"], name=f"fc{k}/MatMul"),
                  helper.make_node("Add", [f"m{k}", f"b{k}"], [f"a{k}"], name=f"fc{k}/Add"),
                  helper.make_node(acts[k], [f"a{k}"], [f"h{k}" if k < 2 else "y"], name=f"act{k}")]
        h = f"h{k}"
    return _model(nodes, inits, 7, 3)


def gemm_model(trans_b: int, alpha: float, beta: float, bias_shape: tuple[int, ...] | None,
               seed: int = 2) -> onnx.ModelProto:
    """5 -> 16 -> Tanh -> 16 -> Tanh -> 4, every layer the Gemm variant; the square middle
    layer makes a transB mix-up visible."""
    rng = np.random.default_rng(seed)
    nodes, inits, h = [], [], "x"
    for k, (a, b) in enumerate(((5, 16), (16, 16), (16, 4))):
        w = rng.normal(0, 1 / np.sqrt(a), (a, b))
        inits.append(_init(f"B{k}", w.T if trans_b else w))
        ins = [h, f"B{k}"]
        if bias_shape is not None:
            shape = tuple(b if s == -1 else s for s in bias_shape)
            inits.append(_init(f"C{k}", rng.normal(0, 0.5, shape)))
            ins.append(f"C{k}")
        nodes.append(helper.make_node("Gemm", ins, [f"g{k}"], name=f"gemm{k}", alpha=alpha, beta=beta, transB=trans_b))
        h = f"g{k}"
        if k < 2:
            nodes.append(helper.make_node("Tanh", [h], [f"t{k}"], name=f"tanh{k}"))
            h = f"t{k}"
    nodes.append(helper.make_node("Identity", [h], ["y"], name="out"))
    return _model(nodes, inits, 5, 4)


def misc_model(seed: int = 3) -> onnx.ModelProto:
    """Flatten, Reshape of the batch dim, LeakyRelu, Identity, Neg, Sub/Div with the constant
    on the left, run-time x run-time Mul, Max/Min, an Unsqueeze'd constant (folded) and an
    opset-17 Clip with only max."""
    rng = np.random.default_rng(seed)
    inits = [_init("W0", rng.normal(0, 0.6, (6, 12))), _init("b0", rng.normal(0, 0.3, 12)),
             _init("W1", rng.normal(0, 0.4, (12, 5))), _init("s1", rng.uniform(0.5, 2, 5)),
             numpy_helper.from_array(np.array([-1, 12], np.int64), "shape"),
             numpy_helper.from_array(np.array([0], np.int64), "axes"),
             _init("off", rng.normal(0, 1, 5))]
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"], name="flatten", axis=1),
        helper.make_node("Gemm", ["f", "W0", "b0"], ["g0"], name="gemm0"),
        helper.make_node("Reshape", ["g0", "shape"], ["r0"], name="reshape"),
        helper.make_node("LeakyRelu", ["r0"], ["l0"], name="leaky", alpha=0.1),
        helper.make_node("Identity", ["l0"], ["i0"], name="ident"),
        helper.make_node("MatMul", ["i0", "W1"], ["m1"], name="mm1"),
        helper.make_node("Unsqueeze", ["s1", "axes"], ["s1u"], name="unsq"),  # constant-only: folded
        helper.make_node("Mul", ["m1", "m1"], ["sq"], name="square"),
        _scalar_const("one", 1.0),
        helper.make_node("Add", ["sq", "one"], ["den"], name="add_one"),
        helper.make_node("Div", ["s1u", "den"], ["d1"], name="div_left"),  # constant / (1 + x^2)
        helper.make_node("Neg", ["m1"], ["n1"], name="neg"),
        helper.make_node("Sub", ["off", "n1"], ["e1"], name="sub_left"),
        helper.make_node("Max", ["e1", "d1"], ["mx"], name="max"),
        _scalar_const("cap", 3.0),
        helper.make_node("Clip", ["mx", "", "cap"], ["c1"], name="clip_max_only"),
        helper.make_node("Min", ["c1", "e1"], ["y"], name="min"),
    ]
    return _model(nodes, inits, 6, 5)


def abs_model(seed: int = 7) -> onnx.ModelProto:
    """Abs three ways: on the input, on a dense output and on a Sub result (which may overflow):
    |x| -> MatMul+Add 6->12 -> Abs -> Gemm 12->8 -> Sub(constant) -> Abs -> Gemm 8->3 -> Tanh."""
    rng = np.random.default_rng(seed)
    inits = [_init("W0", rng.normal(0, 0.5, (6, 12))), _init("b0", rng.normal(0, 0.5, 12)),
             _init("W1", rng.normal(0, 0.4, (8, 12))), _init("b1", rng.normal(0, 0.3, 8)),
             _init("off", rng.normal(0, 1, 8)),
             _init("W2", rng.normal(0, 0.3, (3, 8))), _init("b2", rng.normal(0, 0.3, 3))]
    nodes = [
        helper.make_node("Abs", ["x"], ["ax"], name="abs_in"),
        helper.make_node("MatMul", ["ax", "W0"], ["m0"], name="fc0/MatMul"),
        helper.make_node("Add", ["m0", "b0"], ["h0"], name="fc0/Add"),
        helper.make_node("Abs", ["h0"], ["a0"], name="abs_dense"),
        helper.make_node("Gemm", ["a0", "W1", "b1"], ["g1"], name="fc1", transB=1),
        helper.make_node("Sub", ["g1", "off"], ["s1"], name="shift"),
        helper.make_node("Abs", ["s1"], ["a1"], name="abs_shifted"),
        helper.make_node("Gemm", ["a1", "W2", "b2"], ["g2"], name="fc2", transB=1),
        helper.make_node("Tanh", ["g2"], ["y"], name="tanh"),
    ]
    return _model(nodes, inits, 6, 3)


def abs_only_model(n: int = 16) -> onnx.ModelProto:
    """y = |x|, nothing else (the C's |x| against numpy's bit for bit)."""
    return _model([helper.make_node("Abs", ["x"], ["y"], name="abs")], [], n, n)


def unsupported_model(op: str) -> onnx.ModelProto:
    """An MLP with one unsupported op (Softmax or Conv) in the run-time path."""
    rng = np.random.default_rng(4)
    inits = [_init("W", rng.normal(size=(4, 3)))]
    if op == "Softmax":
        nodes = [helper.make_node("MatMul", ["x", "W"], ["m"], name="fc"),
                 helper.make_node("Softmax", ["m"], ["y"], name="the_softmax", axis=1)]
        return _model(nodes, inits, 4, 3)
    inits.append(_init("K", rng.normal(size=(3, 3, 1))))
    nodes = [helper.make_node("MatMul", ["x", "W"], ["m"], name="fc"),  # (structurally valid ONNX)
             helper.make_node("Conv", ["m", "K"], ["y"], name="the_conv")]
    return _model(nodes, inits, 4, 3)


def torch_policy_onnx(path: Path, seed: int = 5) -> None:
    """Export a small policy-like nn.Module with torch.where flip the way the exporter does."""
    import torch

    torch.manual_seed(seed)

    class Policy(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            w = torch.zeros(13, 1)
            w[Q_SLOTS, 0] = torch.tensor(q_ref(), dtype=torch.float32)
            flip = torch.ones(13)
            flip[Q_SLOTS] = -1.0
            self.register_buffer("w_ref", w)
            self.register_buffer("flip", flip)
            self.register_buffer("mean", torch.randn(13) * 0.1)
            self.register_buffer("inv_std", 1.0 / (torch.rand(13) + 0.5))
            self.register_buffer("limits", torch.tensor(LIMITS, dtype=torch.float32))
            self.net = torch.nn.Sequential(torch.nn.Linear(13, 32), torch.nn.Tanh(), torch.nn.Linear(32, 24),
                                           torch.nn.Tanh(), torch.nn.Linear(24, 6))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            d = x @ self.w_ref
            x = torch.where(d < 0, x * self.flip, x)
            z = torch.clamp((x - self.mean) * self.inv_std, -10.0, 10.0)
            return torch.clamp(self.net(z), -1.0, 1.0) * self.limits

    model = Policy().eval()
    torch.onnx.export(model, (torch.zeros(2, 13),), str(path), input_names=["state"], output_names=["action"],
                      dynamic_axes={"state": {0: "N"}, "action": {0: "N"}}, dynamo=False, opset_version=17)


def save(model: onnx.ModelProto, path: Path) -> Path:
    onnx.save(model, str(path))
    return path


def ort_run(path: Path, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return sess.run(None, {name: np.ascontiguousarray(x, np.float32)})[0].astype(np.float64)


# ---------------------------------------------------------------------------------------------
# compile and call generated C

_BATCH_C = """
#include <stddef.h>
#include <stdint.h>
#include "{prefix}.h"
void batch_step(size_t n, const {T} *x, {T} *y, int32_t *st);
void batch_step(size_t n, const {T} *x, {T} *y, int32_t *st)
{{
    size_t k;
    for (k = 0u; k < n; ++k) {{
        st[k] = {prefix}_step(&x[k * {P}_N_IN], &y[k * {P}_N_OUT]);
    }}
}}
"""


def compile_so(c_dir: Path, prefix: str = "rpod_policy", precision: str = "float", cc: str = "gcc",
               opt: str = "-O2") -> Path:
    """Build <prefix>.c (strict flags) plus a batch wrapper into a shared library in c_dir."""
    T = "float" if precision == "float" else "double"
    wrapper = c_dir / "_batch.c"
    wrapper.write_text(_BATCH_C.format(prefix=prefix, P=prefix.upper(), T=T))
    so = c_dir / f"_{prefix}_{cc}.so"
    cmd = [cc, *STRICT_FLAGS, opt, "-fPIC", "-shared", "-I", str(c_dir), str(c_dir / f"{prefix}.c"), str(wrapper),
           "-o", str(so)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return so


def load_step(so: Path, precision: str = "float") -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    lib = ctypes.CDLL(str(so))
    dtype = np.float32 if precision == "float" else np.float64
    fn = lib.batch_step
    fn.restype = None

    def step(x: np.ndarray, n_out: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        x = np.ascontiguousarray(x, dtype)
        n = x.shape[0]
        m = n_out if n_out is not None else _n_out_of(so)
        y = np.full((n, m), np.nan, dtype)
        st = np.zeros(n, np.int32)
        fn(ctypes.c_size_t(n), x.ctypes.data_as(ctypes.c_void_p), y.ctypes.data_as(ctypes.c_void_p),
           st.ctypes.data_as(ctypes.c_void_p))
        return y.astype(np.float64), st

    return step


def _n_out_of(so: Path) -> int:
    return int(json.loads((so.parent / "manifest.json").read_text())["c_api"]["n_out"])


def act_mlp_model(layers: list[tuple], n_in: int, env_hi: list[float], seed: int = 0,
                  front: list[tuple[str, list[float]]] | None = None,
                  tail: list[tuple] | None = None) -> onnx.ModelProto:
    """An MLP for the int16 backend's op coverage, with an envelope (+-env_hi) in its metadata.

    layers: (n_out, onnx_op, op_attrs, post) per dense layer: onnx_op "" for none, else an activation
    ("Relu", "LeakyRelu", "Sigmoid", "Tanh"); "MatMul" in op_attrs' key "dense" makes a bias-free MatMul
    (default MatMul + Add); post: extra nodes after the activation, each ("Clip", lo, hi), ("Min", c) or
    ("Max", c). front: ("Sub" | "Div" | "Mul" | "Add", vector) before the first layer, or ("Diag", vector)
    for a diagonal pre-scale MatMul. tail: after the last layer, (op, constant) elementwise ops and clips."""
    rng = np.random.default_rng(seed)
    nodes: list[onnx.NodeProto] = []
    inits: list[onnx.TensorProto] = []
    h = "x"

    def add(op: str, ins: list[str], name: str, **attrs) -> str:
        nodes.append(helper.make_node(op, ins, [name], name=name, **attrs))
        return name

    def const(name: str, v) -> str:
        inits.append(_init(name, np.asarray(v, np.float32)))
        return name

    for k, (op, v) in enumerate(front or []):
        if op == "Diag":
            h = add("MatMul", [h, const(f"pre{k}", np.diag(v))], f"prescale{k}")
        else:
            h = add(op, [h, const(f"f{k}", v)], f"front{k}")
    a = n_in
    for k, (b, act, attrs, post) in enumerate(layers):
        attrs = dict(attrs)
        w = const(f"W{k}", rng.normal(0, 1.2 / np.sqrt(a), (a, b)))
        h = add("MatMul", [h, w], f"fc{k}/MatMul")
        if attrs.pop("dense", "MatMul+Add") != "MatMul":
            h = add("Add", [h, const(f"b{k}", rng.normal(0, 0.3, b))], f"fc{k}/Add")
        if act:
            h = add(act, [h], f"fc{k}/{act}", **attrs)
        for j, p in enumerate(post):
            if p[0] == "Clip":
                h = add("Clip", [h, const(f"lo{k}_{j}", p[1]), const(f"hi{k}_{j}", p[2])], f"fc{k}/clip{j}")
            else:
                h = add(p[0], [h, const(f"c{k}_{j}", p[1])], f"fc{k}/{p[0].lower()}{j}")
        a = b
    for j, (op, *v) in enumerate(tail or []):
        ins = [h] + [const(f"t{j}_{i}", x) for i, x in enumerate(v)]
        h = add(op, ins, f"tail{j}/{op}")
    nodes.append(helper.make_node("Identity", [h], ["y"], name="out"))
    meta = {"rpod.envelope": json.dumps({"lo": [-v for v in env_hi], "hi": list(env_hi)})}
    return _model(nodes, inits, n_in, a, meta)
