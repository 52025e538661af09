"""ONNX -> dependency-free C99 controller (`rpod codegen`).

The stages, one module each:

    onnx_graph  parse: load and check the ONNX file, fold constants, one handler per ONNX op -> ir.Program
    passes      dead-code elimination, bias fusion; finiteness, layer grouping, buffer plan (passes.Analysis)
    c_emit      print the step function's arrays and statements (opkinds.KINDS: how each op kind is C)
    metadata    the rpod.* metadata contract: names, units, limits, envelope, provenance
    kernels     rpod_mlp.h, the kernels, both precisions rendered from one template

generate() runs them, renders the jinja2 templates and writes the output directory atomically:
everything is produced in memory first, written into a temporary directory next to the
target and renamed into place, so a failure never leaves a half-written directory. An existing
directory is replaced only when it holds nothing but an earlier output of ours, unchanged
(check_output_dir); anything else there is refused, naming the files.

Output: <prefix>.h, <prefix>.c, rpod_mlp.h (kernels), bench_main.c + bench_policy.h
(native latency bench), Makefile, README.md (integrator notes for that directory: API, flags,
CMake and Makefile recipes, the MISRA deviations), misra_deviations.json (the same deviations, read by
`make verify-c`), manifest.json; with --rta also rpod_rta.h, rpod_rta.c and rpod_rta_config.h (emit_rta),
whose Makefile and README sections come from the same templates.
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

from rpod import __version__
from rpod.common import onnx_metadata as metadata
from rpod.common.onnx_metadata import IOInfo, MetadataError
from rpod.common.paths import c_runtime_files
from rpod.export import provenance
from rpod.export.codegen import deviations, kernels, passes
from rpod.export.codegen import emit_int16 as qcodegen
from rpod.export.codegen.emit import PRECISIONS, Emitter, Prec, comment, format_rows
from rpod.export.codegen.ir import CodegenError, Program, Ref
from rpod.export.codegen.opkinds import KINDS
from rpod.export.codegen.parse import build_program, double_tensors, load_model

__all__ = ["CodegenError", "GENERATOR_NAME", "check_output_dir", "generate"]


@dataclass(frozen=True)
class RtaOptions:
    """`rpod codegen --rta SCENARIO.toml [--rta-precision P]`."""

    scenario: str | os.PathLike[str]
    precision: str = "float"

GENERATOR_NAME = "rpod codegen"
_TEMPLATES = Path(__file__).resolve().parent / "templates"
_RUNTIME_FILES = ("bench_main.c",)  # copied verbatim; rpod_mlp.h (kernels.py) and README.md are rendered
# the runtime files' own names and macros: rpod_mlp.h / rpod_qmlp.h (RPOD_MLP_*, RPOD_QMLP_*), rpod_rta.{h,c} and
# rpod_rta_config.h (RPOD_RTA_*), bench_main.c and
# bench_policy.h (BENCH_*); a prefix starting with one of these could define the same macro or file twice
_RESERVED_PREFIXES = ("rpod_mlp", "rpod_qmlp", "rpod_rta", "bench")
_STATUS = (
    ("OK", 0, "Valid action, input inside the validated envelope (or no envelope known)."),
    ("WARN_ENVELOPE", 1, "Valid action, but the input lies outside the validated envelope."),
    ("ERR_NONFINITE_INPUT", -1, "An input is NaN or +-Inf; every output is set to 0."),
    ("ERR_NONFINITE_OUTPUT", -2, "A value entering or leaving a dense layer, or an output, is not finite "
                             "(overflow); every output is set to 0."),
    ("ERR_NULL", -3, "in or out is NULL; out (if not NULL) is set to 0."),
)


def _op_list(prog: Program) -> list[dict[str, Any]]:
    """The ops as the manifest lists them (kind and fn from the op's row in opkinds.KINDS)."""
    ops = []
    for op in prog.ops:
        row = KINDS[op.kind]
        info: dict[str, Any] = {
            "kind": row.family, "onnx_op": op.op_type, "node": op.node,
            "in": [prog.values[a.vid].length if isinstance(a, Ref) else int(a.array.size) for a in op.args],
            "out": prog.values[op.out].length,
        }
        if row.fn is not None:
            info["fn"] = row.fn
        ops.append(info)
    return ops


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


def _bench_box(prog: Program, io: IOInfo, prec: Prec) -> dict[str, list[str]]:
    """The box the bench draws its inputs from as C literals: the envelope, or [-1, 1] where it is
    missing, infinite or huge."""
    bench_box: dict[str, list[str]] = {"lo": [], "hi": []}
    for i in range(prog.n_in):  # the bench draws its inputs from the envelope (or [-1, 1])
        lo = io.envelope["lo"][i] if io.envelope else -1.0
        hi = io.envelope["hi"][i] if io.envelope else 1.0
        if not (math.isfinite(lo) and math.isfinite(hi) and abs(lo) < 1e6 and abs(hi) < 1e6):
            lo, hi = -1.0, 1.0
        bench_box["lo"].append(prec.lit(lo))
        bench_box["hi"].append(prec.lit(hi))
    return bench_box


def _template_context(prog: Program, io: IOInfo, prec: Prec, prefix: str, onnx_sha: str, prov: dict[str, Any],
                      narrowed: dict[str, Any] | None, fixed: bool, em: Emitter,
                      layers: list[dict[str, Any]], out_buf: Any) -> dict[str, Any]:
    """The templates' context: names, units, provenance, status codes, the emitted arrays and body."""
    P = prefix.upper()
    envelope_arrays = None
    if io.envelope is not None:
        envelope_arrays = {k: format_rows([prec.lit(v) for v in io.envelope[k]], "    ", 4) for k in ("lo", "hi")}
    bench_box = _bench_box(prog, io, prec)
    mlp = [layer for layer in layers if layer["role"] == "mlp"]
    network = " -> ".join(
        [str(prog.n_in)]
        + [f"{l['out']} {l['activation']}" if l["activation"] != "linear" else str(l["out"]) for l in mlp]
    )
    return {
        "prefix": prefix, "P": P, "T": prec.ctype, "sfx": prec.sfx, "precision": "int16" if fixed else prec.name,
        "generator": GENERATOR_NAME, "version": __version__, "sha256": onnx_sha,
        "external_data": [{"location": comment(e["location"]), "sha256": e["sha256"]} for e in prov["external_data"]],
        "n_in": prog.n_in, "n_out": prog.n_out,
        "inputs": [{"name": comment(v["name"]), "unit": comment(v["unit"])} for v in io.inputs],
        "outputs": [{"name": comment(v["name"]), "unit": comment(v["unit"])} for v in io.outputs],
        "limits": None if io.limits is None else [f"{v:g}" for v in io.limits],
        "envelope": None if io.envelope is None else {k: [f"{v:g}" for v in io.envelope[k]] for k in ("lo", "hi")},
        "envelope_arrays": envelope_arrays,
        "meta": [(f"{k}:".ljust(24), comment(v)) for k, v in metadata.provenance(prog.metadata)],
        "status": _STATUS,
        "in_macros": _index_macros(io.inputs, f"{P}_IN"),
        "out_macros": _index_macros(io.outputs, f"{P}_OUT"),
        "network": network, "layers": layers,
        "onnx_input": comment(prog.input_name), "onnx_output": comment(prog.output_name),
        "arrays": em.arrays, "decls": em.declarations(), "body": em.body,
        "out_buf": out_buf, "zero": prec.lit(0.0), "stack_bytes": em.stack_bytes(),
        "bench_lo": format_rows(bench_box["lo"], "    ", 4), "bench_hi": format_rows(bench_box["hi"], "    ", 4),
        "narrowed": narrowed, "tanh_max_err": f"{kernels.TANH[prec.name].max_err:.1e}",
        "tanh_method": kernels.TANH_METHOD[prec.name],
        "kernels_header": "rpod_qmlp.h" if fixed else "rpod_mlp.h",
    }


def _template_env() -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(_TEMPLATES)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )


def _manifest(prog: Program, io: IOInfo, prec: Prec, prefix: str, onnx_sha: str, prov: dict[str, Any],
              narrowed: dict[str, Any] | None, fixed: bool, em: Emitter, layers: list[dict[str, Any]],
              files: dict[str, bytes], fixed_point: dict[str, Any] | None,
              rta_table: dict[str, Any] | None = None) -> dict[str, Any]:
    """manifest.json's content: generator, model, options, C API, I/O, layers, ops, provenance, the RTA's
    table (with --rta) and the sha256 of every other file."""
    P = prefix.upper()
    precision = "int16" if fixed else prec.name
    manifest: dict[str, Any] = {
        "generator": {"name": GENERATOR_NAME, "version": __version__},
        "onnx": {"sha256": onnx_sha, "opset": prog.opset, "producer": prog.producer,
                 "input": prog.input_name, "output": prog.output_name},
        "options": {"prefix": prefix, "precision": precision},
        "narrowed": narrowed,
        "c_api": {
            "header": f"{prefix}.h",
            "step": f"int32_t {prefix}_step(const {prec.ctype} in[{P}_N_IN], {prec.ctype} out[{P}_N_OUT])",
            "n_in": prog.n_in, "n_out": prog.n_out,
            "status": {f"{P}_{name}": code for name, code, _ in _STATUS},
            "scratch_stack_bytes": em.stack_bytes(),
        },
        "io": {"inputs": io.inputs, "outputs": io.outputs},
        "output_limits": io.limits,
        "envelope": io.envelope,
        "layers": layers,
        "ops": _op_list(prog),
        "metadata": dict(sorted(prog.metadata.items())),
        "provenance": prov,
        "tanh": {"method": kernels.TANH_METHOD[prec.name],
                 "max_abs_err": kernels.TANH[prec.name].max_err},
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())},
    }
    if fixed_point is not None:
        manifest["fixed_point"] = fixed_point
        manifest["tanh"] = fixed_point["tanh"]
        manifest["c_api"]["scratch_stack_bytes"] = fixed_point["scratch_stack_bytes"]
    if rta_table is not None:
        manifest["rta"] = rta_table
    return manifest


def _render(prog: Program, io: IOInfo, prec: Prec, prefix: str, prov: dict[str, Any],
            narrowed: dict[str, Any] | None, fixed: bool = False, rta: RtaOptions | None = None,
            source: Path | None = None) -> tuple[dict[str, bytes], dict[str, Any]]:
    """All output files in memory and the manifest. `prov` is provenance.model_provenance() of the model
    (its sha256 and that of every external-data file), `narrowed` the double -> float record or None,
    `fixed` the int16 fixed-point step (export/qcodegen.py) instead of the float one (with `source`, the ONNX
    file: its bound is the certifier's, on the model as certify/netread reads it), `rta` the run-time
    assurance layer's scenario and precision (export/codegen/emit_rta.py) or None."""
    onnx_sha = prov["model"]["sha256"]
    analysis = passes.analyse(prog, prec.pad)
    em = Emitter(prog, analysis, prec)
    em.emit()
    layers = analysis.layers
    out_buf = analysis.plan.buf[prog.output]
    ctx = _template_context(prog, io, prec, prefix, onnx_sha, prov, narrowed, fixed, em, layers, out_buf)
    used = em.kernels() | ({"in_box"} if ctx["envelope_arrays"] else set())
    devs = deviations.deviations(prefix, used, "int16" if fixed else prec.name)
    ctx["deviations"] = deviations.readme_rows(devs)
    ctx["deviations_file"] = deviations.FILE_NAME
    ctx["cortex_m_fpu"] = "dense_fma" in used
    ctx["tanh_used"] = bool(used & {"tanh_vec", "sigmoid_vec"})
    env = _template_env()
    rta_part = None
    if rta is not None:  # a participant like the others: files, Makefile/README sections, deviations, manifest
        from rpod.export.codegen import emit_rta  # lazily: the backup's gains need scipy

        rta_part = emit_rta.render(rta.scenario, prefix, prec.ctype, GENERATOR_NAME, env, rta.precision)
        devs = devs + rta_part.deviations
        ctx["deviations"] = deviations.readme_rows(devs)
    ctx["rta"] = None if rta_part is None else rta_part.context
    files: dict[str, bytes] = {
        f"{prefix}.h": env.get_template("policy.h.j2").render(ctx).encode(),
        f"{prefix}.c": env.get_template("policy.c.j2").render(ctx).encode(),
        "bench_policy.h": env.get_template("bench_policy.h.j2").render(ctx).encode(),
        "Makefile": env.get_template("Makefile.j2").render(ctx).encode(),
        "README.md": env.get_template("README.md.j2").render(ctx).encode(),
    }
    fixed_point = None
    if fixed:  # --precision int16: the integer step function and kernels (export/qcodegen.py)
        if source is None:
            raise CodegenError("--precision int16 needs the ONNX file (its certified bound is read from it)")
        qfiles, fixed_point = qcodegen.render(prog, io, env, ctx, source)
        files.update(qfiles)
    else:
        files["rpod_mlp.h"] = kernels.render(used, prec.name).encode()
    files[deviations.FILE_NAME] = deviations.to_json(devs).encode()
    files.update(c_runtime_files(_RUNTIME_FILES))
    if rta_part is not None:
        files.update(rta_part.files)
    manifest = _manifest(prog, io, prec, prefix, onnx_sha, prov, narrowed, fixed, em, layers, files, fixed_point,
                         None if rta_part is None else rta_part.table)
    files["manifest.json"] = (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    return files, manifest


# ---------------------------------------------------------------------------------------------
# atomic write


def _listed_files(d: Path) -> tuple[dict[str, str], str] | None:
    """The files (name -> sha256) the manifest.json in d lists and its prefix, if d holds an earlier output
    of ours."""
    try:
        m = json.loads((d / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or not isinstance(m.get("generator"), dict) or \
            m["generator"].get("name") != GENERATOR_NAME or not isinstance(m.get("files"), dict):
        return None
    prefix = m.get("options", {}).get("prefix") if isinstance(m.get("options"), dict) else None
    return {str(k): str(v) for k, v in m["files"].items()}, str(prefix)


def _sha256_of(p: Path) -> str | None:
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_symlink() else None
    except OSError:
        return None


def _names(items: list[str], limit: int = 8) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")


def check_output_dir(out: Path) -> None:
    """Refuse an output path that generate() would not replace safely.

    A missing or empty directory is fine. An existing directory is replaced only when it is an earlier
    output of this generator holding nothing but manifest.json and the files that manifest lists, each
    unchanged (same sha256): anything a user added (a main.cpp, build products) or edited would be lost."""
    if not out.exists():
        return
    if not out.is_dir():
        raise CodegenError(f"output path {out} exists and is not a directory")
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir())
    if not entries:
        return
    found = _listed_files(out)
    if found is None:
        raise CodegenError(f"output directory {out} is not empty and holds no earlier {GENERATOR_NAME} output "
                           "(no manifest.json of ours); refusing to replace it")
    listed, old_prefix = found
    unlisted = [e for e in entries if e.rstrip("/") not in listed and e != "manifest.json"]
    modified = [name for name, sha in sorted(listed.items()) if (out / name).exists() and _sha256_of(out / name) != sha]
    if not unlisted and not modified:
        return
    what = []
    if unlisted:
        what.append(f"files {GENERATOR_NAME} did not write: {_names(unlisted)}")
    if modified:
        what.append(f"generated files changed since: {_names(modified)}")
    products = {f"{old_prefix}.o", f"lib{old_prefix}.a", "bench"}  # what its Makefile builds
    hint = f"; `make -C {out} clean` removes the Makefile's build products" if set(unlisted) & products else ""
    raise CodegenError(f"output directory {out} holds {'; '.join(what)}; refusing to replace it "
                       f"(move them elsewhere or choose another --out{hint})")


def _write_atomic(out: Path, files: dict[str, bytes]) -> None:
    check_output_dir(out)  # again: the directory may have changed while we rendered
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
                           "are used by the runtime files (their file names and macros, e.g. BENCH_N_IN of the "
                           "native bench)")


def _narrowing(model: Any, precision: str) -> dict[str, Any] | None:
    """What float C narrows of a double-precision model (manifest "narrowed"), or None."""
    if precision != "float":
        return None
    d = double_tensors(model)
    if not d.names:
        return None
    return {"from": "double", "to": "float", "tensors": len(d.names), "names": list(d.names),
            "constant_values": d.constant_values, "inexact_values": d.inexact_values}


def generate(onnx_path: str | os.PathLike[str], out_dir: str | os.PathLike[str], prefix: str = "rpod_policy",
             precision: str = "float", rta_scenario: str | os.PathLike[str] | None = None,
             rta_precision: str = "float") -> dict[str, Any]:
    """Compile an ONNX MLP into a self-contained C99 directory; return the manifest.

    A double-precision model generated as float is narrowed to binary32: the manifest's "narrowed"
    entry (None otherwise) says which tensors and how many constants round, and the header says so.
    With rta_scenario (a scenario TOML with [constraints] and [rta]), the run-time assurance layer is added
    (export/codegen/emit_rta.py: the hand-written rpod_rta.{h,c} and the generated rpod_rta_config.h),
    computing in rta_precision (float: binary32, double: binary64).

    Raises CodegenError (with the op type and node for unsupported graphs, or
    "not an ONNX model: <path>: <reason>") and then leaves no output directory behind.
    """
    _check_prefix(prefix)
    if precision not in PRECISIONS and precision != "int16":
        raise CodegenError(f"invalid precision {precision!r}: use 'float', 'double' or 'int16'")
    if rta_precision not in ("float", "double"):
        raise CodegenError(f"invalid RTA precision {rta_precision!r}: use 'float' or 'double'")
    check_output_dir(Path(out_dir))  # before any work
    path = Path(onnx_path)
    model = load_model(path)
    prog = passes.optimise(build_program(model))
    try:
        io = metadata.read_io_info(prog.metadata, prog.n_in, prog.n_out)
    except MetadataError as exc:
        raise CodegenError(str(exc)) from None
    prov = provenance.model_provenance(path)
    rta = None if rta_scenario is None else RtaOptions(rta_scenario, rta_precision)
    files, manifest = _render(prog, io, PRECISIONS.get(precision, PRECISIONS["float"]), prefix, prov,
                              _narrowing(model, precision), fixed=precision == "int16", rta=rta, source=path)
    _write_atomic(Path(out_dir), files)
    return manifest
