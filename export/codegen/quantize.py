"""Fixed-point (int16) form of a network: its scales, a bit-exact integer model, the format by the certified bound.

`rpod codegen --precision int16` compiles this integer form (export/qcodegen.py prints it as C). Steps:

1. `lower(prog)`: the analysed IR (after passes.fold_for_fixed_point's exact folds, on a copy) as a
   `RealNet`, the network in real arithmetic: an input front end (optional hemisphere flip x -> x * s when
   w . x < 0, elementwise affine z = a x + c, clip), dense layers each with an activation (tanh, sigmoid,
   relu, leaky_relu or linear) and a constant clip, then an output scale and shift (a positive scale after
   a linear output layer's clip folded in, as rpod's own network has it) and clip. Any other op sequence is
   refused with a CodegenError naming the node. Layers other than tanh hidden layers without a clip and a
   linear output layer are computed per element (quantize_act_layer, act_codes). A network whose integer
   form certify/fixed_error cannot bound (a linear hidden layer) is refused by `choose`.
2. `quantize(net, envelope)`: scales. Raw inputs become int32 Q(fx_i) codes (fx_i from the envelope, so
   twice the envelope, and every input the network's input clip does not saturate, converts without
   saturation); the first layer's input is int16 Q(fz) with fz
   from the interval bound of z over the envelope; hidden activations are int16 Q(fh); weights are int16
   with a power-of-two scale per output channel, the largest for which the 32-bit accumulator provably
   cannot overflow for ANY input codes (|bias| + sum |w_q| * max|x_code| <= 2^31 - 1, checked in exact
   integer arithmetic): overflow is impossible everywhere, not only in the envelope. fh is the one that
   gives the smallest certified error bound.
3. `run(qnet, x)`: the integer controller in numpy int64, bit-exact with the generated C (tests check
   both against each other), for the error measurements.
4. `choose(net, envelope, bound_net)`: the hidden format fh whose integer controller has the smallest
   sound bound on |integer controller - real network| over the envelope, computed by the certifier's
   engine (certify/fixed_error, from `integer_model_data`: the integers the C holds) and written to the
   manifest as it is: one bound engine for the generator and `rpod certify`.

Rounding conventions (the C uses the same): round-half-away-from-zero for float -> fixed conversions,
round half up for requantisation (the input stage `(t >> s) + ((t >> (s - 1)) & 1)`; dense layers
carry the rounding constant 2^(s - 1) in their bias, so `acc >> s`), arithmetic right shifts.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpod.certify import ops as intervals
from rpod.certify.netread import Net
from rpod.export.codegen.ir import CodegenError, Const, Program, Ref
from rpod.export.codegen.passes import fold_for_fixed_point, main_path

INT16_MAX = 32767
ACC_MAX = 2**31 - 1          # 32-bit accumulator
INT64_BUDGET = 2**62         # input-stage products and sums stay below this
X_SAT = 2**30 - 1            # raw inputs as int32 codes saturate here
OUT_MAX = 2**24 - 1          # output codes: exact in binary32 (24-bit significand)
Z_FRAC = 16                  # tanh input format Q16 (int32)
TANH_SEG_BITS = 10           # Q16 codes per table segment: segments 2^-6 wide
TANH_SEGMENTS = 512          # table over [0, 8)
TANH_SAT = TANH_SEGMENTS << TANH_SEG_BITS   # 8.0 in Q16: beyond, tanh is +-1
TANH_TABLE_FRAC = 15         # table entries in Q15 (uint16, 0 .. 32768)
BLOCK = 4                    # dense outputs computed together (register-blocked)
MAX_FRAC = 100               # any Q format is at most Q100 (input codes of tiny ranges)
WIDEN_REL = 1e-10            # outward widening of the interval ranges that set formats (fz, per-element layers)
WIDEN_ABS = 1e-300           # and an absolute one, so a zero-width result still widens
CLIP = intervals.ELEMENTWISE["clip"]


def _front_interval(f: Front, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first layer's input z over the box [lo, hi] of raw inputs: flip hull, a x + c, clip."""
    if f.flip_s is not None:
        lo, hi = intervals.flip_hull(lo, hi, f.flip_s)
    lo, hi = intervals.scale_shift_interval(lo, hi, f.a, f.c, WIDEN_REL, WIDEN_ABS)
    return CLIP.monotone_range({"lo": f.clip_lo, "hi": f.clip_hi}, lo, hi)


def _i(v: float) -> int:
    return int(v)


def round_away(v: np.ndarray) -> np.ndarray:
    """Round half away from zero (float64 -> int64); exact for the scaled values used here."""
    return (np.sign(v) * np.floor(np.abs(v) + 0.5)).astype(np.int64)


def rshift_round(t: np.ndarray, s: int | np.ndarray) -> np.ndarray:
    """Round-half-up right shift by s >= 1 (arithmetic shift), as the C does."""
    t = np.asarray(t, dtype=np.int64)
    s = np.asarray(s, dtype=np.int64)
    return (t >> s) + ((t >> (s - 1)) & 1)


# ---------------------------------------------------------------------------------------------
# 1. the network in real arithmetic


@dataclass
class Front:
    """z = clip(a * x' + c, clip_lo, clip_hi), x' = x * flip_s if flip_w . x < 0 else x."""

    a: np.ndarray
    c: np.ndarray
    clip_lo: np.ndarray
    clip_hi: np.ndarray
    flip_w: np.ndarray | None = None
    flip_s: np.ndarray | None = None


ACTIVATIONS = ("tanh", "sigmoid", "relu", "leaky_relu", "linear")


@dataclass
class Layer:
    w: np.ndarray  # [in, out] float64
    b: np.ndarray
    act: str       # one of ACTIVATIONS
    alpha: float = 0.0                # leaky_relu's negative slope (0 <= alpha <= 1)
    lo: np.ndarray | None = None      # clip after the activation (Clip, Min, Max with constants), +-inf: none
    hi: np.ndarray | None = None

    def activate(self, h: np.ndarray) -> np.ndarray:
        """The activation and its clip, in float64."""
        if self.act == "tanh":
            h = np.tanh(h)
        elif self.act == "sigmoid":
            h = 0.5 * (1.0 + np.tanh(0.5 * h))  # = 1 / (1 + exp(-h)), without overflow
        elif self.act == "relu":
            h = np.maximum(h, 0.0)
        elif self.act == "leaky_relu":
            h = np.where(h >= 0.0, h, self.alpha * h)
        if self.lo is not None and self.hi is not None:
            h = np.clip(h, self.lo, self.hi)
        return h


@dataclass
class RealNet:
    front: Front
    layers: list[Layer]
    out_lo: np.ndarray  # output clip after folding the output scale (+-inf: none)
    out_hi: np.ndarray
    nodes: dict[str, str] = field(default_factory=dict)  # provenance for comments
    out_a: np.ndarray | None = None  # output affine y * out_a + out_c after the last activation (None: none),
    out_c: np.ndarray | None = None  # before the output clip out_lo .. out_hi

    @property
    def n_in(self) -> int:
        return len(self.front.a)

    @property
    def n_out(self) -> int:
        return self.layers[-1].w.shape[1]

    def front_real(self, x: np.ndarray) -> np.ndarray:
        f = self.front
        x = np.asarray(x, dtype=np.float64)
        if f.flip_w is not None:
            assert f.flip_s is not None
            x = np.where((x @ f.flip_w < 0.0)[:, None], x * f.flip_s, x)
        return np.clip(f.a * x + f.c, f.clip_lo, f.clip_hi)

    def forward(self, x: np.ndarray) -> np.ndarray:
        """The network in float64 (real arithmetic up to ~1e-16 relative): x (n, n_in) -> (n, n_out)."""
        h = self.front_real(x)
        for layer in self.layers:
            h = layer.activate(h @ layer.w + layer.b)
        if self.out_a is not None and self.out_c is not None:
            h = h * self.out_a + self.out_c
        return np.clip(h, self.out_lo, self.out_hi)


def _const_vec(a: Any, n: int, what: str) -> np.ndarray:
    if not isinstance(a, Const) or a.array.size not in (1, n):
        raise CodegenError(f"--precision int16: {what} must be a constant of 1 or {n} values")
    return np.broadcast_to(np.asarray(a.array, dtype=np.float64).ravel(), (n,)).copy()


def _refuse(op: Any, why: str) -> CodegenError:
    return CodegenError(f"--precision int16: op {op.op_type} at node {op.node!r} is not supported ({why}); "
                        "supported: [flip] -> elementwise affine -> [clip] -> dense layers, each with tanh, "
                        "sigmoid, relu, leaky_relu or none and a constant clip/min/max -> [elementwise "
                        "scale and shift] -> [clip]")


def _fold_front_arithmetic(front: Front, op: Any, src: tuple, n: int) -> None:
    """One elementwise add/sub/mul/div by a constant before the first layer, folded into the input affine
    map front.a * x + front.c (a +-1 factor x * s used as data, not as a flip, first)."""
    kind = op.kind
    if src[0] == "signed":  # x * s used as data, not as a flip: an affine factor
        front.a = front.a * src[1]
    if np.isfinite(front.clip_lo).any() or np.isfinite(front.clip_hi).any():
        raise _refuse(op, "arithmetic after the input clip")
    first_is_ref = isinstance(op.args[0], Ref)
    v = _const_vec(op.args[1] if first_is_ref else op.args[0], n, f"the {kind} operand")
    if kind == "add":
        front.c = front.c + v
    elif kind == "sub" and first_is_ref:
        front.c = front.c - v
    elif kind == "sub":
        front.a, front.c = -front.a, v - front.c
    elif kind == "mul":
        front.a, front.c = front.a * v, front.c * v
    elif first_is_ref and np.all(v != 0.0):
        front.a, front.c = front.a / v, front.c / v
    else:
        raise _refuse(op, "division by the input or by zero")


def lower(prog: Program) -> RealNet:
    """The IR as a RealNet, or CodegenError naming the first op outside the supported pattern (on a copy
    of prog with the exact folds of passes.fold_for_fixed_point done)."""
    prog = fold_for_fixed_point(copy.deepcopy(prog))
    n = prog.n_in
    main = main_path(prog)
    sym: dict[int, tuple] = {0: ("x",)}
    front = Front(np.ones(n), np.zeros(n), np.full(n, -np.inf), np.full(n, np.inf))
    layers: list[Layer] = []
    nodes: dict[str, str] = {}
    tail: dict[str, Any] = {}  # the last layer's output scale, shift and clip (_new_tail)

    for k, op in enumerate(prog.ops):
        refs = [a for a in op.args if isinstance(a, Ref)]
        src = sym.get(refs[0].vid) if refs else None
        kind = op.kind
        if kind == "dense" and k not in main:
            if src != ("x",) or op.weight is None or op.weight.shape[1] != 1 or op.bias is not None:
                raise _refuse(op, "off-path dense other than a dot product of the input")
            sym[op.out] = ("dot", op.weight[:, 0].astype(np.float64), op.node)
        elif kind == "lt" and src is not None and src[0] == "dot":
            if not (isinstance(op.args[1], Const) and op.args[1].array.size == 1 and float(op.args[1].array[0]) == 0.0):
                raise _refuse(op, "flip condition must be  w . x < 0")
            sym[op.out] = ("cond", src[1], src[2])
        elif kind == "mul" and src == ("x",) and np.all(np.abs(
                _const_vec(op.args[1] if isinstance(op.args[0], Ref) else op.args[0], n, "a factor")) == 1.0):
            s = _const_vec(op.args[1] if isinstance(op.args[0], Ref) else op.args[0], n, "the flip sign")
            if not np.all(np.abs(s) == 1.0):
                raise _refuse(op, "flip factors must be +-1")
            sym[op.out] = ("signed", s)
        elif kind == "where":
            c, t, e = (sym.get(a.vid) if isinstance(a, Ref) else None for a in op.args)
            if c is None or c[0] != "cond" or t is None or t[0] != "signed" or e != ("x",) or front.flip_w is not None:
                raise _refuse(op, "only where(w . x < 0, x * s, x) on the raw input")
            front.flip_w, front.flip_s = c[1], t[1]
            nodes["flip"] = f"{c[2]} + {op.node}"
            sym[op.out] = ("z",)
        elif kind in ("add", "sub", "mul", "div") and src is not None and src[0] in ("x", "z", "signed") \
                and not layers:
            _fold_front_arithmetic(front, op, src, n)
            nodes.setdefault("affine", "")
            nodes["affine"] += (" + " if nodes["affine"] else "") + op.node
            sym[op.out] = ("z",)
        elif kind == "clip" and src is not None and src[0] in ("x", "z") and not layers:
            front.clip_lo = np.maximum(front.clip_lo, float(op.attrs["lo"]))
            front.clip_hi = np.minimum(front.clip_hi, float(op.attrs["hi"]))
            nodes["clip"] = op.node
            sym[op.out] = ("z",)
        else:
            sym[op.out] = _lower_layer_op(op, src, layers, tail, nodes)
    if not layers or sym.get(prog.output, ("?",))[0] not in ("pre", "act", "tail", "out"):
        raise CodegenError("--precision int16: the network must end in a dense layer (then an optional "
                           "activation, clip, elementwise scale and shift and clip)")
    return _finish(RealNet(front, layers, np.array([]), np.array([]), nodes), tail)


def _lower_layer_op(op: Any, src: tuple | None, layers: list[Layer], tail: dict[str, Any],
                    nodes: dict[str, str]) -> tuple:
    """One op of the layers and the output stage: appends a layer, sets its activation or clip, or composes
    the output scale, shift and clip (tail, in place); returns the op's symbolic value, or refuses it."""
    last = src is not None and src[0] in ("pre", "act", "tail", "out") and src[1] == len(layers) - 1
    if op.kind == "dense" and src is not None and (src[0] in ("x", "z") and not layers
                                                   or src[0] in ("pre", "act") and last):
        assert op.weight is not None
        b = np.zeros(op.weight.shape[1]) if op.bias is None else op.bias.astype(np.float64)
        layers.append(Layer(op.weight.astype(np.float64), b, "linear"))
        tail.clear()
        tail.update(_new_tail(op.weight.shape[1]))
        nodes[f"layer{len(layers)}"] = op.node
        return ("pre", len(layers) - 1)
    if op.kind == "dense" and src is not None and src[0] in ("tail", "out"):
        raise _refuse(op, "a dense layer after elementwise arithmetic on an activation")
    if op.kind in ACTIVATIONS and src is not None and src[0] == "act" and last and layers[-1].act == "linear":
        raise _refuse(op, "an activation after a clip (SB3's gSDE Hardtanh, then tanh)")
    if op.kind in ACTIVATIONS and src is not None and src[0] == "pre" and last:
        layers[-1].act = op.kind
        if op.kind == "leaky_relu":
            layers[-1].alpha = float(op.attrs["alpha"])
            if not 0.0 <= layers[-1].alpha <= 1.0:
                raise _refuse(op, f"LeakyRelu alpha {layers[-1].alpha:g} outside [0, 1]")
        nodes[f"act{len(layers)}"] = op.node
        return ("act", len(layers) - 1)
    if op.kind in ("clip", "min", "max") and src is not None and src[0] in ("pre", "act", "tail") and last:
        lo, hi = _clip_bounds(op, layers[-1].w.shape[1])
        if src[0] == "tail":
            tail["lo"], tail["hi"] = np.maximum(tail["lo"], lo), np.minimum(tail["hi"], hi)
            nodes["out_clip"] = op.node
            return ("out", src[1])
        L = layers[-1]
        L.lo = lo if L.lo is None else np.maximum(L.lo, lo)
        L.hi = hi if L.hi is None else np.minimum(L.hi, hi)
        nodes[f"clip{len(layers)}"] = op.node
        return ("act", src[1])
    if op.kind in ("add", "sub", "mul", "div") and src is not None and src[0] in ("pre", "act", "tail", "out") \
            and last:
        _compose_output_affine(tail, op, layers[-1].w.shape[1])
        nodes["out_affine"] = nodes.get("out_affine", "") + (" + " if "out_affine" in nodes else "") + op.node
        return ("tail", len(layers) - 1)
    raise _refuse(op, "outside the pattern")


def _clip_bounds(op: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Clip(lo, hi), Min(y, c) or Max(y, c) with constants as per-output bounds (+-inf: none)."""
    lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
    if op.kind == "clip":
        return np.full(m, float(op.attrs["lo"])), np.full(m, float(op.attrs["hi"]))
    consts = [a for a in op.args if isinstance(a, Const)]
    if len(consts) != 1 or len(op.args) != 2:
        raise _refuse(op, f"{op.op_type} of two run-time values")
    v = _const_vec(consts[0], m, f"the {op.op_type} bound")
    if not np.isfinite(v).all():
        raise _refuse(op, f"a non-finite {op.op_type} bound")
    return (lo, v) if op.kind == "min" else (v, hi)


def _compose_output_affine(tail: dict[str, Any], op: Any, m: int) -> None:
    """y -> a y + c composed with one add/sub/mul/div by a constant, in exact rational arithmetic (each
    composed coefficient must be a binary64 number: checked where the integers are made, _finish)."""
    from fractions import Fraction

    if np.isfinite(tail["lo"]).any() or np.isfinite(tail["hi"]).any():
        raise _refuse(op, "arithmetic after the output clip")
    first_is_ref = isinstance(op.args[0], Ref)
    v = [Fraction(float(x)) for x in _const_vec(op.args[1] if first_is_ref else op.args[0], m,
                                                  f"the {op.kind} operand")]
    a, c = tail["a"], tail["c"]
    if op.kind == "add":
        tail["c"] = [ci + vi for ci, vi in zip(c, v)]
    elif op.kind == "sub" and first_is_ref:
        tail["c"] = [ci - vi for ci, vi in zip(c, v)]
    elif op.kind == "sub":
        tail["a"], tail["c"] = [-ai for ai in a], [vi - ci for ci, vi in zip(c, v)]
    elif op.kind == "mul":
        tail["a"], tail["c"] = [ai * vi for ai, vi in zip(a, v)], [ci * vi for ci, vi in zip(c, v)]
    elif first_is_ref and all(vi != 0 for vi in v):
        tail["a"], tail["c"] = [ai / vi for ai, vi in zip(a, v)], [ci / vi for ci, vi in zip(c, v)]
    else:
        raise _refuse(op, "division by the network's value or by zero")


def _new_tail(m: int) -> dict[str, Any]:
    from fractions import Fraction

    return {"a": [Fraction(1)] * m, "c": [Fraction(0)] * m, "lo": np.full(m, -np.inf), "hi": np.full(m, np.inf)}


def _finish(net: RealNet, tail: dict[str, Any]) -> RealNet:
    """The output stage: the last layer's clip and the composed scale and shift. A linear last layer with a
    clip and then a positive scale only is folded as before (clip(y) s = clip(y s, lo s, hi s)); any other
    scale and shift stays an output affine map (net.out_a, out_c), computed in integers."""
    from fractions import Fraction

    last = net.layers[-1]
    m = last.w.shape[1]
    if not tail:
        tail = _new_tail(m)
    a = np.array([float(v) for v in tail["a"]])
    c = np.array([float(v) for v in tail["c"]])
    if any(Fraction(float(x)) != x for x in list(tail["a"]) + list(tail["c"])):
        raise CodegenError("--precision int16: the output scale and shift do not compose exactly in binary64 "
                           f"(node {net.nodes.get('out_affine', '?')!r})")
    identity = bool(np.all(a == 1.0) and np.all(c == 0.0))
    if last.act == "linear" and (identity or (np.all(a > 0) and np.all(c == 0) and not np.isfinite(tail["lo"]).any()
                                              and not np.isfinite(tail["hi"]).any())):
        lo = np.full(m, -np.inf) if last.lo is None else last.lo
        hi = np.full(m, np.inf) if last.hi is None else last.hi
        last.lo = last.hi = None
        lo, hi = _fold_output_scale(last, lo, hi, None if identity else a)
        net.out_lo, net.out_hi = np.maximum(lo, tail["lo"]), np.minimum(hi, tail["hi"])
        return net
    net.out_lo, net.out_hi = tail["lo"], tail["hi"]
    if not identity:
        net.out_a, net.out_c = a, c
    return net


def _fold_output_scale(last: Layer, out_lo: np.ndarray | None, out_hi: np.ndarray | None,
                       scale: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The output clip bounds (+-inf without a clip), the positive output scale folded into the last
    layer's weights and bias and into the bounds."""
    m = last.w.shape[1]
    lo = np.full(m, -np.inf) if out_lo is None else out_lo
    hi = np.full(m, np.inf) if out_hi is None else out_hi
    if scale is not None:  # clip(y, lo, hi) * s == clip(y * s, lo * s, hi * s) for s > 0
        last.w = last.w * scale
        last.b = last.b * scale
        lo, hi = lo * scale, hi * scale
    return lo, hi


# ---------------------------------------------------------------------------------------------
# 2. scales and integer parameters


def tanh_table() -> np.ndarray:
    """Q15 tanh at k * 2^-6, k = 0 .. 512 (the last entry 32768 = 1.0, held in uint16)."""
    k = np.arange(TANH_SEGMENTS + 1, dtype=np.float64)
    return np.floor(np.tanh(k / 64.0) * 2**TANH_TABLE_FRAC + 0.5).astype(np.int64)


TANH_TABLE = tanh_table()


def tanh_q(z: np.ndarray, out_frac: int) -> np.ndarray:
    """The integer tanh: Q16 int32 codes -> Q(out_frac) int16 codes (Q15 table, linear interpolation and
    rounding half up to Q(out_frac) in one step; 1.0 = 2^out_frac beyond |z| = 8, clamped to 32767)."""
    z = np.asarray(z, dtype=np.int64)
    az = np.abs(z)
    sat = az >= TANH_SAT
    k = np.where(sat, 0, az >> TANH_SEG_BITS)
    f = az & ((1 << TANH_SEG_BITS) - 1)
    t0, t1 = TANH_TABLE[k], TANH_TABLE[np.minimum(k + 1, TANH_SEGMENTS)]
    s = TANH_SEG_BITS + TANH_TABLE_FRAC - out_frac  # interpolate and round to Q(out_frac) in one step
    y = np.where(sat, 1 << out_frac, ((t0 << TANH_SEG_BITS) + (t1 - t0) * f + (1 << (s - 1))) >> s)
    y = np.minimum(y, INT16_MAX)
    return np.where(z < 0, -y, y)


def tanh_q_error(out_frac: int) -> float:
    """max |tanh_q(z) / 2^out_frac - tanh(z / 2^16)| over every int32 z: exhaustive on [0, 8] (odd
    function), and beyond 8 the constant top code against tanh's range (tanh(8), 1)."""
    z = np.arange(TANH_SAT + 1, dtype=np.int64)
    err = np.abs(tanh_q(z, out_frac) / 2.0**out_frac - np.tanh(z / 2.0**Z_FRAC)).max()
    top = float(tanh_q(np.array([TANH_SAT]), out_frac)[0]) / 2.0**out_frac
    return float(max(err, abs(top - 1.0), abs(top - math.tanh(8.0))))


@dataclass
class QInput:
    fx: np.ndarray        # raw input i as int32 Q(fx_i), saturating at +-X_SAT
    fz: int               # first-layer input format Q(fz), int16
    A: np.ndarray         # z code = round((X * A + C) / 2^S), clamped to [lo_code, hi_code]
    C: np.ndarray
    S: np.ndarray
    lo_code: np.ndarray
    hi_code: np.ndarray
    flip_wr: np.ndarray | None  # d = sum Wr_i X_i (int64); flip when d < 0
    flip_neg: np.ndarray | None  # bool: components negated by the flip
    fr: int = 0


@dataclass
class QLayer:
    n_in: int
    n_out: int
    n_in_pad: int         # even (input pairs)
    n_out_pad: int        # multiple of BLOCK
    fx_in: int
    fw: np.ndarray        # per output channel (padded)
    wq: np.ndarray        # int64 [n_in_pad, n_out_pad]
    bq: np.ndarray        # int64 [n_out_pad]: bias + the rounding constant 2^(shift - 1)
    shift: np.ndarray     # requantisation right shift per channel (>= 1): acc >> shift rounds half up
    act: str
    out_frac: np.ndarray  # tanh: Q(fh) of the next layer (all equal); linear: fo per output
    acc_bound: np.ndarray  # proven max |accumulator| per channel, any input
    # layers other than tanh-without-clip and a linear output (quantize_act_layer): the clamp of the codes
    # (the activation's clip and the int16 / output range) and leaky_relu's slope alpha ~ leaky_a / 2^leaky_s
    lo_code: np.ndarray | None = None
    hi_code: np.ndarray | None = None
    leaky_a: int = 0
    leaky_s: int = 1

    @property
    def generic(self) -> bool:
        """Computed as a plain dense layer (int32 accumulators) and then the activation per element."""
        return self.lo_code is not None


@dataclass
class QNet:
    inp: QInput
    layers: list[QLayer]
    out_lo_code: np.ndarray
    out_hi_code: np.ndarray
    fh: int
    env_lo_bits: np.ndarray | None  # float32 bit patterns of the envelope, as order keys
    env_hi_bits: np.ndarray | None
    # output affine map (RealNet.out_a / out_c): Y = round_half_up((y A + C) / 2^S) in Q(out_frac), int64
    out_A: np.ndarray | None = None
    out_C: np.ndarray | None = None
    out_S: np.ndarray | None = None
    out_frac: np.ndarray | None = None  # the outputs' formats (None: the last layer's out_frac)

    @property
    def final_frac(self) -> np.ndarray:
        last = self.layers[-1]
        return last.out_frac[:last.n_out] if self.out_frac is None else self.out_frac

    @property
    def weight_bytes(self) -> int:
        return int(sum(2 * q.wq.size + 4 * q.bq.size for q in self.layers))


def _floor_log2(v: float) -> int:
    return int(math.floor(math.log2(v)))


def _quant_input(net: RealNet, env_lo: np.ndarray, env_hi: np.ndarray) -> tuple[QInput, np.ndarray, np.ndarray]:
    f = net.front
    n = net.n_in
    m = np.maximum(np.abs(env_lo), np.abs(env_hi))
    # the int32 codes cover twice the envelope, and every x the network's input clip has not yet saturated,
    # so outside the envelope the integer input saturates only where the network's own clip does
    cover = 2.0 * m
    with np.errstate(divide="ignore", invalid="ignore"):
        for bound in (f.clip_lo, f.clip_hi):
            edge = np.abs((bound - f.c) / f.a) * 1.01
            cover = np.where(np.isfinite(edge), np.maximum(cover, edge), cover)
    fx = np.array([min(MAX_FRAC, _floor_log2(X_SAT / v)) if v > 0 else 30 for v in cover], dtype=np.int64)
    # first-layer input range over the envelope -> fz
    zlo, zhi = _front_interval(f, env_lo.copy(), env_hi.copy())
    # cover the envelope's z range and, where the network clips its input, the whole clip range: outside
    # the envelope the integer input then saturates where the network's clip does, not earlier
    zreach = np.maximum(np.abs(zlo), np.abs(zhi))
    clip_mag = np.maximum(np.abs(f.clip_lo), np.abs(f.clip_hi))
    zmax = float(np.max(np.where(np.isfinite(clip_mag), np.maximum(zreach, clip_mag), zreach)))
    fz = min(15, _floor_log2(INT16_MAX / zmax)) if zmax > 0 else 15
    A = np.zeros(n, dtype=np.int64)
    C = np.zeros(n, dtype=np.int64)
    S = np.ones(n, dtype=np.int64)
    for i in range(n):
        ai = f.a[i] * 2.0 ** (fz - int(fx[i]))
        if ai != 0.0:
            S[i] = 29 - _floor_log2(abs(ai))
        if S[i] < 1 or S[i] > 61:
            raise CodegenError(f"--precision int16: input {i}'s scale {f.a[i]:g} is out of the int16 range")
        A[i] = round_away(np.array([ai * 2.0 ** int(S[i])]))[0]
        cv = f.c[i] * 2.0 ** (fz + int(S[i]))
        if abs(cv) + X_SAT * abs(int(A[i])) + 2.0 ** int(S[i]) >= INT64_BUDGET:
            raise CodegenError(f"--precision int16: input {i}'s offset {f.c[i]:g} is out of the int64 budget")
        C[i] = round_away(np.array([cv]))[0]
    lo_code = np.array([max(-INT16_MAX, _i(math.ceil(v * 2**fz))) if np.isfinite(v) else -INT16_MAX
                        for v in f.clip_lo], dtype=np.int64)
    hi_code = np.array([min(INT16_MAX, _i(math.floor(v * 2**fz))) if np.isfinite(v) else INT16_MAX
                        for v in f.clip_hi], dtype=np.int64)
    wr = neg = None
    fr = 0
    if f.flip_w is not None:
        assert f.flip_s is not None
        for fr in range(90, -90, -1):
            wr = round_away(f.flip_w * 2.0 ** (fr - fx.astype(np.float64)))
            if np.abs(wr).max() <= ACC_MAX and int(np.abs(wr).sum()) * X_SAT < INT64_BUDGET:
                break
        neg = f.flip_s < 0
    return QInput(fx, fz, A, C, S, lo_code, hi_code, wr, neg, fr), zlo, zhi


def _pad_to(n: int, m: int) -> int:
    return (n + m - 1) // m * m


def _quant_layer(layer: Layer, fx_in: int, xmax: np.ndarray, out_frac: int | None,
                 out_abs: np.ndarray | None) -> QLayer:
    """Per-channel weight scales (largest with provably no accumulator overflow); out_frac: tanh layers'
    output format; out_abs: the linear layer's proven output magnitude bound (for its Q formats)."""
    n_in, n_out = layer.w.shape
    ni, no = _pad_to(n_in, 2), _pad_to(n_out, BLOCK)
    w = np.zeros((ni, no))
    w[:n_in, :n_out] = layer.w
    b = np.zeros(no)
    b[:n_out] = layer.b
    xm = np.zeros(ni, dtype=np.int64)
    xm[:n_in] = xmax
    fw = np.zeros(no, dtype=np.int64)
    wq = np.zeros((ni, no), dtype=np.int64)
    bq = np.zeros(no, dtype=np.int64)
    shift = np.ones(no, dtype=np.int64)
    ofrac = np.zeros(no, dtype=np.int64)
    acc_bound = np.zeros(no, dtype=np.int64)
    lowest = Z_FRAC + 1 - fx_in  # tanh layers: the requantisation to Q16 shifts right by >= 1
    for j in range(no):
        for f in range(60, -60, -1):
            scaled = w[:, j] * 2.0**f
            bj = b[j] * 2.0 ** (f + fx_in)
            if np.abs(scaled).max() >= INT16_MAX + 0.5 or abs(bj) >= ACC_MAX:
                continue
            col = round_away(scaled)
            bqj = int(round_away(np.array([bj]))[0])
            # + the rounding constant 2^(shift - 1) < 2^(fx_in + f) folded into the bias below
            bound = abs(bqj) + int(np.abs(col) @ xm) + 2 ** max(fx_in + f - 1, 0)
            if bound <= ACC_MAX:
                break
        else:
            raise CodegenError("--precision int16: no weight scale fits the 32-bit accumulator")
        if layer.act == "tanh":
            if f < lowest and np.any(col != 0):
                raise CodegenError(f"--precision int16: weights of a layer ({np.abs(w[:, j]).max():g}) are too large "
                                   "for int16 codes")
            f = max(f, lowest)
            col = round_away(w[:, j] * 2.0**f)
            bqj = int(round_away(np.array([b[j] * 2.0 ** (f + fx_in)]))[0])
            sh = fx_in + f - Z_FRAC
            assert out_frac is not None
            of = out_frac
        else:
            assert out_abs is not None
            mag = float(out_abs[j]) if j < n_out else 1.0
            of = min(fx_in + f - 1, _floor_log2(OUT_MAX / mag) if mag > 0 else 30)
            sh = fx_in + f - of
        bqj += 1 << (sh - 1)  # the requantisation's rounding constant: acc >> sh then rounds half up
        fw[j], wq[:, j], bq[j], shift[j], ofrac[j] = f, col, bqj, sh, of
        acc_bound[j] = abs(bqj) + int(np.abs(col) @ xm)
        assert acc_bound[j] <= ACC_MAX
    return QLayer(n_in, n_out, ni, no, fx_in, fw, wq, bq, shift, layer.act, ofrac, acc_bound)


def float_keys(v: np.ndarray) -> np.ndarray:
    """Order keys of binary32 values (the C's rpod_q_order_key): integer compare == float compare."""
    bits = np.asarray(v, dtype=np.float32).view(np.uint32).astype(np.int64)
    mag = bits & 0x7FFFFFFF
    return np.where(bits >> 31 != 0, -mag, mag)


def quantize(net: RealNet, env_lo: np.ndarray, env_hi: np.ndarray, fh: int) -> QNet:
    inp, _, _ = _quant_input(net, env_lo, env_hi)
    if fh > SIGMOID_MAX_FH and any(L.act == "sigmoid" for L in net.layers):
        raise CodegenError(f"--precision int16: a sigmoid layer needs the hidden format Q{fh} + 1 <= Q15")
    ranges = real_ranges(net, env_lo, env_hi)
    layers = []
    fx_in = inp.fz
    xmax = np.maximum(np.abs(inp.lo_code), np.abs(inp.hi_code))
    for li, layer in enumerate(net.layers):
        last = li == len(net.layers) - 1
        if layer.act == "tanh" and layer.lo is None and not last:
            q = _quant_layer(layer, fx_in, xmax, fh, None)
            fx_in = fh
            top = int(tanh_q(np.array([TANH_SAT]), fh)[0])
            xmax = np.full(q.n_out, top, dtype=np.int64)
        elif layer.act == "linear" and last and net.out_a is None:
            # output magnitude: the clip, else what the accumulator bound allows (computed at the largest scale)
            probe = _quant_layer(layer, fx_in, xmax, None, np.ones(layer.w.shape[1]))
            from_acc = probe.acc_bound[:probe.n_out] / 2.0 ** (fx_in + probe.fw[:probe.n_out].astype(np.float64))
            mag = np.minimum(np.maximum(np.abs(net.out_lo), np.abs(net.out_hi)), from_acc * (1 + 1e-9))
            q = _quant_layer(layer, fx_in, xmax, None, mag)
        else:
            q = quantize_act_layer(layer, fx_in, xmax, fh, ranges[li], OUT_MAX if last else INT16_MAX)
            fx_in = int(q.out_frac[0])
            assert q.lo_code is not None and q.hi_code is not None
            xmax = np.maximum(np.abs(q.lo_code), np.abs(q.hi_code))[:q.n_out]
        layers.append(q)
    qn = QNet(inp, layers, np.zeros(0, np.int64), np.zeros(0, np.int64), fh, float_keys(env_lo), float_keys(env_hi))
    if net.out_a is not None and net.out_c is not None:
        qn.out_A, qn.out_C, qn.out_S, qn.out_frac = _quant_output_affine(net, layers[-1], ranges[-1])
    fo = qn.final_frac
    qn.out_lo_code = np.array([max(-OUT_MAX, _i(math.ceil(v * 2.0 ** int(f)))) if np.isfinite(v) else -OUT_MAX
                               for v, f in zip(net.out_lo, fo)], dtype=np.int64)
    qn.out_hi_code = np.array([min(OUT_MAX, _i(math.floor(v * 2.0 ** int(f)))) if np.isfinite(v) else OUT_MAX
                               for v, f in zip(net.out_hi, fo)], dtype=np.int64)
    return qn


SIGMOID_MAX_FH = 13  # sigmoid codes 2^fh + tanh code in Q(fh + 1): 1.0 = 2^(fh + 1) <= 2^14 fits int16


def act_range(layer: Layer, plo: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The range of the layer's activation and clip over pre-activations [plo, phi] (all monotone here)."""
    if layer.act == "linear":
        lo, hi = plo.copy(), phi.copy()
    else:
        fn = intervals.ELEMENTWISE[layer.act]
        lo, hi = fn.monotone_range({"alpha": layer.alpha}, plo, phi)
        lo, hi = intervals.widen(lo, hi, 1.0, WIDEN_REL, WIDEN_ABS)
    if layer.lo is not None and layer.hi is not None:
        lo, hi = np.clip(lo, layer.lo, layer.hi), np.clip(hi, layer.lo, layer.hi)
    return lo, hi


def real_ranges(net: RealNet, env_lo: np.ndarray, env_hi: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """Per layer (pre_lo, pre_hi, out_lo, out_hi): interval bounds of the real network over the envelope."""
    lo, hi = _front_interval(net.front, env_lo.astype(np.float64), env_hi.astype(np.float64))
    out: list[tuple[np.ndarray, ...]] = []
    for layer in net.layers:
        plo, phi, _ = intervals.affine_interval(lo, hi, layer.w, layer.b, WIDEN_REL, WIDEN_ABS)
        lo, hi = act_range(layer, plo, phi)
        out.append((plo, phi, lo, hi))
    return out


def _clamp_codes(layer: Layer, n_pad: int, f: int, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """The codes' clamp in Q(f): the layer's clip rounded inward, within +-limit (relu: from 0)."""
    n = layer.w.shape[1]
    lo = np.full(n_pad, -limit, dtype=np.int64)
    hi = np.full(n_pad, limit, dtype=np.int64)
    if layer.lo is not None and layer.hi is not None:
        for j in range(n):
            if np.isfinite(layer.lo[j]):
                lo[j] = max(-limit, min(limit, _i(math.ceil(layer.lo[j] * 2.0**f))))
            if np.isfinite(layer.hi[j]):
                hi[j] = min(limit, max(-limit, _i(math.floor(layer.hi[j] * 2.0**f))))
    if layer.act in ("relu", "sigmoid"):
        lo = np.maximum(lo, 0)
    return lo, np.maximum(lo, hi)


def quantize_act_layer(layer: Layer, fx_in: int, xmax: np.ndarray, fh: int, rng: tuple[np.ndarray, ...],
                       limit: int) -> QLayer:
    """A layer computed as dense (int32 accumulators) then its activation per element, clamped to its clip
    and to +-limit codes: tanh and sigmoid through the tanh table (sigmoid(v) = (1 + tanh(v / 2)) / 2 with
    the halving exact in the weights, codes 2^fh + tanh code in Q(fh + 1)); relu, leaky_relu and linear
    requantised to one Q(fo) for all outputs, fo the largest that holds the real range (rng: real_ranges)."""
    if layer.act in ("tanh", "sigmoid"):
        half = 0.5 if layer.act == "sigmoid" else 1.0
        q = _quant_layer(Layer(layer.w * half, layer.b * half, "tanh"), fx_in, xmax, fh, None)
        q.act = layer.act
        fo = fh + (1 if layer.act == "sigmoid" else 0)
        q.out_frac = np.full(q.n_out_pad, fo, dtype=np.int64)
        q.lo_code, q.hi_code = _clamp_codes(layer, q.n_out_pad, fo, min(limit, INT16_MAX))
        return q
    probe = _quant_layer(Layer(layer.w, layer.b, "linear"), fx_in, xmax, None, np.ones(layer.w.shape[1]))
    mag = float(np.max(np.maximum(np.abs(rng[2]), np.abs(rng[3]))))
    fo = min(int(np.min(fx_in + probe.fw - 1)), _floor_log2(limit / mag) if mag > 0 else MAX_FRAC, MAX_FRAC)
    sh = fx_in + probe.fw - fo
    bias = probe.bq - (np.int64(1) << (probe.shift - 1)) + (np.int64(1) << (sh - 1))
    acc = np.abs(bias) + np.abs(probe.wq).T @ np.pad(xmax, (0, probe.n_in_pad - len(xmax)))
    if np.any(acc > ACC_MAX):
        raise CodegenError("--precision int16: no weight scale fits the 32-bit accumulator")
    q = QLayer(probe.n_in, probe.n_out, probe.n_in_pad, probe.n_out_pad, fx_in, probe.fw, probe.wq, bias, sh,
               layer.act, np.full(probe.n_out_pad, fo, dtype=np.int64), acc)
    q.lo_code, q.hi_code = _clamp_codes(layer, q.n_out_pad, fo, limit)
    if layer.act == "leaky_relu" and layer.alpha > 0.0:
        q.leaky_s = 14 - _floor_log2(layer.alpha)  # alpha * 2^s in [2^14, 2^15)
        q.leaky_a = int(round_away(np.array([layer.alpha * 2.0**q.leaky_s]))[0])
    return q


def _quant_output_affine(net: RealNet, last: QLayer, rng: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Y = round((y A + C) / 2^S) for the output map a y + c (y: the last layer's codes in Q(fy)): the
    output format from the interval of a y + c, A with 30 significant bits."""
    assert net.out_a is not None and net.out_c is not None
    a, c = net.out_a, net.out_c
    fy = last.out_frac[:last.n_out].astype(np.int64)
    ymag = np.maximum(np.abs(rng[2]), np.abs(rng[3]))
    mag = np.abs(a) * ymag + np.abs(c)
    fo = np.array([min(MAX_FRAC, _floor_log2(OUT_MAX / v)) if v > 0 else 30 for v in mag], dtype=np.int64)
    A, C, S = (np.zeros(len(a), dtype=np.int64) for _ in range(3))
    for j in range(len(a)):
        sj = 29 - _floor_log2(abs(a[j]) * 2.0 ** int(fo[j] - fy[j])) if a[j] != 0 else 1
        if sj < 1 or sj > 61:
            raise CodegenError(f"--precision int16: output {j}'s scale {a[j]:g} is out of range")
        S[j] = sj
        A[j] = round_away(np.array([a[j] * 2.0 ** int(fo[j] - fy[j] + sj)]))[0]
        cv = c[j] * 2.0 ** int(fo[j] + sj)
        if abs(cv) + abs(int(A[j])) * 2.0**24 + 2.0**sj >= INT64_BUDGET:
            raise CodegenError(f"--precision int16: output {j}'s offset {c[j]:g} is out of the int64 budget")
        C[j] = round_away(np.array([cv]))[0]
    return A, C, S, fo


# ---------------------------------------------------------------------------------------------
# 3. the integer controller (bit-exact model of the generated C)

STATUS_OK, STATUS_WARN, STATUS_NONFINITE_INPUT = 0, 1, -1


def from_bits(bits: np.ndarray, fx: np.ndarray) -> np.ndarray:
    """binary32 bit patterns -> round-half-away(x * 2^fx), saturated at +-X_SAT (the C's rpod_q_from_bits)."""
    bits = bits.astype(np.int64)
    e = (bits >> 23) & 0xFF
    m = bits & 0x7FFFFF
    m = np.where(e == 0, m, m | 0x800000)
    e = np.where(e == 0, 1, e)
    sh = e - 150 + fx
    shl = np.clip(sh, 0, 7)
    up = np.where((sh > 7) | (m > (X_SAT >> shl)), X_SAT, m << shl)
    nsh = np.clip(-sh, 1, 25)
    down = np.where(sh < -25, 0, np.minimum((m + (1 << (nsh - 1))) >> nsh, X_SAT))
    mag = np.where(sh >= 0, up, down)
    return np.where((bits >> 31) != 0, -mag, mag)


def to_float(y: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """int codes (|y| <= OUT_MAX) -> binary32 y * 2^-frac (exact)."""
    return (y.astype(np.float64) * 2.0 ** (-frac.astype(np.float64))).astype(np.float32)


def run(q: QNet, x: np.ndarray, with_layers: bool = False) -> tuple[np.ndarray, np.ndarray] | tuple:
    """The integer controller on float32 inputs (n, n_in): (outputs float32 (n, n_out), status int32)."""
    x = np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1, len(q.inp.fx)))
    bits = x.view(np.uint32).astype(np.int64)
    finite = ((bits & 0x7F800000) != 0x7F800000).all(1)
    keys = np.where(bits >> 31 != 0, -(bits & 0x7FFFFFFF), bits & 0x7FFFFFFF)
    inside: np.ndarray = np.ones(len(x), dtype=bool)
    if q.env_lo_bits is not None:
        inside = np.asarray(((keys >= q.env_lo_bits) & (keys <= q.env_hi_bits)).all(1))
    X = from_bits(np.where(finite[:, None], bits, 0), q.inp.fx)
    if q.inp.flip_wr is not None and q.inp.flip_neg is not None:
        d = X @ q.inp.flip_wr
        X = np.where((d < 0)[:, None] & q.inp.flip_neg[None, :], -X, X)
    t = X * q.inp.A + q.inp.C
    h = np.clip(rshift_round(t, q.inp.S), q.inp.lo_code, q.inp.hi_code)
    trace = [h]
    for layer in q.layers:
        hp = np.zeros((len(h), layer.n_in_pad), dtype=np.int64)
        hp[:, :layer.n_in] = h[:, :layer.n_in]
        acc = hp @ layer.wq + layer.bq
        assert np.abs(acc).max(initial=0) <= ACC_MAX
        if layer.generic:
            h = act_codes(layer, acc, q.fh)
        elif layer.act == "tanh":
            h = tanh_q(acc >> layer.shift, int(layer.out_frac[0]))
        else:
            h = (acc >> layer.shift)[:, :layer.n_out]
        trace.append(h)
    h = h[:, :q.layers[-1].n_out]
    if q.out_A is not None and q.out_C is not None and q.out_S is not None:
        h = rshift_round(h * q.out_A + q.out_C, q.out_S)
    y = np.clip(h, q.out_lo_code, q.out_hi_code)
    out = to_float(y, q.final_frac)
    out[~finite] = 0.0
    status = np.where(~finite, STATUS_NONFINITE_INPUT, np.where(inside, STATUS_OK, STATUS_WARN)).astype(np.int32)
    if with_layers:
        return out, status, trace
    return out, status


def act_codes(layer: QLayer, acc: np.ndarray, fh: int) -> np.ndarray:
    """A generic layer's activation on its accumulators (the C's rpod_q_*1 kernels), clamped to its codes."""
    z = acc >> layer.shift
    if layer.act == "tanh":
        y = tanh_q(z, fh)
    elif layer.act == "sigmoid":
        y = (1 << fh) + tanh_q(z, fh)
    elif layer.act == "leaky_relu":
        y = np.where(z < 0, (z * layer.leaky_a + (1 << (layer.leaky_s - 1))) >> layer.leaky_s, z)
    else:  # relu (its clamp starts at 0) and linear
        y = z
    assert layer.lo_code is not None and layer.hi_code is not None
    return np.clip(y, layer.lo_code, layer.hi_code)


# ---------------------------------------------------------------------------------------------
# 4. the format, by the certifier's bound


def choose(net: RealNet, env_lo: np.ndarray, env_hi: np.ndarray, bound_net: Net) -> tuple[QNet, dict[str, Any]]:
    """The hidden format fh (Q8 .. Q15) with the smallest certified error (relative to each output's clip
    half-range, or absolute without a clip), the bound being the certifier's (certify/fixed_error, over
    the envelope as one box, on `bound_net`: the same model as read by certify/netread); returns the QNet
    and {"bound": per output, "flip_margin": the hemisphere test's margin of that bound}."""
    from rpod.certify import fixed_error as FE
    from rpod.certify.netread import CertifyError

    span = np.where(np.isfinite(net.out_hi - net.out_lo), (net.out_hi - net.out_lo) / 2.0, 1.0)
    flip_w = np.zeros(net.n_in) if net.front.flip_w is None else net.front.flip_w
    best = None
    unbounded: CertifyError | None = None
    for fh in range(8, 16):
        try:
            q = quantize(net, env_lo, env_hi, fh)
            model = FE.IntModel.from_data(integer_model_data(q))
            bound = FE.box_bound(bound_net, model, env_lo, env_hi)
        except CodegenError:
            continue
        except CertifyError as exc:  # no sound bound for this format: never a manifest without one
            unbounded = exc
            continue
        if not np.all(np.isfinite(bound)):
            unbounded = CertifyError("int16 certification: the bound is not finite over the envelope")
            continue
        score = float(np.max(bound / span))
        if best is None or score < best[0]:
            best = (score, q, {"bound": bound, "flip_margin": FE.flip_margin(model, flip_w, env_lo, env_hi)})
    if best is None and unbounded is not None:
        raise CodegenError(f"--precision int16: no sound error bound for this network ({unbounded})")
    if best is None:
        raise CodegenError("--precision int16: no hidden fixed-point format fits this network")
    return best[1], best[2]


def integer_model_data(q: QNet) -> dict[str, Any]:
    """The integer controller as plain data (every integer the generated C holds, and the formats that
    give them their meaning): what certify/fixed_error bounds."""
    qi = q.inp
    return {
        "fx": qi.fx.tolist(), "x_sat": X_SAT, "fz": int(qi.fz),
        "flip_w": None if qi.flip_wr is None else qi.flip_wr.tolist(),
        "flip_neg": None if qi.flip_neg is None else qi.flip_neg.tolist(),
        "A": qi.A.tolist(), "C": qi.C.tolist(), "S": qi.S.tolist(),
        "lo_code": qi.lo_code.tolist(), "hi_code": qi.hi_code.tolist(),
        "layers": [{"wq": L.wq.tolist(), "bq": L.bq.tolist(), "shift": L.shift.tolist(), "act": L.act,
                    "f_in": int(L.fx_in), "out_frac": L.out_frac.tolist(),
                    **({} if not L.generic or L.lo_code is None or L.hi_code is None else {
                        "lo_code": L.lo_code.tolist(), "hi_code": L.hi_code.tolist(),
                        "leaky_a": int(L.leaky_a), "leaky_s": int(L.leaky_s)})} for L in q.layers],
        "out_lo_code": q.out_lo_code.tolist(), "out_hi_code": q.out_hi_code.tolist(),
        **({} if q.out_A is None or q.out_C is None or q.out_S is None else {
            "out_A": q.out_A.tolist(), "out_C": q.out_C.tolist(), "out_S": q.out_S.tolist(),
            "out_frac": q.final_frac.tolist()}),
        "tanh_table": TANH_TABLE.tolist(), "tanh_seg_bits": TANH_SEG_BITS, "tanh_frac": TANH_TABLE_FRAC,
        "fh": int(q.fh),
    }
