"""Prototype of output-blocked dense kernels on Cortex-M (issue 10): instructions per call today vs prototype.

    .venv/bin/python benchmarks/kernel_proto.py [--c-dir build/apollo/c] [--out build/kernel-proto]

Builds a scratch controller directory per block size from c_runtime/proto/rpod_proto.c and the shipped
policy's generated C (weights repacked [block][input][block size] into rpod_proto_weights.h), then:

* host: the prototype's status and output bits against rpod_policy_step on the same inputs (must be
  identical), and ns per call of both through the cffi batch loop;
* Cortex-M7 and Cortex-M4F under QEMU (rpod.sil.pil, open loop over the same inputs): instructions per
  call of today's step and of the prototype, every call bit-identical to the host build of the same C;
* the disassembly (Cortex-M7) of the prototype's hottest inner loop.

Writes OUT/kernel_proto.json and OUT/kernel_proto.md. Scratch code: nothing here is flight code.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rpod.config import load_scenario
from rpod.paths import DEFAULT_CONFIG, REPO_ROOT
from rpod.sil.controllers import CController
from rpod.sil.pil import run_pil
from rpod.sil.verify_inputs import policy_vectors

PROTO_SRC = REPO_ROOT / "c_runtime" / "proto" / "rpod_proto.c"
LAYERS = ("l1", "l2", "l3", "l4", "l5")

HEADER = """/* rpod_proto.h: prototype kernels (scratch, benchmarks/kernel_proto.py). */
#ifndef RPOD_PROTO_H
#define RPOD_PROTO_H
#include <stdint.h>
#define RPOD_PROTO_N_IN 13
#define RPOD_PROTO_N_OUT 6
int32_t rpod_proto_step(const float in[RPOD_PROTO_N_IN], float out[RPOD_PROTO_N_OUT]);
#endif
"""


def _tables(src: str) -> dict[str, np.ndarray]:
    """The generated weight and bias tables k_lN_w [in][out_padded], k_lN_b [out_padded]."""
    out = {}
    for m in re.finditer(r"static const float (k_l\d_[wb])((?:\[\d+\])+) = \{(.*?)\n\};", src, re.S):
        dims = [int(d) for d in re.findall(r"\[(\d+)\]", m.group(2))]
        body = re.sub(r"/\*.*?\*/", "", m.group(3), flags=re.S)
        vals = np.array([float(v.rstrip("f")) for v in re.findall(r"[-+]?\d+\.\d+e[-+]\d+f", body)], dtype=np.float32)
        assert vals.size == int(np.prod(dims)), (m.group(1), vals.size, dims)
        out[m.group(1)] = vals.reshape(dims)
    return out


def _c_array(name: str, a: np.ndarray) -> str:
    vals = ", ".join(f"{float(v).hex()}f" if v != 0 else "0.0f" for v in a.ravel())
    return f"static const float {name}[{a.size}] = {{{vals}}};\n"


def weights_header(tables: dict[str, np.ndarray], block: int) -> str:
    outs = {"l1": 1, "l2": 130, "l3": 88, "l4": 60, "l5": 6}
    parts = [f"/* repacked [block][input][{block}] from the generated tables (benchmarks/kernel_proto.py) */\n"]
    for layer in LAYERS:
        w, b = tables[f"k_{layer}_w"], tables[f"k_{layer}_b"]
        n_in = w.shape[0]
        nb = -(-outs[layer] // block)
        wpad = np.zeros((n_in, nb * block), np.float32)
        cols = min(w.shape[1], nb * block)
        wpad[:, :cols] = w[:, :cols]
        bpad = np.zeros(nb * block, np.float32)
        bpad[:cols] = b[:cols]
        packed = wpad.reshape(n_in, nb, block).transpose(1, 0, 2)  # [block][input][lane]
        parts.append(_c_array(f"kp_{layer}_w", packed) + _c_array(f"kp_{layer}_b", bpad))
    return "".join(parts)


VARIANTS = {  # name -> (outputs per pass, PROTO_ASM, description)
    "block4": (4, 0, "4 outputs per pass, packed weights, C"),
    "block8": (8, 0, "8 outputs per pass, packed weights, C"),
    "block8-vldm": (8, 1, "8 per pass, inline asm: vldm + vmul + vadd"),
    "block8-vmla": (8, 2, "8 per pass, inline asm: vldm + vmla (chained, not fused)"),
    "block8-lanes": (8, 3, "8 per pass, C over lanes (#pragma GCC unroll 8)"),
}


def make_proto_dir(c_dir: Path, out: Path, name: str) -> Path:
    block, asm, _ = VARIANTS[name]
    d = out / name / "c"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    for f in ("rpod_mlp.h", "rpod_policy.h"):
        shutil.copy(c_dir / f, d / f)
    src = (c_dir / "rpod_policy.c").read_text()
    (d / "rpod_policy.inc").write_text(src)
    (d / "rpod_proto.h").write_text(HEADER)
    (d / "rpod_proto_weights.h").write_text(weights_header(_tables(src), block))
    (d / "rpod_proto.c").write_text(f"#define PROTO_BLOCK {block}\n#define PROTO_ASM {asm}\n" + PROTO_SRC.read_text())
    man = json.loads((c_dir / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps({"options": {"prefix": "rpod_proto", "precision": "float"},
                                                 "c_api": {"n_in": 13, "n_out": 6, "status": man["c_api"]["status"]},
                                                 "output_limits": man["output_limits"]}))
    return d


def host_ns(ctrl: CController, x: np.ndarray, reps: int = 5) -> float:
    xx = np.tile(x, (max(1, 100000 // len(x)), 1))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter_ns()
        ctrl.run(xx)
        best = min(best, (time.perf_counter_ns() - t) / len(xx))
    return best


def hot_loop(obj: Path) -> str:
    """The inner loop with the most vmul instructions (the dense kernel), from arm-none-eabi-objdump."""
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", "--no-show-raw-insn", str(obj)], capture_output=True,
                         text=True, check=True).stdout.splitlines()
    ins = [(int(m.group(1), 16), ln) for ln in dis if (m := re.match(r"^\s+([0-9a-f]+):\s", ln))]
    best, best_n = "", 0
    for k, (addr, ln) in enumerate(ins):
        m = re.search(r"\sb(?:ne|cc|cs|lo|hi|lt|gt|le|ge|eq|mi|pl)?(?:\.w|\.n)?\s+([0-9a-f]+)\s", ln)
        if not m or int(m.group(1), 16) >= addr:
            continue
        target = int(m.group(1), 16)
        body = [x for a, x in ins[: k + 1] if a >= target]
        n = sum(("vmul" in x or "vmla" in x) for x in body)
        if n > best_n and not any("vdiv" in x for x in body):  # the dense kernel, not tanh
            best, best_n = "\n".join(body), n
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c-dir", default=str(REPO_ROOT / "build" / "apollo" / "c"))
    ap.add_argument("--out", default=str(REPO_ROOT / "build" / "kernel-proto"))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args(argv)
    c_dir, out = Path(args.c_dir).resolve(), Path(args.out).resolve()
    sc = load_scenario(DEFAULT_CONFIG)
    x = policy_vectors(sc, c_dir)[::4].astype(np.float32)
    base = CController(c_dir)
    b_out, b_status = base.run(x)
    res = {"inputs": int(len(x)), "host_ns_today": host_ns(base, x), "targets_today": {}, "blocks": {}}
    for t in ("cortex-m7", "cortex-m4f"):
        r = run_pil(c_dir, t, vectors=x, work_dir=out / "today")
        res["targets_today"][t] = {"instructions_per_call": r["instructions_per_call"], "mismatches": r["mismatches"]}
        print(f"today     {t}: {r['instructions_per_call']['median']:,.0f} instructions per call", flush=True)
    for block in args.variants.split(","):
        d = make_proto_dir(c_dir, out, block)
        proto = CController(d)
        p_out, p_status = proto.run(x)
        same = bool(np.array_equal(p_status, b_status) and np.array_equal(p_out.view(np.uint32), b_out.view(np.uint32)))
        row = {"host_bit_identical_to_today": same, "host_ns": host_ns(proto, x), "targets": {}}
        for t in ("cortex-m7", "cortex-m4f"):
            r = run_pil(d, t, vectors=x, work_dir=out / block)
            row["targets"][t] = {"instructions_per_call": r["instructions_per_call"], "mismatches": r["mismatches"],
                                 "stack_bytes": r["stack"]["painted_max_bytes"]}
            print(f"{block:12s} {t}: {r['instructions_per_call']['median']:,.0f} instructions per call, "
                  f"{r['mismatches']} target/host differences; host bits == today: {same}", flush=True)
        row["m7_inner_loop"] = hot_loop(out / block / "cortex-m7" / "rpod_proto.o")
        row["description"] = VARIANTS[block][2]
        res["blocks"][block] = row
    md = ["| kernel | host ns/call (cffi batch) | Cortex-M7 instr/call | Cortex-M4F instr/call | bits == today |",
          "|---|---|---|---|---|",
          f"| today (axpy, 4 rows per pass) | {res['host_ns_today']:.0f} | "
          f"{res['targets_today']['cortex-m7']['instructions_per_call']['median']:,.0f} | "
          f"{res['targets_today']['cortex-m4f']['instructions_per_call']['median']:,.0f} | - |"]
    for b, row in res["blocks"].items():
        md.append(f"| {row['description']} | {row['host_ns']:.0f} | "
                  f"{row['targets']['cortex-m7']['instructions_per_call']['median']:,.0f} | "
                  f"{row['targets']['cortex-m4f']['instructions_per_call']['median']:,.0f} | "
                  f"{'yes' if row['host_bit_identical_to_today'] else 'NO'} |")
    for b, row in res["blocks"].items():
        md += ["", f"Cortex-M7 inner loop, {row['description']}:", "", "```", row["m7_inner_loop"], "```"]
    (out / "kernel_proto.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "kernel_proto.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
