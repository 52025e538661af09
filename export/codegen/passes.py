"""Passes over the IR, between parsing (onnx_graph, which also folds constants) and C emission (c_emit).

Transforms, in this order (`optimise`):

- dead-code elimination: ops whose result never reaches the output are dropped;
- bias fusion: a bias-free dense op followed by the Add of a constant vector becomes one dense op
  with a bias (the MatMul + Add pattern of nn.Linear exporters).

Analyses (`analyse`), whose results the emitter only prints:

- finiteness: which values are finite whenever the step function gets that far (the input is checked
  on entry, every dense output is checked, and ops whose row in opkinds.KINDS says keeps_finite keep
  finite operands finite), so a dense layer re-checks its input only when it may not be;
- layer grouping: the dense ops as layers, each with the activation that follows it and its role, "mlp"
  on the data path from input to output or "preprocessing" off it (e.g. the hemisphere-flip MatMul);
- buffer plan: stack buffers for the per-sample values, sized by each kind's span rule and reused once
  a value is dead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpod.export.codegen.ir import BOOL, CodegenError, Const, Op, Program, Ref
from rpod.export.codegen.opkinds import KINDS

# ---------------------------------------------------------------------------------------------
# transforms


def optimise(prog: Program) -> Program:
    """Dead-code elimination, then bias fusion (in place; returns prog)."""
    eliminate_dead(prog)
    fuse_bias(prog)
    return prog


def _uses(prog: Program) -> dict[int, int]:
    counts: dict[int, int] = {}
    for op in prog.ops:
        for a in op.args:
            if isinstance(a, Ref):
                counts[a.vid] = counts.get(a.vid, 0) + 1
    counts[prog.output] = counts.get(prog.output, 0) + 1
    return counts


def eliminate_dead(prog: Program) -> None:
    live = {prog.output}
    kept: list[Op] = []
    for op in reversed(prog.ops):
        if op.out in live:
            kept.append(op)
            live.update(a.vid for a in op.args if isinstance(a, Ref))
    prog.ops = kept[::-1]


def fuse_bias(prog: Program) -> None:
    """MatMul followed by Add(constant) becomes one dense op with a bias (the nn.Linear pattern)."""
    producer = {op.out: op for op in prog.ops}
    uses = _uses(prog)
    kept: list[Op] = []
    for op in prog.ops:
        if op.kind == "add":
            refs = [a for a in op.args if isinstance(a, Ref)]
            consts = [a for a in op.args if isinstance(a, Const)]
            if len(refs) == 1 and len(consts) == 1:
                d = producer.get(refs[0].vid)
                n = prog.values[op.out].length
                if d is not None and d.kind == "dense" and d.bias is None and uses[d.out] == 1 \
                        and prog.values[d.out].length == n and consts[0].array.size in (1, n):
                    d.bias = np.broadcast_to(consts[0].array, (n,)).astype(np.float64)
                    d.out = op.out
                    d.node = f"{d.node} + {op.node}"
                    d.op_type = f"{d.op_type}+Add"
                    d.attrs["origin"] += f", bias {consts[0].origin}"
                    if not np.isfinite(d.bias).all():
                        raise CodegenError(f"non-finite bias in node {op.node!r} (Add)")
                    continue
        kept.append(op)
    prog.ops = kept


# ---------------------------------------------------------------------------------------------
# analyses


def finite_values(prog: Program) -> set[int]:
    """Ids of the values known to be finite when computed (see the module docstring)."""
    finite = {0}
    for op in prog.ops:
        if op.kind == "dense":  # its output is checked
            finite.add(op.out)
        elif KINDS[op.kind].keeps_finite and all(
                a.vid in finite if isinstance(a, Ref) else bool(np.isfinite(a.array).all()) for a in op.args):
            finite.add(op.out)
    return finite


def main_path(prog: Program) -> set[int]:
    """Indexes of the ops on the data path from the input to the output: back from the output through
    each op's most recently computed data operand (control operands, e.g. Where's condition, skipped)."""
    producer = {op.out: k for k, op in enumerate(prog.ops)}
    path: set[int] = set()
    vid = prog.output
    while vid in producer:
        k = producer[vid]
        path.add(k)
        op = prog.ops[k]
        refs = [a for a in op.args[KINDS[op.kind].control_args:] if isinstance(a, Ref)]
        if not refs:
            break
        vid = max(refs, key=lambda r: r.vid).vid
    return path


def layers(prog: Program) -> list[dict[str, Any]]:
    """The dense ops as the manifest lists them, numbered from 1 in program order."""
    main = main_path(prog)
    out: list[dict[str, Any]] = []
    for k, op in enumerate(prog.ops):
        if op.kind != "dense":
            continue
        assert op.weight is not None
        nxt = prog.ops[k + 1] if k + 1 < len(prog.ops) else None
        act = "linear"
        if nxt is not None and KINDS[nxt.kind].layer_activation and isinstance(nxt.args[0], Ref) \
                and nxt.args[0].vid == op.out:
            act = nxt.kind
        out.append({"index": len(out) + 1, "node": op.node, "onnx_op": op.op_type,
                    "in": int(op.weight.shape[0]), "out": int(op.weight.shape[1]),
                    "bias": op.bias is not None, "activation": act,
                    "role": "mlp" if k in main else "preprocessing"})
    return out


def _round_up(n: int, m: int) -> int:
    return (n + m - 1) // m * m


@dataclass
class Buffer:
    name: str
    kind: str  # FLOAT or BOOL
    size: int  # elements


@dataclass
class BufferPlan:
    """Where each value lives (`buf[vid]`: a buffer name, "in" for the input) and how many elements the
    C writes for it (`span[vid]`)."""

    buffers: list[Buffer] = field(default_factory=list)
    buf: dict[int, str] = field(default_factory=dict)
    span: dict[int, int] = field(default_factory=dict)


def plan_buffers(prog: Program, pad: int) -> BufferPlan:
    """Linear scan: a value takes a free buffer of its kind (the largest) or a new one; an op that writes
    in place (span rule "input" or "length") may take over an operand's buffer that dies with it."""
    plan = BufferPlan(buf={0: "in"}, span={0: prog.n_in})
    last: dict[int, int] = {}
    for k, op in enumerate(prog.ops):
        for a in op.args:
            if isinstance(a, Ref):
                last[a.vid] = k
    last[prog.output] = len(prog.ops)
    free: list[Buffer] = []
    by_name: dict[str, Buffer] = {}
    for k, op in enumerate(prog.ops):
        out = prog.values[op.out]
        refs = [a for a in op.args if isinstance(a, Ref)]
        rule = KINDS[op.kind].span
        if rule == "padded":
            span = _round_up(out.length, pad)
        elif rule == "input":
            span = plan.span[refs[0].vid]
        else:
            span = out.length
        plan.span[op.out] = span
        chosen: Buffer | None = None
        if rule != "padded":
            for a in refs:
                v = prog.values[a.vid]
                if a.vid != 0 and last[a.vid] == k and v.kind == out.kind and v.length == out.length:
                    chosen = by_name[plan.buf[a.vid]]
                    break
        if chosen is None:
            same = [b for b in free if b.kind == out.kind]
            if same:
                chosen = max(same, key=lambda b: (b.size, b.name))
                free.remove(chosen)
            else:
                prefix = "m" if out.kind == BOOL else "b"
                chosen = Buffer(f"{prefix}{len(plan.buffers)}", out.kind, 0)
                plan.buffers.append(chosen)
                by_name[chosen.name] = chosen
        chosen.size = max(chosen.size, span)
        plan.buf[op.out] = chosen.name
        # release operands that die here (after allocating: a length-1 operand must not
        # share a buffer with a longer result it is broadcast into)
        for vid in {r.vid for r in refs}:
            if vid != 0 and last[vid] == k and plan.buf[vid] != chosen.name:
                b = by_name[plan.buf[vid]]
                if b not in free:
                    free.append(b)
    return plan


@dataclass
class Analysis:
    finite: set[int]
    layers: list[dict[str, Any]]
    plan: BufferPlan


def analyse(prog: Program, pad: int) -> Analysis:
    """Every analysis the emitter needs; pad: dense outputs are padded to a multiple of this."""
    return Analysis(finite=finite_values(prog), layers=layers(prog), plan=plan_buffers(prog, pad))


# ---------------------------------------------------------------------------------------------
# fixed point: folds exact in real arithmetic (the int16 backend's lowering runs them on a copy)


def _exact_product(a: np.ndarray, b: np.ndarray, got: np.ndarray) -> bool:
    """True if got == a * b (broadcast) exactly in real arithmetic: float64 products of float32 data are
    exact; checked, not assumed (a factor already folded once may carry more bits)."""
    from fractions import Fraction

    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    return all(Fraction(float(x)) * Fraction(float(y)) == Fraction(float(z))
               for x, y, z in zip(a.ravel(), b.ravel(), np.broadcast_to(got, a.shape).ravel()))


def _exact_sum(a: np.ndarray, b: np.ndarray, got: np.ndarray) -> bool:
    from fractions import Fraction

    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    return all(Fraction(float(x)) + Fraction(float(y)) == Fraction(float(z))
               for x, y, z in zip(a.ravel(), b.ravel(), np.broadcast_to(got, a.shape).ravel()))


def _fold_arith_into_dense(d: Op, op: Op, n: int) -> bool:
    """d's output then `op` (add/sub/mul/div by a constant of 1 or n values) as new weights and bias of d,
    when every new number is exactly the real result; False (nothing changed) otherwise."""
    assert d.weight is not None
    first_is_ref = isinstance(op.args[0], Ref)
    const = op.args[1] if first_is_ref else op.args[0]
    assert isinstance(const, Const)
    v = np.broadcast_to(np.asarray(const.array, np.float64).ravel(), (n,))
    w = d.weight.astype(np.float64)
    b = np.zeros(n) if d.bias is None else d.bias.astype(np.float64)
    if op.kind == "mul" or (op.kind == "div" and first_is_ref and np.all(v != 0) and np.all(np.frexp(v)[0] == 0.5)):
        s = v if op.kind == "mul" else 1.0 / v  # 1 / 2^k: exact
        nw, nb = w * s[None, :], b * s
        ok = _exact_product(w, s[None, :], nw) and _exact_product(b, s, nb)
    elif op.kind in ("add", "sub"):
        sign = -1.0 if (op.kind == "sub" and not first_is_ref) else 1.0  # c - y = -y + c
        c = -v if (op.kind == "sub" and first_is_ref) else v
        nw, nb = sign * w, sign * b + c
        ok = _exact_sum(sign * b, c, nb)
    else:
        return False
    if not ok or not (np.isfinite(nw).all() and np.isfinite(nb).all()):
        return False
    d.weight, d.bias = nw, nb
    d.out = op.out
    d.node = f"{d.node} + {op.node}"
    d.op_type = f"{d.op_type}+{op.op_type}"
    return True


def _fold_dense_into_dense(d: Op, d2: Op) -> bool:
    """Two dense ops without anything between (y = (x W1 + b1) W2 + b2) as one, when W2 has at most one
    non-zero per column (a selection or scaling: the products are then single exact terms)."""
    assert d.weight is not None and d2.weight is not None
    w2 = d2.weight.astype(np.float64)
    if np.any((w2 != 0).sum(0) > 1):
        return False
    w1 = d.weight.astype(np.float64)
    b1 = np.zeros(w1.shape[1]) if d.bias is None else d.bias.astype(np.float64)
    b2 = np.zeros(w2.shape[1]) if d2.bias is None else d2.bias.astype(np.float64)
    rows = np.argmax(w2 != 0, axis=0)
    s = w2[rows, np.arange(w2.shape[1])]
    nw = w1[:, rows] * s[None, :]
    nb0 = b1[rows] * s
    nb = nb0 + b2
    if not (_exact_product(w1[:, rows], s[None, :], nw) and _exact_product(b1[rows], s, nb0)
            and _exact_sum(nb0, b2, nb)):
        return False
    d2.weight, d2.bias, d2.args = nw, nb, list(d.args)
    d2.node = f"{d.node} + {d2.node}"
    d2.op_type = f"{d.op_type}+{d2.op_type}"
    return True


def fold_for_fixed_point(prog: Program) -> Program:
    """In place (run it on a copy): a square diagonal bias-free dense op becomes an elementwise multiply
    (the pre-scale MatMul of some exporters); a constant add/sub/mul/div (power-of-two divisor) on a dense
    output, and a second dense op whose matrix selects or scales single columns, fold into the dense op's
    weights and bias. Each fold is done only where every new number equals the real result exactly, so
    the folded network is the same function in real arithmetic; anything else is left as it is."""
    for op in prog.ops:
        w = op.weight
        if op.kind == "dense" and op.bias is None and w is not None and w.shape[0] == w.shape[1] \
                and not np.any(w - np.diag(np.diag(w))):
            diag = np.diag(w).astype(np.float64).copy()
            op.kind, op.args = "mul", [op.args[0], Const(diag, f"diagonal of {op.node}")]
            op.weight = None
            op.op_type = f"{op.op_type} (diagonal)"
    changed = True
    while changed:
        changed = False
        producer = {op.out: op for op in prog.ops}
        uses = _uses(prog)
        for op in prog.ops:
            refs = [a for a in op.args if isinstance(a, Ref)]
            if len(refs) != 1 or op.kind not in ("add", "sub", "mul", "div", "dense"):
                continue
            d = producer.get(refs[0].vid)
            if d is None or d.kind != "dense" or uses[d.out] != 1:
                continue
            n = prog.values[op.out].length
            if op.kind == "dense":
                done = _fold_dense_into_dense(d, op)
            else:
                consts = [a for a in op.args if isinstance(a, Const)]
                done = len(consts) == 1 and consts[0].array.size in (1, n) and prog.values[d.out].length == n \
                    and _fold_arith_into_dense(d, op, n)
            if done:
                prog.ops.remove(d if op.kind == "dense" else op)
                changed = True
                break
    return prog
