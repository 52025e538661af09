"""Processor in the loop: the generated controller flies docking runs on an emulated Cortex-M7 (QEMU)."""

import numpy as np
import pytest
from schemas import check_schema

from rpod.control.rta import MODE_BACKUP
from rpod.sil.pil.targets import ARM_TOOLS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def _arm_tools(require_tool):
    """Module scope, so that it runs before the module-scoped PIL runs: a missing tool skips (fails in CI)."""
    for tool in ARM_TOOLS:
        require_tool(tool)

# 13-130-88-60-6: multiply-adds per call of the shipped architecture (small_c_dir has it too)
MACS = 13 * 130 + 130 * 88 + 88 * 60 + 60 * 6


def _perturbed_kernels(c_dir, out_dir) -> tuple[str, str]:
    """extra_cflags that make the target (only) build the controller against a copy of its rpod_mlp.h whose
    float tanh coefficients c0 are one part in 2^22 off (forced in with -include; its guard keeps the
    directory's own header out): a target that computes differently from the host build."""
    import re
    from pathlib import Path

    text = (Path(c_dir) / "rpod_mlp.h").read_text()
    start = text.index("rpod_mlp_tanh_tab_f[")

    def bump(m):
        return f"{{ {float(np.float32(float(m.group(1).rstrip('f')) * (1 + 2.0 ** -22))):.8e}f,"
    end = text.index("};", start)
    table = re.sub(r"\{ ([-+0-9.e]+f),", bump, text[start:end])
    assert table != text[start:end]
    path = Path(out_dir) / "perturbed_rpod_mlp.h"
    path.write_text(text[:start] + table + text[end:])
    return ("-include", str(path))


@pytest.fixture(scope="module")
def pil_m7(small_c_dir, sc, tmp_path_factory):
    from rpod.sil.pil.runner import run_pil

    _, c_dir = small_c_dir
    return run_pil(c_dir, "cortex-m7", runs=3, seed=7, scenario=sc, work_dir=tmp_path_factory.mktemp("pil"))


def test_pil_flies_runs_bit_identical_to_the_host(pil_m7):
    r = pil_m7
    check_schema("pil", {"targets": [r], "pass": r["pass"], "failed": r["failed"], "table_md": ""})
    assert r["pass"], r["failed"]
    assert r["mismatches"] == 0 and r["calls"] == r["probe_calls"] + r["closed_loop_calls"]
    # whole runs flew through the target: at least one control step per run, up to the 250 s limit
    assert 3 <= r["closed_loop_calls"] <= 3 * 250
    cl = r["closed_loop"]
    assert cl["outcome_mismatches"] == 0 and cl["length_mismatches"] == 0 and cl["max_state_dev"] == 0.0
    # the probes reached the error path (NaN/Inf inputs) and the envelope warning as well as OK
    assert {"-1", "0"} <= set(r["probe_status_counts"])


def test_pil_instruction_count_and_stack_are_plausible(pil_m7):
    r = pil_m7
    i = r["instructions_per_call"]
    # the Cortex-M FPU kernels (one vfma.f32 per multiply-add, weights by vldmia, the table tanh) are in use:
    # at most 30,000 instructions per call for this architecture (chained vmla.f32 and the series tanh: ~56,600)
    assert MACS <= i["min"] and i["median"] <= 30_000
    # the cycle estimate is there, labelled, in the range a single/dual-issue core allows, its hottest block
    # the 8-wide dense loop (8 inputs: 1 + 4 vldmia, 64 vfma.f32, subs, bne)
    est = r["cycles_estimate"]
    assert est["cpu"] == "cortex-m7" and "ESTIMATE" in est["label"] and "wait states" in est["assumptions"]
    assert i["median"] / 2 <= est["cycles_per_call_estimate"] <= 4 * i["median"]
    assert est["hottest_blocks"][0]["instructions"] == 71
    # the count does not depend on the data on the normal path (branch-free kernels) ...
    assert i["max"] - i["min"] < 0.01 * i["min"]
    # ... and an early error return costs far less than a full evaluation
    assert r["instructions_per_call_all_calls"]["min"] < 0.05 * i["min"]
    # the independent SysTick count under -icount agrees within one 40-instruction tick (+ the reads)
    assert r["checks"]["systick_agrees"] and r["systick_crosscheck"]["max_abs_dev_instructions"] <= 48
    s = r["stack"]
    # painted bytes and the static frame agree to a few words (the frame includes alignment padding)
    assert s["fstack_usage_step_bytes"] is not None
    assert abs(s["painted_max_bytes"] - s["fstack_usage_step_bytes"]) <= 16
    z = r["sizes_controller"]
    n_weights = MACS + 130 + 88 + 60 + 6
    assert z[".rodata"] >= 4 * n_weights and z[".data"] == 0 and z[".bss"] == 0  # weights const, no globals


def test_pil_reports_a_target_that_differs_from_the_host(small_c_dir, sc, tmp_path):
    """Not vacuous: a target build whose tanh coefficients differ in the last bits must fail the bit check.
    (-ffp-contract=fast on the target no longer changes a bit: the float kernels' multiply-adds are explicit
    fused ones and their loops assembly.)"""
    from rpod.sil.pil.runner import run_pil

    _, c_dir = small_c_dir
    r = run_pil(c_dir, "cortex-m7", runs=1, seed=7, scenario=sc, work_dir=tmp_path, max_time_s=3.0,
                extra_cflags=_perturbed_kernels(c_dir, tmp_path))
    assert not r["pass"] and "bit_identical" in r["failed"]
    assert r["mismatches"] > 0
    ex = r["mismatch_examples"][0]
    assert len(ex["input"]) == 13 and ex["target_out"] != ex["host_out"]
    # the reported input reproduces the difference on the host build
    from rpod.sil.controllers import CController

    out, status = CController(c_dir).run(np.array([ex["input"]], dtype=np.float32))
    assert out[0].tolist() == ex["host_out"] and int(status[0]) == ex["host_status"]


def test_pil_rejects_bad_input(small_c_dir, sc, tmp_path):
    from rpod.sil.pil.runner import run_pil
    from rpod.sil.pil.targets import PilError

    _, c_dir = small_c_dir
    with pytest.raises(PilError, match="unknown target"):
        run_pil(c_dir, "cortex-a53", scenario=sc)
    with pytest.raises(PilError, match="not a directory"):
        run_pil(tmp_path / "missing", "cortex-m7", scenario=sc)
    with pytest.raises(PilError, match="needs the scenario"):  # closed loop: no silent default scenario
        run_pil(c_dir, "cortex-m7")


def test_rpod_pil_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    from rpod.cli import main

    assert main(["pil", "--runs", "0", "--c-dir", str(tmp_path), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rpod pil: error:")


@pytest.fixture(scope="module")
def pil_int16(apollo_c_dir, sc, tmp_path_factory):
    """The shipped policy as int16 C, flown on Cortex-M3 (no FPU) and Cortex-M4F (DSP) under QEMU."""
    from rpod.export.codegen.generate import generate
    from rpod.sil.pil.runner import run_pil

    onnx_path, _ = apollo_c_dir
    c_dir = tmp_path_factory.mktemp("pil_q16") / "c"
    generate(onnx_path, c_dir, prefix="rpod_policy", precision="int16")
    return {t: run_pil(c_dir, t, runs=2, seed=2026, scenario=sc, work_dir=tmp_path_factory.mktemp(t))
            for t in ("cortex-m3", "cortex-m4f")}


@pytest.mark.parametrize("target, goal", [("cortex-m3", 40_000), ("cortex-m4f", 22_000)])
def test_pil_int16_docks_bit_identical_within_the_instruction_goal(pil_int16, target, goal):
    """Issue 11's PIL: the integer controller docks on the target exactly as in SIL, every call bit-identical
    to the host build, within the instruction goal (Cortex-M3 40,000, M4F 22,000: the load-multiple kernels
    give about 36,200 and 20,900)."""
    r = pil_int16[target]
    assert r["precision"] == "int16" and r["pass"], r["failed"]
    assert r["mismatches"] == 0 and r["checks"]["bit_identical"]
    cl = r["closed_loop"]
    assert cl["docked_pil"] == cl["docked_sil"] == 2 and cl["outcome_mismatches"] == 0 and cl["max_state_dev"] == 0.0
    i = r["instructions_per_call"]
    assert MACS / 2 <= i["min"] and i["max"] <= goal  # at least one __smlad or two MLA per two products
    assert r["multiply_adds_per_call"] == MACS + 13  # and the hemisphere test's 13 -> 1 MatMul
    assert r["instructions_per_multiply_add"] == i["median"] / (MACS + 13)
    assert r["sizes_controller"][".data"] == 0 and r["sizes_controller"][".bss"] == 0


@pytest.fixture(scope="module")
def pil_rta(apollo_c_dir, sc, tmp_path_factory):
    """The shipped policy with its RTA flying 4 testing-range runs on Cortex-M7 and Cortex-M4F."""
    from rpod.export.codegen.generate import generate
    from rpod.scenario.config import DEFAULT_CONFIG
    from rpod.sil.pil.with_rta import run_pil_rta

    onnx, _ = apollo_c_dir
    d = tmp_path_factory.mktemp("pil_rta") / "c"
    generate(onnx, d, rta_scenario=DEFAULT_CONFIG)  # the RTA in binary32 (the default)
    out = {t: run_pil_rta(d, t, runs=4, seed=2026, scenario=sc, work_dir=tmp_path_factory.mktemp(t))
           for t in ("cortex-m7", "cortex-m4f")}
    # not vacuous: a target build that computes differently (perturbed tanh coefficients) must show up
    fused_dir = tmp_path_factory.mktemp("fused")
    out["fused"] = run_pil_rta(d, "cortex-m7", runs=2, seed=2026, scenario=sc,
                               extra_cflags=_perturbed_kernels(d, fused_dir), work_dir=fused_dir)
    d64 = tmp_path_factory.mktemp("pil_rta64") / "c"
    generate(onnx, d64, rta_scenario=DEFAULT_CONFIG, rta_precision="double")
    out["cortex-m4f-double"] = run_pil_rta(d64, "cortex-m4f", runs=4, seed=2026, scenario=sc,
                                           work_dir=tmp_path_factory.mktemp("m4f64"))
    return out


def test_pil_rta_flies_docking_runs_bit_identical_to_the_host(pil_rta):
    """Every RTA period on the target equals the host build: command bits, status and the decision."""
    fused = pil_rta["fused"]
    assert not fused["pass"] and fused["mismatches"] > 0 and fused["mismatch_examples"]
    for r in (pil_rta["cortex-m7"], pil_rta["cortex-m4f"]):
        check_schema("pil", {"targets": [r], "pass": r["pass"], "failed": r["failed"], "table_md": ""})
        assert r["pass"], r["failed"]
        assert r["mismatches"] == 0 and r["docked"] == 4 and r["collided"] == 0
        assert sum(m["calls"] for m in r["instructions_by_mode"].values()) == r["calls"] >= 4 * 50
        # the RTA evaluates the policy inside its step: never cheaper than the policy alone (>= its MACs)
        assert r["instructions_per_call"]["min"] >= MACS
        assert r["sizes_rta"][".data"] == 0 and r["sizes_rta"][".bss"] == 0 and r["sizes_rta"][".text"] > 1000


def test_pil_rta_in_binary32_fits_the_single_precision_fpu(pil_rta):
    """An RTA in double on the Cortex-M4F (single-precision FPU) is emulated in software; in binary32 (the
    default) it runs on the FPU: the same calls cost about what they cost on the Cortex-M7 (FPv5-D16)."""
    m7, m4, m4d = pil_rta["cortex-m7"], pil_rta["cortex-m4f"], pil_rta["cortex-m4f-double"]
    assert m4d["pass"] and m7["calls"] == m4["calls"] == m4d["calls"]
    assert m4d["instructions_per_call"]["median"] > 1.5 * m4["instructions_per_call"]["median"]
    assert m4["instructions_per_call"]["median"] < 1.1 * m7["instructions_per_call"]["median"]


@pytest.mark.parametrize("target", ["cortex-m7", "cortex-m4f"])
def test_pil_rta_longest_path_within_the_budget(apollo_c_dir, sc, tmp_path, target):
    """The longest path of a call, driven on the target: BACKUP mode (a NaN first), the policy's force through
    the filter's sweeps, the full rollout of the recoverable set, the backup's force through the sweeps again.
    Its instructions, and the per-path bound (costliest rest + full rollout x fitted instructions per step),
    stay within the flight budget of 150,000 per call; every probed call bit-identical to the host."""
    from rpod.export.codegen.generate import generate
    from rpod.scenario.config import DEFAULT_CONFIG
    from rpod.sil.pil.with_rta import worst_path

    onnx, _ = apollo_c_dir
    d = tmp_path / "c"
    generate(onnx, d, rta_scenario=DEFAULT_CONFIG)
    r = worst_path(d, target, sc, candidates=2000, work_dir=tmp_path / "w")
    assert r["bit_identical"] and r["modes"] == [MODE_BACKUP]
    assert r["full_rollout_states"] >= 1 and max(r["rollout_steps"]) == r["rollout_steps_max"] == 32
    # not vacuous: the full rollout costs more than the rest of the call by the loop (>= 1,000 per step)
    assert r["per_rollout_step"] >= 1_000 and min(r["instructions"]) >= MACS
    assert r["worst_instructions"] <= r["bound"] <= 150_000
