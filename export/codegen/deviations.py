"""The MISRA C:2012 deviations of the generated C, written by codegen into every output directory.

`deviations(...)` lists, for one generated directory, each rule the code departs from: the rule and its
category, which tool finding it accepts (file, and a regex the finding's source line must match), where
in the code, and why it is safe. codegen writes them as misra_deviations.json (read by
rpod.qualify.misra: a cppcheck MISRA finding fails `make verify-c` unless one of these accepts it) and
as a section of the directory's README.md. Entries with tool "review" name departures the checker does
not report (the GNU asm of the Cortex-M kernel); they are documented all the same.

Everything else the MISRA addon reported on the generator's output was fixed in the templates (10.3,
10.5, 10.6 essential types, 12.1 parentheses, 12.3 comma, 15.5 single exit, 17.8 parameter
assignment, 2.5 unused kernel macros, unused kernels are no longer emitted).
"""

from __future__ import annotations

import json
import re
from typing import Any

FILE_NAME = "misra_deviations.json"


def deviations(prefix: str, used: set[str], precision: str) -> list[dict[str, Any]]:
    """The deviations of one generated directory (prefix, kernels used, precision)."""
    out: list[dict[str, Any]] = []
    if precision == "int16":
        return _int16(prefix, "in_box" not in used)
    if used & {"bias_axpy", "bias_axpy4", "axpy", "axpy4", "dense_fma"}:
        out.append({
            "tool": "misra", "rule": "8.14", "category": "Required", "file": "rpod_mlp.h",
            "pattern": r"\brestrict\b",
            "where": "RPOD_MLP_RESTRICT, the restrict qualifier of the dense kernels' pointer parameters "
                     "(rpod_mlp_bias_axpy*, rpod_mlp_axpy*; float: rpod_mlp_dense_f, rpod_mlp_block*_f)",
            "reason": "The kernels' input, weight, bias and accumulator arguments never overlap: the step "
                      "function passes constant tables and a dense layer's own output buffer (the generator's "
                      "buffer plan gives every dense output a buffer of its own). restrict lets compilers "
                      "vectorise the loop over the outputs without run-time alias checks; as no call aliases, "
                      "the code means what it means without the qualifier. C++ builds get __restrict__ or "
                      "nothing."})
    out.append(_tables(prefix))
    no_envelope = "in_box" not in used  # then the step never returns WARN_ENVELOPE
    out.append(_indices(prefix, no_envelope, ""))
    return out + _fpu_asm(precision, used)


def _tables(prefix: str) -> dict[str, Any]:
    return {
        "tool": "misra", "rule": "8.9", "category": "Advisory", "file": f"{prefix}.c",
        "pattern": r"^static const ",
        "where": "the constant tables of the step function: dense weights and biases, elementwise "
                 "constants, saturation bounds, the envelope",
        "reason": "Each table stays at file scope with its provenance comment (ONNX node and initializer) "
                  "ahead of the step function, which then reads as straight code. They are static const: "
                  "internal linkage, read-only (.rodata), visible only in this translation unit, which holds "
                  "nothing but the step function (int16: and its evaluation helper)."}


def _indices(prefix: str, no_envelope: bool, extra_status: str) -> dict[str, Any]:
    """2.5 on the public header: index macros, and the status codes this controller never returns."""
    P = prefix.upper()
    unused = (["WARN_ENVELOPE"] if no_envelope else []) + ([extra_status] if extra_status else [])
    pattern = rf"^#define {P}_(IN|OUT)_\w+ \d+$" + "".join(rf"|^#define {P}_{u} " for u in unused)
    return {
        "tool": "misra", "rule": "2.5", "category": "Advisory", "file": f"{prefix}.h",
        "pattern": pattern,
        "where": f"{P}_IN_* / {P}_OUT_* (input and output indices)"
                 + "".join(f" and {P}_{u}" for u in unused)
                 + (" (the model carries no envelope)" if no_envelope else "")
                 + (" (an integer step cannot produce a non-finite output)" if extra_status else ""),
        "reason": "Public API of the header for the integrator's code; the controller itself does not need "
                  "them. Every status code stays defined so that callers compile against every generated "
                  "controller alike."}


def _int16(prefix: str, no_envelope: bool) -> list[dict[str, Any]]:
    """The deviations of --precision int16 output (rpod_qmlp.h and the integer step function)."""
    unions = _unions()
    return [_tables(prefix), _indices(prefix, no_envelope, "ERR_NONFINITE_OUTPUT"),
            dict(unions, file="rpod_qmlp.h"), dict(unions, file=f"{prefix}.c"), _ldrd_asm(), {
        "tool": "misra", "rule": "2.5", "category": "Advisory", "file": "rpod_qmlp.h",
        "pattern": r"^#define RPOD_QMLP_TANH_SSAT_BITS ",
        "where": "RPOD_QMLP_TANH_SSAT_BITS, used only where the core has SSAT (RPOD_QMLP_SAT is 1)",
        "reason": "The analysis sees the portable build, in which the plain C clamp is compiled instead."}, {
        "tool": "misra", "rule": "2.3", "category": "Advisory", "file": "rpod_qmlp.h",
        "pattern": r"^typedef char rpod_qmlp_check_\w+\[",
        "where": "rpod_qmlp_check_*: the compile-time checks of the integer semantics (32-bit int, arithmetic "
                 "right shift, the 8-byte union)",
        "reason": "Never used by design: a typedef of a negative-size array stops the build where an "
                  "assumption fails (C99 has no _Static_assert)."}, {
        "tool": "misra", "rule": "10.1", "category": "Required", "file": "rpod_qmlp.h",
        "pattern": r">>",
        "where": "right shifts of signed accumulators and codes (requantisation, rounding, the tanh input)",
        "reason": "Fixed-point requantisation is an arithmetic right shift of a signed value (floor division "
                  "by a power of two; the bias carries the rounding constant). C99 leaves its result for "
                  "negative values implementation-defined; the header checks at compile time that it is "
                  "arithmetic (rpod_qmlp_check_asr32/64) and GCC, Clang, IAR and Arm Compiler document it so. "
                  "Every shift count is a generator constant in 1 .. 31 (63 for int64)."}, {
        "tool": "misra", "rule": "12.2", "category": "Required", "file": "rpod_qmlp.h",
        "pattern": r"1u << \(r - 1u\)",
        "where": "rpod_q_from_bits, the rounding bit of the float-to-fixed conversion",
        "reason": "r = -sh lies in 1 .. 25 on this branch (sh < 0 and sh >= -25 by the two branches "
                  "before it), inside the width of uint32_t; the checker cannot follow the branch."}]


def _unions() -> dict[str, Any]:
    return {
        "tool": "misra", "rule": "19.2", "category": "Advisory", "file": "",
        "pattern": r"\btypedef union\b|\brpod_q_(wide|bits)_t\b",
        "where": "rpod_q_bits_t (a float and its bit pattern) and rpod_q_wide_t (four int16 as two int32 "
                 "words or one 64-bit word), and the arrays and pointers of them",
        "reason": "Both unions reinterpret the bytes of the object, which C99 defines for unions (6.5.2.3, "
                  "footnote 82): floats cross the API as their IEEE-754 bit patterns with no arithmetic "
                  "(the step then has no floating-point operation at all), and the dense kernels read two "
                  "int16 as the operand of the dual multiply-accumulate SMLAD and two words per LDRD. "
                  "Every union object is written through one member and read through another of the same "
                  "size, no padding; the tests compare every bit with the integer model on x86-64 and on "
                  "Cortex-M3/M4F/M7."}


def _ldrd_asm() -> dict[str, Any]:
    return {
        "tool": "review", "rule": "1.2", "category": "Advisory", "file": "rpod_qmlp.h",
        "pattern": r"__asm__",
        "where": "rpod_q_block_dsp, compiled only when RPOD_QMLP_DSP is 1 (Armv7E-M with the DSP extension, "
                 "little-endian), and rpod_q_block_v7m, only when RPOD_QMLP_V7M is 1 (Armv7-M without it); "
                 "neither with RPOD_QMLP_PORTABLE defined",
        "reason": "GNU __asm__ (a language extension) for the dense block's inner loop: per input pair one LDM "
                  "of the block's four int16-pair weight words into r8-r11 and four SMLAD, one LDRD per two "
                  "input pairs (DSP); per input one LDRSH, one LDM of four int32 weights, four MLA (Armv7-M). "
                  "GCC loads each weight with its own LDR or LDRSH, or splits LDRD when registers are short, "
                  "and C cannot ask for an LDM (its register list fills in ascending register order); the "
                  "loops bring the shipped policy's step from 23,821 to about 20,900 instructions on "
                  "Cortex-M4F and from 57,706 to about 36,200 on Cortex-M3. The sums are the same exact "
                  "integers as the portable C's (every partial sum proven within int32), and rpod pil "
                  "compares every call with the host build. Directive 4.3 is met: the assembly is isolated "
                  "in those two functions; every other target and any build with RPOD_QMLP_PORTABLE compiles "
                  "plain C."}


def _fpu_asm(precision: str, used: set[str]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if precision == "float" and used & {"dense_fma", "tanh_vec", "sigmoid_vec"}:
        out.append({
            "tool": "misra", "rule": "19.2", "category": "Advisory", "file": "rpod_mlp.h",
            "pattern": r"rpod_mlp_bits(32|64)_t|^typedef union \{",
            "where": "rpod_mlp_bits64_t (the portable rpod_mlp_fma_f) and rpod_mlp_bits32_t (the float tanh and "
                     "finiteness check)",
            "reason": "The kernels read the bits of a float or double without libm or memcpy: the portable "
                      "fused multiply-add rounds a binary64 sum to odd (one ulp step), the tanh takes its table "
                      "segment from the bits of |x| and puts the sign of x back, the finiteness check reads the "
                      "exponent. Each union is written and read in one function; C99 defines reading the other "
                      "member as reinterpreting the bytes."})
    if precision == "float" and used & {"tanh_vec", "sigmoid_vec"}:
        out.append({
            "tool": "misra", "rule": "8.9", "category": "Advisory", "file": "rpod_mlp.h",
            "pattern": r"^static const float rpod_mlp_tanh_tab_f",
            "where": "rpod_mlp_tanh_tab_f, the coefficient table of the float tanh",
            "reason": "Read by the tanh kernel and by its Cortex-M assembly loop (and by the scalar tanh of the "
                      "tools): one table at file scope of the header instead of a copy per function. static "
                      "const: internal linkage, read-only (.rodata)."})
        out.append({
            "tool": "review", "rule": "1.2", "category": "Advisory", "file": "rpod_mlp.h",
            "pattern": r"__asm__",
            "where": "rpod_mlp_block<W>_f, compiled only when RPOD_MLP_CORTEX_M_FPU is 1 (gcc or clang, M-profile "
                     "Arm with a single-precision FPU and vfma.f32, RPOD_MLP_PORTABLE_C not defined)",
            "reason": "GNU __asm__ (a language extension) for vldmia of 1 to 16 weights and vfma.f32: gcc loads "
                      "every weight with its own vldr, and the load-multiple is what brings the float dense "
                      "layers near one instruction per multiply-add on Cortex-M4F/M7, with the same bits as "
                      "the portable C (the same fused multiply-adds in the same order; rpod pil compares every "
                      "call with the host build). Directive 4.3 is met: the assembly is isolated in the block "
                      "kernels. Every other compiler and target, and any build with RPOD_MLP_PORTABLE_C, "
                      "compiles the portable C only."})
    return out


def to_json(devs: list[dict[str, Any]]) -> str:
    return json.dumps({"deviations": devs, "standard": "MISRA C:2012",
                       "checked_by": "cppcheck --addon=misra (make verify-c); tool 'review': by review"},
                      indent=2, sort_keys=True) + "\n"


def readme_rows(devs: list[dict[str, Any]]) -> list[str]:
    """Markdown table rows: rule (category) | where | why."""
    def cell(s: str) -> str:
        return re.sub(r"\s+", " ", s).replace("|", "\\|")
    return [f"| {d['rule']} ({d['category']}) | `{d['file']}`: {cell(d['where'])} | {cell(d['reason'])} |"
            for d in devs]
