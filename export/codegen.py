"""ONNX -> dependency-free C99 controller (`rpod codegen`).

generate() reads the ONNX graph into the per-sample IR of onnx_graph, lays out buffers
and weights, renders the jinja2 templates and writes the output directory atomically:
everything is produced in memory first, written into a temporary directory next to the
target and renamed into place, so a failure never leaves a half-written directory.

Output: <prefix>.h, <prefix>.c, rpod_mlp.h (kernels), bench_main.c + bench_policy.h
(native latency bench), Makefile, README.md (integrator notes), manifest.json.
Same ONNX bytes and options -> byte-identical files (no timestamps, no paths, sorted
JSON, floats printed with exact round-trip precision).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jinja2
import numpy as np

from .onnx_graph import (
    BOOL,
    FLOAT,
    CodegenError,
    Const,
    IOInfo,
    Op,
    Operand,
    Program,
    Ref,
    build_program,
    load_model,
    read_io_info,
)

__all__ = ["CodegenError", "generate", "GENERATOR_NAME"]

GENERATOR_NAME = "rpod codegen"
_TEMPLATES = Path(__file__).resolve().parent / "templates"
_C_RUNTIME = Path(__file__).resolve().parent.parent / "c_runtime"
_RUNTIME_FILES = ("rpod_mlp.h", "bench_main.c")  # copied verbatim; README.md too (see _render)
_RESERVED_PREFIXES = ("rpod_mlp", "bench_main", "bench_policy")
_STATUS = (
    ("OK", 0, "Valid action, input inside the validated envelope (or no envelope known)."),
    ("WARN_ENVELOPE", 1, "Valid action, but the input lies outside the validated envelope."),
    ("ERR_NONFINITE_INPUT", -1, "An input is NaN or +-Inf; every output is set to 0."),
    ("ERR_NONFINITE_OUTPUT", -2, "A value entering or leaving a dense layer, or an output, is not finite "
                             "(overflow); every output is set to 0."),
    ("ERR_NULL", -3, "in or out is NULL; out (if not NULL) is set to 0."),
)


def _generator_version() -> str:
    try:
        from rpod import __version__  # type: ignore[attr-defined]

        return str(__version__)
    except Exception:
        return "0.1.0"


# ---------------------------------------------------------------------------------------------
# C literals and text


@dataclass(frozen=True)
class _Prec:
    name: str  # "float" | "double"
    ctype: str
    sfx: str  # kernel suffix
    pad: int  # dense outputs are padded to a multiple of this (32 bytes)
    huge: str

    def lit(self, v: float) -> str:
        """Exact C literal: 9 significant digits round-trip binary32, 17 binary64."""
        v = float(v)
        if math.isnan(v):
            raise CodegenError("NaN constant")
        if self.name == "float":
            v = float(np.float32(v))
        if math.isinf(v):
            return f"{'-' if v < 0 else ''}{self.huge}"
        return f"{v:.8e}f" if self.name == "float" else f"{v:.16e}"

    def expr(self, v: float) -> str:
        """A literal for use inside an expression (negative values parenthesised)."""
        text = self.lit(v)
        return f"({text})" if text.startswith("-") else text


_PRECISIONS = {
    "float": _Prec("float", "float", "_f", 8, "HUGE_VALF"),
    "double": _Prec("double", "double", "_d", 4, "HUGE_VAL"),
}


def _comment(text: str) -> str:
    """Make arbitrary (metadata, node name) text safe inside a C block comment."""
    text = "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text).replace("\n", " "))
    return text.replace("*/", "* /").replace("/*", "/ *").replace("??", "? ?").replace("\\", "/")


def _round_up(n: int, m: int) -> int:
    return (n + m - 1) // m * m


def _format_rows(items: list[str], indent: str, per_line: int) -> list[str]:
    lines = []
    for k in range(0, len(items), per_line):
        chunk = ", ".join(items[k : k + per_line])
        lines.append(f"{indent}{chunk}{',' if k + per_line < len(items) else ''}")
    return lines


# ---------------------------------------------------------------------------------------------
# buffer plan


@dataclass
class _Buffer:
    name: str
    kind: str
    size: int


class _Plan:
    """Stack buffers for the per-sample values, reused once a value is dead (linear scan)."""

    def __init__(self, prog: Program, pad: int) -> None:
        self.prog = prog
        self.span: dict[int, int] = {0: prog.n_in}  # elements written (dense outputs are padded)
        self.buf: dict[int, str] = {0: "in"}
        self.buffers: list[_Buffer] = []
        last: dict[int, int] = {}
        for k, op in enumerate(prog.ops):
            for a in op.args:
                if isinstance(a, Ref):
                    last[a.vid] = k
        last[prog.output] = len(prog.ops)
        free: list[_Buffer] = []
        by_name: dict[str, _Buffer] = {}
        for k, op in enumerate(prog.ops):
            out = prog.values[op.out]
            refs = [a for a in op.args if isinstance(a, Ref)]
            if op.kind == "dense":
                span = _round_up(out.length, pad)
            elif op.kind == "act":
                span = self.span[refs[0].vid]
            else:
                span = out.length
            self.span[op.out] = span
            chosen: _Buffer | None = None
            if op.kind != "dense":  # elementwise: may overwrite an operand that dies here
                for a in refs:
                    v = prog.values[a.vid]
                    if a.vid != 0 and last[a.vid] == k and v.kind == out.kind and v.length == out.length:
                        chosen = by_name[self.buf[a.vid]]
                        break
            if chosen is None:
                same = [b for b in free if b.kind == out.kind]
                if same:
                    chosen = max(same, key=lambda b: (b.size, b.name))
                    free.remove(chosen)
                else:
                    prefix = "m" if out.kind == BOOL else "b"
                    chosen = _Buffer(f"{prefix}{len(self.buffers)}", out.kind, 0)
                    self.buffers.append(chosen)
                    by_name[chosen.name] = chosen
            chosen.size = max(chosen.size, span)
            self.buf[op.out] = chosen.name
            # release operands that die here (after allocating: a length-1 operand must not
            # share a buffer with a longer result it is broadcast into)
            for a in {r.vid for r in refs}:
                if a != 0 and last[a] == k and self.buf[a] != chosen.name:
                    b = by_name[self.buf[a]]
                    if b not in free:
                        free.append(b)


# ---------------------------------------------------------------------------------------------
# C emission


class _Emitter:
    def __init__(self, prog: Program, prec: _Prec, prefix: str) -> None:
        self.prog = prog
        self.p = prec
        self.prefix = prefix
        self.plan = _Plan(prog, prec.pad)
        self.arrays: list[str] = []
        self.body: list[str] = []
        self._const_names: dict[tuple[str, bytes], str] = {}
        self.layers: list[dict[str, Any]] = []
        self.op_list: list[dict[str, Any]] = []
        # values already known finite: the input (checked on entry), checked dense outputs, and what
        # finiteness-preserving activations make of them; a dense layer re-checks only other inputs
        self.finite: set[int] = {0}

    # -- arrays -------------------------------------------------------------------------------

    def _vector_literals(self, vec: np.ndarray, kind: str) -> list[str]:
        if kind == BOOL:
            return ["1u" if bool(v) else "0u" for v in vec]
        return [self.p.lit(v) for v in vec]

    def _const_array(self, c: Const, kind: str) -> str:
        key = (c.origin + kind, np.ascontiguousarray(c.array).tobytes())
        if key in self._const_names:
            return self._const_names[key]
        name = f"k_c{len(self._const_names)}"
        self._const_names[key] = name
        ctype = "uint8_t" if kind == BOOL else self.p.ctype
        lines = [f"/* {_comment(c.origin)}, {c.array.size} values */",
                 f"static const {ctype} {name}[{c.array.size}] = {{"]
        lines += _format_rows(self._vector_literals(c.array, kind), "    ", 4 if kind != BOOL else 16)
        lines.append("};")
        self.arrays.append("\n".join(lines))
        return name

    def _dense_arrays(self, j: int, op: Op) -> tuple[str, str]:
        assert op.weight is not None
        w = op.weight
        n_in, n_out = w.shape
        span = self.plan.span[op.out]
        wp = np.zeros((n_in, span))
        wp[:, :n_out] = w
        bp = np.zeros(span)
        if op.bias is not None:
            bp[:n_out] = op.bias
        with np.errstate(over="ignore"):
            fits = np.isfinite(wp.astype(np.float32)).all() and np.isfinite(bp.astype(np.float32)).all()
        if self.p.name == "float" and not fits:
            raise CodegenError(f"weights of node {op.node!r} overflow float; use precision=double")
        wname, bname = f"k_l{j}_w", f"k_l{j}_b"
        padnote = f" + {span - n_out} zero columns (whole 32-byte vectors)" if span > n_out else ""
        lines = [
            f"/* Dense {j} weight, node \"{_comment(op.node)}\" ({op.op_type}): {_comment(op.attrs['origin'])}.",
            f" * Stored [in {n_in}][out {n_out}{padnote}] for the per-input axpy loop. */",
            f"static const {self.p.ctype} {wname}[{n_in}][{span}] = {{",
        ]
        for i in range(n_in):
            lines.append(f"    {{ /* in {i} */")
            lines += _format_rows([self.p.lit(v) for v in wp[i]], "        ", 4)
            lines.append("    }," if i + 1 < n_in else "    }")
        lines.append("};")
        self.arrays.append("\n".join(lines))
        src = "zeros (no bias in the ONNX graph)" if op.bias is None else "from the same node(s)"
        lines = [f"/* Dense {j} bias, {n_out} values{padnote}: {src}. */",
                 f"static const {self.p.ctype} {bname}[{span}] = {{"]
        lines += _format_rows([self.p.lit(v) for v in bp], "    ", 4)
        lines.append("};")
        self.arrays.append("\n".join(lines))
        return wname, bname

    # -- statements ---------------------------------------------------------------------------

    def _operand(self, a: Operand, kind: str, n: int) -> str:
        """C expression for element i of an operand broadcast to length n."""
        if isinstance(a, Ref):
            idx = "0" if self.prog.values[a.vid].length == 1 else "i"
            return f"{self.plan.buf[a.vid]}[{idx}]"
        if a.array.size == 1:
            return "1u" if kind == BOOL and bool(a.array[0]) else "0u" if kind == BOOL else self.p.expr(a.array[0])
        return f"{self._const_array(a, kind)}[i]"

    def _elementwise(self, op: Op, dst: str, n: int, expr: str) -> None:
        if n == 1:
            self.body.append(f"    {dst}[0] = {expr.replace('[i]', '[0]')};")
        else:
            self.body += [f"    for (i = 0u; i < {n}u; ++i) {{", f"        {dst}[i] = {expr};", "    }"]

    def _dense(self, j: int, op: Op) -> None:
        assert op.weight is not None
        x = op.args[0]
        assert isinstance(x, Ref)
        n_in, n_out = op.weight.shape
        span = self.plan.span[op.out]
        xb, yb = self.plan.buf[x.vid], self.plan.buf[op.out]
        w, bias = self._dense_arrays(j, op)
        s = self.p.sfx
        self.body.append(f"    /* Dense {j}: {op.op_type} \"{_comment(op.node)}\", {n_in} -> {n_out} */")
        if x.vid not in self.finite:
            self.body.append(f"    ok &= rpod_mlp_all_finite{s}({n_in}u, {xb});")
        groups = n_in // 4
        if groups:
            self.body.append(
                f"    rpod_mlp_bias_axpy4{s}({span}u, &{xb}[0], {w}[0], {w}[1], {w}[2], {w}[3], {bias}, {yb});")
        else:
            self.body.append(f"    rpod_mlp_bias_axpy{s}({span}u, {xb}[0], {w}[0], {bias}, {yb});")
        if groups > 1:
            self.body += [
                f"    for (i = 4u; i < {4 * groups}u; i += 4u) {{",
                f"        rpod_mlp_axpy4{s}({span}u, &{xb}[i], {w}[i], {w}[i + 1u], {w}[i + 2u], {w}[i + 3u], {yb});",
                "    }",
            ]
        first_single = 4 * groups if groups else 1
        if first_single < n_in:
            self.body += [
                f"    for (i = {first_single}u; i < {n_in}u; ++i) {{",
                f"        rpod_mlp_axpy{s}({span}u, {xb}[i], {w}[i], {yb});",
                "    }",
            ]
        self.body.append(f"    ok &= rpod_mlp_all_finite{s}({n_out}u, {yb});")
        self.finite.add(op.out)

    def _act(self, op: Op) -> None:
        x = op.args[0]
        assert isinstance(x, Ref)
        src, dst = self.plan.buf[x.vid], self.plan.buf[op.out]
        n = self.plan.span[op.out]
        fn, s = op.attrs["fn"], self.p.sfx
        if x.vid in self.finite and fn in ("tanh", "sigmoid", "relu", "clip"):  # finite in, finite out
            self.finite.add(op.out)
        self.body.append(f"    /* {op.op_type} \"{_comment(op.node)}\" */")
        if fn == "leaky_relu":
            self.body.append(f"    rpod_mlp_leaky_relu_vec{s}({n}u, {self.p.expr(op.attrs['alpha'])}, {src}, {dst});")
        elif fn == "clip":
            lo, hi = self.p.expr(op.attrs["lo"]), self.p.expr(op.attrs["hi"])
            self.body.append(f"    rpod_mlp_clip_vec{s}({n}u, {lo}, {hi}, {src}, {dst});")
        else:
            self.body.append(f"    rpod_mlp_{fn}_vec{s}({n}u, {src}, {dst});")

    def _inline(self, op: Op) -> None:
        out = self.prog.values[op.out]
        n, dst = out.length, self.plan.buf[op.out]
        f = lambda a, kind=FLOAT: self._operand(a, kind, n)  # noqa: E731
        zero = self.p.lit(0.0)
        if op.kind == "neg":
            expr = f"-{f(op.args[0])}"
        elif op.kind == "binary":
            a, b = f(op.args[0]), f(op.args[1])
            fn = op.attrs["fn"]
            if fn in ("add", "sub", "mul", "div"):
                expr = f"{a} {dict(add='+', sub='-', mul='*', div='/')[fn]} {b}"
            else:  # NaN-propagating min/max: a NaN in either operand gives NaN
                cmp = "<" if fn == "min" else ">"
                expr = f"(({a} {cmp} {b}) | ({a} != {a})) ? {a} : {b}"
        elif op.kind == "compare":
            cmp = dict(lt="<", gt=">", le="<=", ge=">=")[op.attrs["fn"]]
            expr = f"(uint8_t)({f(op.args[0])} {cmp} {f(op.args[1])})"
        elif op.kind == "where":
            expr = f"({f(op.args[0], BOOL)} != 0u) ? {f(op.args[1])} : {f(op.args[2])}"
        elif op.kind == "not":
            expr = f"(uint8_t)({f(op.args[0], BOOL)} == 0u)"
        elif op.kind == "cast_bool":
            expr = f"(uint8_t)({f(op.args[0])} != {zero})"
        elif op.kind == "cast_float":
            expr = f"({f(op.args[0], BOOL)} != 0u) ? {self.p.lit(1.0)} : {zero}"
        else:  # pragma: no cover - onnx_graph only produces the kinds above
            raise CodegenError(f"internal: unknown op kind {op.kind}")
        self.body.append(f"    /* {op.op_type} \"{_comment(op.node)}\" */")
        self._elementwise(op, dst, n, expr)

    def _main_path(self) -> set[int]:
        """Ops on the data path from the input to the output (Where: its selected values, not
        its condition), so that e.g. the hemisphere-flip MatMul is not counted as an MLP layer."""
        producer = {op.out: op for op in self.prog.ops}
        path: set[int] = set()
        vid = self.prog.output
        while vid in producer:
            op = producer[vid]
            path.add(id(op))
            data = op.args[1:] if op.kind == "where" else op.args
            refs = [a for a in data if isinstance(a, Ref)]
            if not refs:
                break
            vid = max(refs, key=lambda r: r.vid).vid  # the most recently computed operand
        return path

    def emit(self) -> None:
        j = 0
        main = self._main_path()
        for k, op in enumerate(self.prog.ops):
            vals = self.prog.values
            info: dict[str, Any] = {
                "kind": op.kind, "onnx_op": op.op_type, "node": op.node,
                "in": [vals[a.vid].length if isinstance(a, Ref) else int(a.array.size) for a in op.args],
                "out": vals[op.out].length,
            }
            if "fn" in op.attrs:
                info["fn"] = op.attrs["fn"]
            if op.kind == "dense":
                j += 1
                self._dense(j, op)
                nxt = self.prog.ops[k + 1] if k + 1 < len(self.prog.ops) else None
                act = "linear"
                if nxt is not None and nxt.kind == "act" and isinstance(nxt.args[0], Ref) and nxt.args[0].vid == op.out \
                        and nxt.attrs["fn"] != "clip":
                    act = nxt.attrs["fn"]
                assert op.weight is not None
                self.layers.append({"index": j, "node": op.node, "onnx_op": op.op_type,
                                    "in": int(op.weight.shape[0]), "out": int(op.weight.shape[1]),
                                    "bias": op.bias is not None, "activation": act,
                                    "role": "mlp" if id(op) in main else "preprocessing"})
            elif op.kind == "act":
                self._act(op)
            else:
                self._inline(op)
            self.op_list.append(info)

    def declarations(self) -> list[str]:
        decls = []
        for b in self.plan.buffers:
            ctype = "uint8_t" if b.kind == BOOL else self.p.ctype
            decls.append(f"{ctype} {b.name}[{b.size}];")
        return decls

    def stack_bytes(self) -> int:
        width = 4 if self.p.name == "float" else 8
        return sum(b.size * (1 if b.kind == BOOL else width) for b in self.plan.buffers)


# ---------------------------------------------------------------------------------------------
# rendering


def _c_ident(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").upper()


def _index_macros(items: list[dict[str, str]], stem: str) -> list[tuple[str, int]]:
    """<PREFIX>_IN_R_X 0 ... when every name maps to a distinct identifier, else none."""
    idents = [_c_ident(it["name"]) for it in items]
    if any(not s or s[0].isdigit() for s in idents) or len(set(idents)) != len(idents):
        return []
    return [(f"{stem}_{s}", i) for i, s in enumerate(idents)]


def _render(prog: Program, io: IOInfo, prec: _Prec, prefix: str, onnx_sha: str) -> tuple[dict[str, bytes], dict[str, Any]]:
    em = _Emitter(prog, prec, prefix)
    em.emit()
    P = prefix.upper()
    version = _generator_version()
    out_vid = prog.output
    out_buf = em.plan.buf[out_vid]
    envelope_arrays = None
    if io.envelope is not None:
        envelope_arrays = {k: _format_rows([prec.lit(v) for v in io.envelope[k]], "    ", 4) for k in ("lo", "hi")}
    bench_box = {"lo": [], "hi": []}
    for i in range(prog.n_in):  # the bench draws its inputs from the envelope (or [-1, 1])
        lo = io.envelope["lo"][i] if io.envelope else -1.0
        hi = io.envelope["hi"][i] if io.envelope else 1.0
        if not (math.isfinite(lo) and math.isfinite(hi) and abs(lo) < 1e6 and abs(hi) < 1e6):
            lo, hi = -1.0, 1.0
        bench_box["lo"].append(prec.lit(lo))
        bench_box["hi"].append(prec.lit(hi))
    mlp = [layer for layer in em.layers if layer["role"] == "mlp"]
    network = " -> ".join(
        [str(prog.n_in)] + [f"{l['out']} {l['activation']}" if l["activation"] != "linear" else str(l["out"]) for l in mlp]
    )
    ctx = {
        "prefix": prefix, "P": P, "T": prec.ctype, "sfx": prec.sfx, "precision": prec.name,
        "generator": GENERATOR_NAME, "version": version, "sha256": onnx_sha,
        "n_in": prog.n_in, "n_out": prog.n_out,
        "inputs": [{"name": _comment(v["name"]), "unit": _comment(v["unit"])} for v in io.inputs],
        "outputs": [{"name": _comment(v["name"]), "unit": _comment(v["unit"])} for v in io.outputs],
        "limits": None if io.limits is None else [f"{v:g}" for v in io.limits],
        "envelope": None if io.envelope is None else {k: [f"{v:g}" for v in io.envelope[k]] for k in ("lo", "hi")},
        "envelope_arrays": envelope_arrays,
        "meta": [(f"{k}:".ljust(24), _comment(v)) for k, v in sorted(prog.metadata.items()) if k.startswith("rpod.")
                 and k not in ("rpod.inputs", "rpod.outputs", "rpod.output_limits", "rpod.envelope")],
        "status": _STATUS,
        "in_macros": _index_macros(io.inputs, f"{P}_IN"),
        "out_macros": _index_macros(io.outputs, f"{P}_OUT"),
        "network": network, "layers": em.layers,
        "onnx_input": _comment(prog.input_name), "onnx_output": _comment(prog.output_name),
        "arrays": em.arrays, "decls": em.declarations(), "body": em.body,
        "out_buf": out_buf, "zero": prec.lit(0.0), "stack_bytes": em.stack_bytes(),
        "bench_lo": _format_rows(bench_box["lo"], "    ", 4), "bench_hi": _format_rows(bench_box["hi"], "    ", 4),
    }
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(_TEMPLATES)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )
    files: dict[str, bytes] = {
        f"{prefix}.h": env.get_template("policy.h.j2").render(ctx).encode(),
        f"{prefix}.c": env.get_template("policy.c.j2").render(ctx).encode(),
        "bench_policy.h": env.get_template("bench_policy.h.j2").render(ctx).encode(),
        "Makefile": env.get_template("Makefile.j2").render(ctx).encode(),
    }
    for name in _RUNTIME_FILES + ("README.md",):
        src = _C_RUNTIME / name
        if not src.is_file():
            raise CodegenError(f"c_runtime file missing: {src} (broken installation?)")
        files[name] = src.read_bytes()

    manifest = {
        "generator": {"name": GENERATOR_NAME, "version": version},
        "onnx": {"sha256": onnx_sha, "opset": prog.opset, "producer": prog.producer,
                 "input": prog.input_name, "output": prog.output_name},
        "options": {"prefix": prefix, "precision": prec.name},
        "c_api": {
            "header": f"{prefix}.h", "step": f"int32_t {prefix}_step(const {prec.ctype} in[{P}_N_IN], {prec.ctype} out[{P}_N_OUT])",
            "n_in": prog.n_in, "n_out": prog.n_out,
            "status": {f"{P}_{name}": code for name, code, _ in _STATUS},
            "scratch_stack_bytes": em.stack_bytes(),
        },
        "io": {"inputs": io.inputs, "outputs": io.outputs},
        "output_limits": io.limits,
        "envelope": io.envelope,
        "layers": em.layers,
        "ops": em.op_list,
        "metadata": dict(sorted(prog.metadata.items())),
        "tanh": {"method": "expm1 Taylor series + doubling, branch-free", "max_abs_err":
                 1.0e-7 if prec.name == "float" else 3.0e-16},
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())},
    }
    files["manifest.json"] = (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    return files, manifest


# ---------------------------------------------------------------------------------------------
# atomic write


def _is_previous_output(d: Path) -> bool:
    if not any(d.iterdir()):
        return True
    try:
        m = json.loads((d / "manifest.json").read_text())
        return isinstance(m, dict) and m.get("generator", {}).get("name") == GENERATOR_NAME
    except (OSError, ValueError, AttributeError):
        return False


def _write_atomic(out: Path, files: dict[str, bytes]) -> None:
    if out.exists() and not out.is_dir():
        raise CodegenError(f"output path {out} exists and is not a directory")
    if out.is_dir() and not _is_previous_output(out):
        raise CodegenError(f"output directory {out} is not empty and holds no earlier {GENERATOR_NAME} output; "
                           "refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    old: Path | None = None
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rmdir(old)
            os.replace(out, old)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not out.exists():
            os.replace(old, out)  # put the previous output back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# public API


def _check_prefix(prefix: str) -> None:
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,39}", prefix) or "__" in prefix:
        raise CodegenError(f"invalid prefix {prefix!r}: use a C identifier of at most 40 characters "
                           "starting with a letter, without '__'")
    if prefix.lower().startswith(_RESERVED_PREFIXES):
        raise CodegenError(f"invalid prefix {prefix!r}: names starting with {', '.join(_RESERVED_PREFIXES)} "
                           "are used by the runtime files")


def generate(onnx_path: str | os.PathLike[str], out_dir: str | os.PathLike[str], prefix: str = "rpod_policy",
             precision: str = "float") -> dict[str, Any]:
    """Compile an ONNX MLP into a self-contained C99 directory; return the manifest.

    Raises CodegenError (with the op type and node for unsupported graphs, or
    "not an ONNX model: <path>: <reason>") and then leaves no output directory behind.
    """
    _check_prefix(prefix)
    if precision not in _PRECISIONS:
        raise CodegenError(f"invalid precision {precision!r}: use 'float' or 'double'")
    path = Path(onnx_path)
    model = load_model(path)
    onnx_sha = hashlib.sha256(path.read_bytes()).hexdigest()
    prog = build_program(model)
    io = read_io_info(prog)
    files, manifest = _render(prog, io, _PRECISIONS[precision], prefix, onnx_sha)
    from .provenance import model_provenance, narrowing  # issue 15: external-data hashes, double -> float

    manifest.update(provenance=model_provenance(path), narrowing=narrowing(model, precision))
    files["manifest.json"] = (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    _write_atomic(Path(out_dir), files)
    return manifest
