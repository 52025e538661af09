"""The int16 (fixed-point) output of `rpod codegen --precision int16`: C text and manifest entries.

export/quantize.py decides every integer (scales, codes, bounds); this module only prints them into
templates/policy_q.c.j2 (the step function), policy_q.h.j2 (the API, the same as the float
controller's) and rpod_qmlp.h.j2 (the integer kernels), and collects the manifest's fixed_point table.
codegen.generate() calls render() and writes the files like every other output.
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path
from typing import Any

import jinja2
import numpy as np

from rpod.certify.netread import CertifyError, read_net
from rpod.common.onnx_metadata import IOInfo
from rpod.export.codegen import quantize as Q
from rpod.export.codegen.emit import comment, format_rows
from rpod.export.codegen.ir import CodegenError, Program

CERT_METHOD = ("certify/fixed_error over the envelope as one box (the engine of `rpod certify`, which also splits "
               "it into sub-boxes): affine forms of the network's values and of the integers' errors (weight, bias, "
               "input and requantisation roundings, the exhaustively measured integer tanh error), each tanh's "
               "slope spread as a Euclidean ball through the later layers; float64 widened outward")


ACT_ERROR_MODELS = {  # certify/fixed_error's general rules (general_case_bound), per activation
    "tanh": "real value by its chord over the pre-activation's interval; error by the mean value theorem (slope "
            "spread as a Euclidean ball) + the table's exhaustively measured error over the reachable codes",
    "sigmoid": "the tanh rule on v / 2 (halving exact in the weights), then (1 + t) / 2 exact on codes "
               "(2^fh + tanh code in Q(fh + 1))",
    "relu": "real value by its chord; error by the mean value theorem (slope in [0, 1]); the clamp at 0 exact",
    "leaky_relu": "real value by its chord; error by the mean value theorem (slope in [alpha, 1]) + where the "
                  "integer can be negative |alpha' - alpha| |v| + half a code (alpha' = a / 2^s)",
    "linear": "the output layer only: the dense rule (weight and bias roundings, half an output code)",
    "clip": "on codes, rounded inward: the gap to the real bound where the clip can act",
}


def _block_comment(text: str, indent: str = "") -> list[str]:
    """text as a C block comment wrapped at 100 columns."""
    rows = textwrap.wrap(text, 100 - len(indent) - 3)
    if len(rows) == 1:
        return [f"{indent}/* {rows[0]} */"]
    return [f"{indent}/* {rows[0]}"] + [f"{indent} * {r}" for r in rows[1:-1]] + [f"{indent} * {rows[-1]} */"]


def _array(ctype: str, name: str, values: list[str], note: str, per_line: int = 8) -> str:
    lines = _block_comment(note) + [f"static const {ctype} {name}[{len(values)}] = {{"]
    lines += format_rows(values, "    ", per_line)
    lines.append("};")
    return "\n".join(lines)


def _i64(v: int) -> str:
    return f"INT64_C({int(v)})"


def _wide(ql: Q.QLayer) -> list[str]:
    """Weights in kernel order (rpod_q_block): block of 4 outputs, input pair, two outputs per element ->
    {w(2p, o), w(2p + 1, o), w(2p, o + 1), w(2p + 1, o + 1)} for o = 4k and 4k + 2."""
    out = []
    w = ql.wq
    for blk in range(ql.n_out_pad // Q.BLOCK):
        for p in range(ql.n_in_pad // 2):
            for o in range(blk * Q.BLOCK, (blk + 1) * Q.BLOCK, 2):
                out.append(f"{{{{{int(w[2 * p, o])}, {int(w[2 * p + 1, o])}, "
                           f"{int(w[2 * p, o + 1])}, {int(w[2 * p + 1, o + 1])}}}}}")
    return out


def _wide32(ql: Q.QLayer) -> list[str]:
    """The same weights widened to int32 for cores without SMLAD (rpod_q_weight_t): block of 4 outputs,
    input, the block's four outputs side by side -> w(i, o) for o = 4k .. 4k + 3."""
    w = ql.wq
    return [str(int(w[i, o])) for blk in range(ql.n_out_pad // Q.BLOCK) for i in range(ql.n_in_pad)
            for o in range(blk * Q.BLOCK, (blk + 1) * Q.BLOCK)]


def _weight_bytes_int32(q: Q.QNet) -> int:
    """The weight and bias bytes of the build without SMLAD: the padded weights as int32 (_wide32)."""
    return int(sum(4 * ql.n_in_pad * ql.n_out_pad + 4 * ql.bq.size for ql in q.layers))


def _weight_arrays(j: int, node: str, ql: Q.QLayer) -> str:
    """Dense layer j's weights in both layouts, the one the kernels read chosen by the preprocessor."""
    what = (f"Dense {j} weights, node \"{node}\": int16 codes w * 2^fw[o] (per output channel fw in "
            f"{int(ql.fw.min())} .. {int(ql.fw.max())}), {ql.n_in} inputs (+{ql.n_in_pad - ql.n_in} zero) x "
            f"{ql.n_out} outputs (+{ql.n_out_pad - ql.n_out} zero)")
    dsp = _array("rpod_q_wide_t", f"k_l{j}_w", _wide(ql),
                 f"{what}, in groups of {2 * Q.BLOCK} outputs x input pairs", 3)
    wide = _array("int32_t", f"k_l{j}_w", _wide32(ql),
                  f"{what}, widened to int32 (no SMLAD: one LDM brings four, no sign extension), blocks of "
                  f"{Q.BLOCK} outputs, input by input", 12)
    return f"#if RPOD_QMLP_DSP\n{dsp}\n#else\n{wide}\n#endif"


def _tanh_tables(out_shift: int) -> tuple[list[int], list[int], int]:
    """The kernel's tanh tables for one output format Q(15 - out_shift): base[i] = (table[i] << seg_bits)
    + 2^(seg_bits + out_shift - 1) (the rounding constant) and slope[i] = table[i + 1] - table[i],
    i < TANH_SEGMENTS, and the clamp of |z| (bits): the C clamps |z| to 2^bits - 1 (= TANH_SAT - 1), which
    equals the integer model's tanh_q (+-1 from TANH_SAT on) only if the table is 1.0 from its entry
    TANH_SEGMENTS - 1 on: checked here."""
    t = [int(v) for v in Q.TANH_TABLE]
    one = 1 << Q.TANH_TABLE_FRAC
    bits = Q.TANH_SAT.bit_length() - 1
    if (1 << bits) != Q.TANH_SAT or t[-2] != one or t[-1] != one:
        raise CodegenError(f"the int16 tanh clamp needs a power-of-two saturation with table[{len(t) - 2}] = "
                           f"table[{len(t) - 1}] = {one}; got {Q.TANH_SAT}, {t[-2]}, {t[-1]}")
    base = [(v << Q.TANH_SEG_BITS) + (1 << (Q.TANH_SEG_BITS + out_shift - 1)) for v in t[:-1]]
    slope = [t[i + 1] - t[i] for i in range(len(t) - 1)]
    return base, slope, bits


def input_hi_word(q: Q.QNet) -> bool:
    """True when every input shift S is at least 32: the C then takes the affine map's high word
    (rpod_q_affine) instead of shifting 64 bits by a variable count."""
    return bool(np.all(q.inp.S >= 32))


def _front_arrays(net: Q.RealNet, q: Q.QNet, tanh_base: list[int],
                  tanh_slope: list[int]) -> tuple[list[str], dict[str, Any] | None]:
    """The C arrays before the first layer (envelope, input formats, hemisphere flip, normalisation,
    first-layer clamp) and the tanh table, and the flip's template context (None without a flip)."""
    qi = q.inp
    hi_word = input_hi_word(q)
    if q.env_lo_bits is None or q.env_hi_bits is None:
        raise CodegenError("int16 code needs the model's validated envelope (rpod.envelope)")
    arrays = [
        _array("int32_t", "k_env_lo", [str(int(v)) for v in q.env_lo_bits],
               "Validated input envelope (metadata rpod.envelope), lower bounds as binary32 order keys "
               "(rpod_q_order_key): outside it the action is still computed and WARN_ENVELOPE returned"),
        _array("int32_t", "k_env_hi", [str(int(v)) for v in q.env_hi_bits], "... and upper bounds"),
        _array("int8_t", "k_in_fx", [str(int(v)) for v in qi.fx],
               "Input i as int32 Q(k_in_fx[i]): twice the envelope (and up to the input clip) converts "
               "unsaturated", 13),
    ]
    flip = None
    if qi.flip_wr is not None and qi.flip_neg is not None:
        arrays.append(_array("int32_t", "k_flip_w", [str(int(v)) for v in qi.flip_wr],
                             f"Hemisphere test weights ({comment(net.nodes.get('flip', ''))}) in "
                             f"Q({qi.fr} - k_in_fx[i])", 4))
        flip = {"fr": qi.fr, "neg": [int(i) for i in np.flatnonzero(qi.flip_neg)],
                "note": f"Hemisphere flip ({comment(net.nodes.get('flip', ''))})"}
    arrays += [
        _array("int32_t", "k_in_a", [str(int(v)) for v in qi.A],
               "Input affine map (normalisation) as integers: multiplier A ...", 4),
        _array("int64_t", "k_in_c", [_i64(int(c) + (1 << (int(s) - 1))) for c, s in zip(qi.C, qi.S)],
               "... offset C plus the rounding constant 2^(S - 1) ...", 2),
        _array("uint8_t", "k_in_s", [f"{int(v) - 32 * hi_word}u" for v in qi.S],
               "... and shift S" + (" - 32 (every S >= 32: rpod_q_affine shifts the high word)" if hi_word else ""),
               13),
        _array("int16_t", "k_in_lo", [str(int(v)) for v in qi.lo_code],
               f"First-layer input clamp in Q{qi.fz} (the ONNX Clip, int16 saturation)", 8),
        _array("int16_t", "k_in_hi", [str(int(v)) for v in qi.hi_code], "... upper bounds", 8),
    ]
    if any(ql.act in ("tanh", "sigmoid") for ql in q.layers):
        arrays.append(_array("int32_t", "k_tanh", [str(v) for pair in zip(tanh_base, tanh_slope) for v in pair],
                             f"tanh segments k = 0 .. {Q.TANH_SEGMENTS - 1}, two entries each: tanh(k / 64) in Q15 "
                             f"(rounded to nearest) times 2^{Q.TANH_SEG_BITS} plus the rounding constant to Q{q.fh}, "
                             f"then the difference to the next Q15 entry (the segment's slope)", 8))
    return arrays, flip


def _layer_arrays(net: Q.RealNet, q: Q.QNet) -> tuple[list[str], list[dict[str, Any]]]:
    """Each dense layer's C arrays (weights, bias, requantisation shifts) and its template context."""
    arrays: list[str] = []
    layer_ctx = []
    src = "ha"
    for j, (_layer, ql) in enumerate(zip(net.layers, q.layers), start=1):
        node = comment(net.nodes.get(f"layer{j}", ""))
        arrays.append(_weight_arrays(j, node, ql))
        arrays.append(_array("int32_t", f"k_l{j}_b", [str(int(v)) for v in ql.bq],
                             f"Dense {j} bias, int32 in Q(fx_in {ql.fx_in} + fw[o]); proven max |accumulator| "
                             f"{int(ql.acc_bound.max())} <= 2^31 - 1 for every input", 8))
        what = "to the tanh input Q16" if ql.act in ("tanh", "sigmoid") else "to the output format"
        arrays.append(_array("uint8_t", f"k_l{j}_sh", [f"{int(v)}u" for v in ql.shift],
                             f"Dense {j} requantisation right shifts {what}", 16))
        last = j == len(q.layers)
        if ql.generic:
            arrays += _act_arrays(net, ql, j, last)
        dst = "hb" if src == "ha" else "ha"
        layer_ctx.append({"index": j, "node": node, "n_in": ql.n_in, "n_out": ql.n_out, "act": ql.act,
                          "blocks": ql.n_out_pad // Q.BLOCK, "pairs": ql.n_in_pad // 2, "n_out_pad": ql.n_out_pad,
                          "src": src, "dst": dst, "out_shift": Q.TANH_TABLE_FRAC - q.fh,
                          "generic": ql.generic, "last": last, "n_act": ql.n_out if last else ql.n_out_pad,
                          "leaky_a": ql.leaky_a, "leaky_s": ql.leaky_s, "frac": int(ql.out_frac[0])})
        src = dst
    return arrays, layer_ctx


_ACT_NOTE = {"tanh": "tanh (table) in Q{f}", "sigmoid": "sigmoid = (1 + tanh(v / 2)) / 2 in Q{f}: 2^{h} + the "
             "tanh code of the halved pre-activation (weights and bias halved, exactly)",
             "relu": "relu in Q{f} (the clamp starts at 0)", "leaky_relu": "leaky relu in Q{f}",
             "linear": "no activation, Q{f}"}


def _act_arrays(net: Q.RealNet, ql: Q.QLayer, j: int, last: bool) -> list[str]:
    """A generic layer's clamp codes (its activation's clip and the int16 or output range)."""
    assert ql.lo_code is not None and ql.hi_code is not None
    n = ql.n_out if last else ql.n_out_pad
    f = int(ql.out_frac[0])
    act = _ACT_NOTE[ql.act].format(f=f, h=f - 1)
    clip = comment(net.nodes.get(f"clip{j}", ""))
    rng = "output code range" if last else "int16"
    return [
        _array("int32_t", f"k_l{j}_lo", [str(int(v)) for v in ql.lo_code[:n]],
               f"Dense {j} activation: {act}; clamp of its codes ({f'the clip {clip}, ' if clip else ''}{rng}), "
               "lower bounds", 8),
        _array("int32_t", f"k_l{j}_hi", [str(int(v)) for v in ql.hi_code[:n]], "... upper bounds", 8),
    ]


def _output_arrays(q: Q.QNet) -> tuple[list[str], np.ndarray]:
    """The output saturation and format arrays, and the output formats k_out_frac."""
    fo = q.final_frac
    arrays = []
    if q.out_A is not None and q.out_C is not None and q.out_S is not None:
        arrays += [
            _array("int32_t", "k_out_a", [str(int(v)) for v in q.out_A],
                   "Output scale and shift (the ONNX elementwise ops after the last activation, composed exactly) "
                   "as integers: Y = round((y * A + C) / 2^S), multiplier A ...", 4),
            _array("int64_t", "k_out_c", [_i64(v) for v in q.out_C], "... offset C ...", 2),
            _array("uint8_t", "k_out_s", [f"{int(v)}u" for v in q.out_S], "... and shift S", 13),
        ]
    arrays += [
        _array("int32_t", "k_out_lo", [str(int(v)) for v in q.out_lo_code],
               "Output saturation (the ONNX Clip times the output scale) in Q(k_out_frac[j]), rounded inward", 6),
        _array("int32_t", "k_out_hi", [str(int(v)) for v in q.out_hi_code], "... upper bounds", 6),
        _array("uint8_t", "k_out_frac", [f"{int(v)}u" for v in fo], "Output j in Q(k_out_frac[j]) (|code| < 2^24: "
                                                                    "exact in binary32)", 16),
    ]
    return arrays, fo


def _fixed_point_table(io: IOInfo, q: Q.QNet, cert: dict[str, Any], fo: np.ndarray, stack: int,
                       flip: dict[str, Any] | None) -> dict[str, Any]:
    """The manifest's fixed_point table: formats, proven bounds, the tanh's measured error, the certificate."""
    qi = q.inp
    tanh_err = Q.tanh_q_error(q.fh)
    limits = np.array(io.limits) if io.limits is not None else None
    fixed = {
        "scheme": "int16 activations and weights (power-of-two scales; per output channel for weights), int32 "
                  "accumulators proven overflow-free for every input, integer tanh table, float I/O as bit patterns",
        "formats": {"input_fx": [int(v) for v in qi.fx], "first_layer_input": int(qi.fz), "hidden": int(q.fh),
                    "weights_fw": [[int(v) for v in ql.fw[:ql.n_out]] for ql in q.layers],
                    "tanh_input": Q.Z_FRAC, "output_frac": [int(v) for v in fo]},
        "accumulator_bound": [int(ql.acc_bound.max()) for ql in q.layers],
        "weight_bytes": q.weight_bytes, "weight_bytes_without_dsp": _weight_bytes_int32(q),
        "scratch_stack_bytes": stack,
        "tanh": {"method": f"Q15 table at 2^-6 steps over [0, 8) + linear interpolation, odd, +-1 beyond 8; "
                           f"output rounded to Q{q.fh}", "max_abs_err": tanh_err,
                 "measured": "exhaustively over every Q16 input code (export/quantize.tanh_q_error)"},
        "certified_bound": [float(v) for v in cert["bound"]],
        "certified_bound_fraction_of_limit": None if limits is None else [float(v) for v in cert["bound"] / limits],
        "certified_against": "the ONNX network in real arithmetic (float32 weights as exact reals)",
        "certified_region": "every binary32 input in the envelope whose hemisphere test |w . x| exceeds "
                            "flip_margin (at |w . x| <= flip_margin the integer code may take the other branch, "
                            "q -> -q, the same attitude)" if flip else "every binary32 input in the envelope",
        "flip_margin": cert["flip_margin"],
        "method": CERT_METHOD,
    }
    if any(ql.generic for ql in q.layers) or q.out_A is not None:  # beyond rpod's own network shape
        fixed["layers"] = [{"activation": ql.act, "computed": "per element" if ql.generic else "dense_tanh kernel"
                            if ql.act == "tanh" else "linear output", "output_format": int(ql.out_frac[0])}
                           for ql in q.layers]
        fixed["activation_error_models"] = ACT_ERROR_MODELS
        if q.out_A is not None:
            fixed["output_affine"] = ("Y = round_half_up((y A + C) / 2^S) against a y + c: (a' - a) y + a' e + "
                                      "(c' - c) + half a code, affine in the box's symbols")
    return fixed


def render(prog: Program, io: IOInfo, env: jinja2.Environment, ctx: dict[str, Any],
           source: Path) -> tuple[dict[str, bytes], dict[str, Any]]:
    """The int16 files (<prefix>.c, <prefix>.h, rpod_qmlp.h) and the manifest's fixed_point table.
    ctx: the float generator's template context (names, status, metadata, ...), extended here; source: the
    ONNX file, read as the certifier reads it (certify/netread) for the certified bound that picks fh."""
    net = Q.lower(prog)
    try:
        bound_net = read_net(source)
    except CertifyError as exc:
        raise CodegenError(f"--precision int16: {exc}") from None
    if io.envelope is None:
        raise CodegenError("--precision int16 needs the validated input envelope (metadata rpod.envelope) "
                           "to choose its scales")
    lo, hi = np.array(io.envelope["lo"], dtype=np.float64), np.array(io.envelope["hi"], dtype=np.float64)
    lo32, hi32 = lo.astype(np.float32).astype(np.float64), hi.astype(np.float32).astype(np.float64)
    q, cert = Q.choose(net, lo32, hi32, bound_net)
    tanh_base, tanh_slope, clamp_bits = _tanh_tables(Q.TANH_TABLE_FRAC - q.fh)  # one Q(fh) for every tanh layer
    arrays, flip = _front_arrays(net, q, tanh_base, tanh_slope)
    layer_arrays, layer_ctx = _layer_arrays(net, q)
    out_arrays, fo = _output_arrays(q)
    arrays += layer_arrays + out_arrays
    qi = q.inp
    buf_pairs = max([(net.n_in + 1) // 2] + [ql.n_out_pad // 2 for ql in q.layers[:-1]])
    # accumulators of the output layer and of every layer whose activation runs per element (the tanh
    # layers without a clip write activations directly)
    acc_len = max(ql.n_out_pad for ql in q.layers if ql.generic or ql is q.layers[-1])
    stack = 4 * net.n_in * 2 + 2 * 8 * ((buf_pairs + 1) // 2) + 4 * acc_len
    c = dict(ctx)
    c.update({
        "arrays": arrays, "flip": flip, "fz": qi.fz, "layers": layer_ctx, "buf_pairs": buf_pairs, "acc_len": acc_len,
        "stack_bytes": stack, "buf_quads": (buf_pairs + 1) // 2, "weight_bytes": q.weight_bytes,
        "weight_bytes_int32": _weight_bytes_int32(q),
        "affine_note": f"Normalisation and clip ({comment(net.nodes.get('affine', ''))}, "
                       f"{comment(net.nodes.get('clip', ''))})" if net.nodes.get("affine") or net.nodes.get("clip")
                       else "Input stage (the model has no normalisation or clip here: A, C, S only scale)",
        "formats_note": textwrap.wrap(
            f"Formats: Q(f) means code = value * 2^f. Inputs int32 Q(k_in_fx); first layer input int16 "
            f"Q{qi.fz}; hidden activations int16 Q{q.fh}; weights int16 Q(fw) per output channel; accumulators int32; "
            f"tanh input Q16; outputs Q(k_out_frac).", 96),
        "x_sat": Q.X_SAT, "clamp_bits": clamp_bits, "seg_bits": Q.TANH_SEG_BITS,
        "tanh_out_shift": Q.TANH_TABLE_FRAC - q.fh, "in_hi_word": input_hi_word(q),
        # which kernels this model's C uses (only those are emitted)
        "uses": {"dense_tanh": any(ql.act == "tanh" and not ql.generic for ql in q.layers),
                 "tanh_table": any(ql.act in ("tanh", "sigmoid") for ql in q.layers),
                 "linear_out": not q.layers[-1].generic,
                 **{act: any(ql.generic and ql.act == act for ql in q.layers) for act in Q.ACTIVATIONS}},
        "out_affine": q.out_A is not None, "generic": any(ql.generic for ql in q.layers),
    })
    prefix = ctx["prefix"]
    files = {
        f"{prefix}.h": env.get_template("policy_q.h.j2").render(c).encode(),
        f"{prefix}.c": env.get_template("policy_q.c.j2").render(c).encode(),
        "rpod_qmlp.h": env.get_template("rpod_qmlp.h.j2").render(c).encode(),
    }
    fixed = _fixed_point_table(io, q, cert, fo, stack, flip)
    json.dumps(fixed, allow_nan=False)
    return files, fixed
