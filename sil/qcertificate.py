"""`rpod certify` on an int16 (fixed-point) C directory: a certificate of |C - N| over the envelope.

The integer controller is taken as data: the quantiser's integer model for the ONNX model (every weight,
bias, shift, code bound and the tanh table), accepted only if the C it generates is byte for byte the
C in the directory and if certify/fixed_error.run, the certifier's own integer evaluator, equals the
compiled C bit for bit on sampled and corner states. The bound itself is certify/fixed_error's (affine
forms of the real values and the integer's errors on sub-boxes, the exact integer rounding model), not
the generator's.

certificate.json (format rpod-certificate/1, precision int16): box, method, sub_boxes, and
  fixed_point   C_minus_N (certified per output over the box), its fraction of each limit, the bound on
                the whole box as one, on the single state at the worst sub-box's centre, the sampled
                maxima (C against N in float64) and certified/sampled, the hemisphere test's flip
                margin (the region is |w . x| > flip_margin), the accumulators' largest magnitude, the
                SIL's int16 tolerance and the manifest's bound (the same engine on the envelope as one box)
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rpod.certify import fixed_error as FE
from rpod.certify.cert_summary import CertifiedBox, CertifiedModel, CertifyRun
from rpod.certify.netread import CertifyError, Net, read_net
from rpod.common.fileio import write_text_atomic
from rpod.common.onnx_metadata import INT16_TOLERANCE_FRACTION
from rpod.common.records import Record

FORMAT = "rpod-certificate/1"
C_FILES = ("rpod_qmlp.h",)  # besides <prefix>.c and <prefix>.h


@dataclass(kw_only=True)
class Int16Method(Record):
    """How an int16 certificate's bound was computed (certify/fixed_error), from how many samples."""

    bound: str
    sub_boxes: str
    samples: int
    seed: int


@dataclass(kw_only=True)
class Int16Certificate(Record):
    """certificate.json of an int16 C directory (docs/schemas/certificate.schema.json, precision int16)."""

    format: str = FORMAT
    model: CertifiedModel
    box: CertifiedBox
    method: Int16Method
    sub_boxes: int
    fixed_point: dict[str, Any]  # _fixed_point_section, the states compared bit for bit, the accumulators
    properties: list[dict]  # none: VNN-LIB properties are checked on float C only
    run: CertifyRun


def integer_model(onnx_path: Path, cdir: Path, man: dict) -> FE.IntModel:
    """The quantiser's integer model for onnx_path, if the C it generates is the directory's."""
    from rpod.export.codegen import passes
    from rpod.export.codegen import quantize as Q
    from rpod.export.codegen.generate import generate
    from rpod.export.codegen.parse import build_program, load_model

    prefix = man.get("options", {}).get("prefix", "rpod_policy")
    env = man.get("envelope")
    if env is None:
        raise CertifyError(f"{cdir}: the int16 manifest has no envelope")
    with tempfile.TemporaryDirectory(prefix="rpod-qcert-") as tmp:
        generate(onnx_path, Path(tmp) / "c", prefix=prefix, precision="int16")
        for name in (f"{prefix}.c", f"{prefix}.h", *C_FILES):
            if (Path(tmp) / "c" / name).read_bytes() != (cdir / name).read_bytes():
                raise CertifyError(f"{cdir}/{name} is not what `rpod codegen --precision int16` generates for "
                                   f"{onnx_path.name}: only unmodified generated C is certified")
    net = Q.lower(passes.optimise(build_program(load_model(onnx_path))))
    lo32, hi32 = (np.array(env[k], dtype=np.float32).astype(np.float64) for k in ("lo", "hi"))
    q, _ = Q.choose(net, lo32, hi32, read_net(onnx_path))
    return FE.IntModel.from_data(Q.integer_model_data(q))


def check_against_c(model: FE.IntModel, cdir: Path, x: np.ndarray) -> int:
    """The certifier's integer evaluator against the compiled C, bit for bit; returns the states compared."""
    from rpod.sil.controllers import CController

    out, status = CController(cdir).run(x)
    mine = FE.run(model, x).astype(np.float32)
    if not np.array_equal(out.view(np.uint32), mine.view(np.uint32)):
        bad = int(np.flatnonzero(np.any(out.view(np.uint32) != mine.view(np.uint32), axis=1))[0])
        raise CertifyError(f"{cdir}: the C differs from the integer model at state {x[bad].tolist()}")
    return int(len(x))


def _states(lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform binary32 states of the box and its corners (the binary32 numbers nearest inside)."""
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32 < lo, np.nextafter(lo32, np.float32(np.inf)), lo32)
    hi32 = np.where(hi32 > hi, np.nextafter(hi32, np.float32(-np.inf)), hi32)
    x = (lo + (hi - lo) * rng.random((n, lo.size))).astype(np.float32)
    corners = np.where(rng.random((max(n // 8, 1), lo.size)) < 0.5, lo32, hi32)
    return np.clip(np.concatenate([x, corners]), lo32, hi32)


def certify_int16(onnx_path: Path, cdir: Path, net: Net, man: dict, lo: np.ndarray, hi: np.ndarray,
                  box_source: str, max_leaves: int = 64, samples: int = 20000, seed: int = 0,
                  log: Callable[[str], None] | None = None) -> dict:
    """Certify the int16 C in cdir over [lo, hi]; write certificate.json into it (listed in its manifest)."""
    t0 = time.perf_counter()
    say = log or (lambda s: None)
    say("int16: the integer model (checked against the directory's C, byte for byte and bit for bit)")
    model = integer_model(onnx_path, cdir, man)
    rng = np.random.default_rng(seed)
    X = _states(lo, hi, samples, rng)
    compared = check_against_c(model, cdir, X)
    acc = FE.check_accumulators(model)
    limits = net.limits if net.limits is not None else np.ones(net.n_out)
    say(f"int16: bounding |C - N| on sub-boxes of the box (at most {max_leaves})")
    res = FE.bound_over_box(net, model, lo, hi, limits, max_leaves=max_leaves, log=say)
    margin = FE.flip_margin(model, _flip_weights(net), lo, hi)
    fp = _fixed_point_section(net, model, res, X, limits, margin, man)
    fp.update({"bit_identical_states": compared, "accumulator_max": acc})
    cert = Int16Certificate(
        model=CertifiedModel(onnx=onnx_path.name, onnx_sha256=hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
                             inputs=net.input_names, outputs=net.output_names, output_limits=limits.tolist(),
                             c_prefix=man.get("options", {}).get("prefix"), precision="int16"),
        box=CertifiedBox(lo=lo.tolist(), hi=hi.tolist(), source=box_source),
        method=Int16Method(bound=FE.__doc__.split("\n\n")[1].replace("\n", " "),
                           sub_boxes="split where bound / limit is largest; layer bounds IBP + CROWN per sub-box",
                           samples=int(len(X)), seed=seed),
        sub_boxes=res["sub_boxes"],
        fixed_point=fp,
        properties=[],
        run=CertifyRun(wall_s=round(time.perf_counter() - t0, 2), backend="serial", workers=1),
    ).to_json()
    text = json.dumps(cert, indent=2, sort_keys=True, allow_nan=False) + "\n"
    write_text_atomic(cdir / "certificate.json", text)
    _update_manifest(cdir, cert, text)
    return cert


def _flip_weights(net: Net) -> np.ndarray:
    cmp = [op for op in net.ops if op.kind == "compare"]
    if not cmp:
        return np.zeros(net.n_in)
    src = next(op for op in net.ops if op.out == cmp[0].args[0][1])
    if src.kind != "dense" or src.dense_weight().shape[1] != 1:
        raise CertifyError("int16 certification: the hemisphere test must be a dot product of the input")
    return src.dense_weight()[:, 0]


def _fixed_point_section(net: Net, model: FE.IntModel, res: dict, X: np.ndarray, limits: np.ndarray,
                         margin: float, man: dict) -> dict:
    """The bound, its sampled counterpart (outside the flip margin) and the comparisons."""
    from rpod.certify.netread import evaluate

    bound = res["bound"]
    keep = np.abs(X.astype(np.float64) @ _flip_weights(net)) > margin if margin > 0 else np.ones(len(X), bool)
    Xk = X[keep]
    sampled = np.abs(FE.run(model, Xk) - evaluate(net, Xk.astype(np.float64))).max(0)
    if np.any(sampled > bound):
        raise RuntimeError(f"internal: a sampled |C - N| {sampled.tolist()} exceeds the certified bound "
                           f"{bound.tolist()}")
    tol = INT16_TOLERANCE_FRACTION * limits
    stated = man.get("fixed_point", {}).get("certified_bound")
    return {"C_minus_N": bound.tolist(), "C_minus_N_over_limit": (bound / limits).tolist(),
            "whole_box_as_one": res["whole_box"].tolist(), "at_a_point": res["at_a_point"].tolist(),
            "point": res["point"].tolist(), "sampled_max_C_minus_N": sampled.tolist(),
            "sampled_points": int(len(Xk)),
            "C_minus_N_certified_over_sampled": (bound / np.maximum(sampled, 1e-300)).tolist(),
            "flip_margin": margin, "certified_region": "every binary32 state of the box with |w . x| > flip_margin",
            "sil_tolerance": tol.tolist(), "within_sil_tolerance": bool(np.all(bound <= tol)),
            "manifest_bound": stated, "statement": _statement(bound, res["at_a_point"], sampled, tol)}


def _statement(bound: np.ndarray, point: np.ndarray, sampled: np.ndarray, tol: np.ndarray) -> str:
    """One paragraph: is the SIL's int16 tolerance certified over the box, and how tight is the bound."""
    if np.all(bound <= tol):
        return (f"The SIL's int16 tolerance is certified over the whole box: the certified |C - N| is at most "
                f"{float((bound / tol).max()):.3g} of it.")
    return (f"The SIL's int16 tolerance is not certified over the whole box: the certified |C - N| reaches "
            f"{float((bound / tol).max()):.3g} x it, {float((bound / np.maximum(sampled, 1e-300)).max()):.3g} x "
            f"the sampled maximum, while on the single state at the worst sub-box's centre it is "
            f"{float((point / tol).max()):.3g} x the tolerance: over a sub-box each hidden tanh's slope ranges over "
            f"its pre-activation's interval, and an error carried through it is bounded for every slope in that "
            f"range (the spread as a Euclidean ball), which shrinks only as every input's width does. The "
            f"tolerance itself rests on the SIL's samples.")


def _update_manifest(cdir: Path, cert: dict, text: str) -> None:
    """List certificate.json (and its summary) in the directory's manifest.json."""
    mpath = cdir / "manifest.json"
    man = json.loads(mpath.read_text())
    man.setdefault("files", {})["certificate.json"] = hashlib.sha256(text.encode()).hexdigest()
    fp = cert["fixed_point"]
    man["certificate"] = {"file": "certificate.json", "format": FORMAT, "precision": "int16",
                          "sub_boxes": cert["sub_boxes"], "C_minus_N_over_limit_max": max(fp["C_minus_N_over_limit"]),
                          "within_sil_tolerance": fp["within_sil_tolerance"], "properties": {}}
    write_text_atomic(mpath, json.dumps(man, indent=2, sort_keys=True, allow_nan=False) + "\n")


def summary_lines(cert: dict) -> list[str]:
    """Human-readable summary of an int16 certificate (CLI)."""
    fp = cert["fixed_point"]
    lines = [f"int16 certificate over {cert['box']['source']}: {cert['sub_boxes']} sub-boxes, "
             f"{cert['run']['wall_s']:.1f} s; the integer model equals the C on {fp['bit_identical_states']:,} states",
             "| output | certified |C-N| | % of limit | sampled |C-N| | at a point | SIL tolerance |",
             "|---|---|---|---|---|---|"]
    for j, name in enumerate(cert["model"]["outputs"]):
        lines.append(f"| {name} | {fp['C_minus_N'][j]:.3g} | {100 * fp['C_minus_N_over_limit'][j]:.3g} | "
                     f"{fp['sampled_max_C_minus_N'][j]:.3g} | {fp['at_a_point'][j]:.3g} | {fp['sil_tolerance'][j]:.3g} "
                     "|")
    lines.append(f"within the SIL's int16 tolerance everywhere: {fp['within_sil_tolerance']}; region: "
                 f"{fp['certified_region']} ({fp['flip_margin']:.3g})")
    lines.append(fp["statement"])
    return lines
