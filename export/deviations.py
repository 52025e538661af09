"""The MISRA C:2012 deviations of the generated C, written by codegen into every output directory.

`deviations(...)` lists, for one generated directory, each rule the code departs from: the rule and its
category, which tool finding it accepts (file, and a regex the finding's source line must match), where
in the code, and why it is safe. codegen writes them as misra_deviations.json (read by
rpod.sil.verify_misra: a cppcheck MISRA finding fails `make verify-c` unless one of these accepts it) and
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
    P = prefix.upper()
    out: list[dict[str, Any]] = []
    if used & {"bias_axpy", "bias_axpy4", "axpy", "axpy4"}:
        out.append({
            "tool": "misra", "rule": "8.14", "category": "Required", "file": "rpod_mlp.h",
            "pattern": r"\brestrict\b",
            "where": "RPOD_MLP_RESTRICT, the restrict qualifier of the dense kernels' pointer parameters "
                     "(rpod_mlp_bias_axpy*, rpod_mlp_axpy*)",
            "reason": "The kernels' input, weight, bias and accumulator arguments never overlap: the step "
                      "function passes constant tables and a dense layer's own output buffer (the generator's "
                      "buffer plan gives every dense output a buffer of its own). restrict lets compilers "
                      "vectorise the loop over the outputs without run-time alias checks; as no call aliases, "
                      "the code means what it means without the qualifier. C++ builds get __restrict__ or "
                      "nothing."})
    out.append({
        "tool": "misra", "rule": "8.9", "category": "Advisory", "file": f"{prefix}.c",
        "pattern": r"^static const ",
        "where": "the constant tables of the step function: dense weights and biases, elementwise "
                 "constants, saturation bounds, the envelope",
        "reason": "Each table stays at file scope with its provenance comment (ONNX node and initializer) "
                  "ahead of the step function, which then reads as straight code. They are static const: "
                  "internal linkage, read-only (.rodata), visible only in this translation unit, which holds "
                  "nothing but the step function."})
    no_envelope = "in_box" not in used  # then the step never returns WARN_ENVELOPE
    out.append({
        "tool": "misra", "rule": "2.5", "category": "Advisory", "file": f"{prefix}.h",
        "pattern": rf"^#define {P}_(IN|OUT)_\w+ \d+$" + (rf"|^#define {P}_WARN_ENVELOPE " if no_envelope else ""),
        "where": f"{P}_IN_* / {P}_OUT_* (input and output indices)"
                 + (f" and {P}_WARN_ENVELOPE (the model carries no envelope)" if no_envelope else ""),
        "reason": "Public API of the header for the integrator's code; the controller itself does not need "
                  "them. The status code stays defined so that callers compile against every generated "
                  "controller alike."})
    if precision == "float" and "dense_fpu" in used:
        out.append({
            "tool": "misra", "rule": "2.7", "category": "Advisory", "file": "rpod_mlp.h",
            "pattern": r"rpod_mlp_mla8_f\(",
            "where": "rpod_mlp_mla8_f (Cortex-M FPU kernel, compiled only when RPOD_MLP_CORTEX_M_FPU is 1)",
            "reason": "Not an unused parameter: acc, w and x are all operands of the function's asm "
                      "statement, which cppcheck does not parse."})
        out.append({
            "tool": "review", "rule": "1.2", "category": "Advisory", "file": "rpod_mlp.h",
            "pattern": r"__asm__",
            "where": "rpod_mlp_mla8_f, compiled only when RPOD_MLP_CORTEX_M_FPU is 1 (gcc or clang, M-profile "
                     "Arm with a single-precision FPU, RPOD_MLP_PORTABLE_C not defined)",
            "reason": "GNU __asm__ (a language extension) for one vldm and eight vmla.f32: under "
                      "-ffp-contract=off gcc never emits them, and this kernel cuts the step's instruction "
                      "count on Cortex-M4F/M7 by about 45 % with the same bits as the portable C (vmla.f32 "
                      "rounds the product, then the sum, like vmul + vadd; rpod pil compares every call with "
                      "the host build). Directive 4.3 is met: the assembly is isolated in that one function. "
                      "Every other compiler and target, and any build with RPOD_MLP_PORTABLE_C, compiles the "
                      "portable C only."})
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
