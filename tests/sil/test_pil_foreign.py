"""`rpod pil --open-loop N`: processor in the loop for a controller that is not a docking policy (a foreign
int16 model: 3 inputs, 4 outputs, tanh and a clipped sigmoid), every call compared with the host build."""

import json

import numpy as np
import pytest
from codegen_helpers import act_mlp_model, save
from schemas import check_schema

from rpod.cli import main
from rpod.export.codegen.generate import generate
from rpod.sil.pil.runner import open_loop_vectors
from rpod.sil.pil.targets import ARM_TOOLS


@pytest.fixture(scope="module")
def foreign_c(tmp_path_factory):
    root = tmp_path_factory.mktemp("pil_foreign")
    model = act_mlp_model([(10, "Tanh", {}, []), (4, "Sigmoid", {}, [("Clip", 0.1, 0.9)])], 3, [1.0, 1.0, 8.0],
                          seed=3)
    generate(save(model, root / "m.onnx"), root / "c", precision="int16")
    return root / "c"


def test_open_loop_vectors_cover_the_envelope_and_the_status_paths(foreign_c):
    x = open_loop_vectors(foreign_c, 64, 1)
    assert x.shape == (69, 3)
    env = json.loads((foreign_c / "manifest.json").read_text())["envelope"]
    inside = np.all((x >= np.array(env["lo"])) & (x <= np.array(env["hi"])), axis=1)
    assert inside.sum() >= 32 and (~inside[:64]).sum() > 0  # some outside the envelope (WARN_ENVELOPE)
    assert np.isnan(x[64, 0]) and np.isinf(x[65:67, 0]).all()


def test_pil_open_loop_on_three_targets_is_bit_identical(foreign_c, tmp_path, require_tool, capsys):
    """Catches `rpod pil` refusing a non-docking controller (its scenario, 13 states) or flying no calls."""
    for tool in ARM_TOOLS:
        require_tool(tool)
    rc = main(["pil", "--c-dir", str(foreign_c), "--open-loop", "48", "--target", "cortex-m3", "--target",
               "cortex-m4f", "--target", "cortex-m7", "--out", str(tmp_path / "pil"), "--quiet"])
    out = capsys.readouterr().out
    r = json.loads((tmp_path / "pil" / "pil.json").read_text())
    check_schema("pil", r)
    assert rc == 0 and r["pass"] and r["scenario_check"] is None and "open loop only" in out
    for t in r["targets"]:
        assert t["calls"] == 53 and t["mismatches"] == 0 and t["closed_loop"] is None
        assert t["instructions_per_call"]["max"] > 0
        assert t["status_counts"]["-1"] == 3  # NaN and +-Inf: the non-finite input status (FLT_MAX is finite)


def test_open_loop_needs_enough_inputs_and_no_rta(foreign_c, capsys):
    assert main(["pil", "--c-dir", str(foreign_c), "--open-loop", "8"]) == 1
    err = capsys.readouterr().err
    assert "--open-loop needs at least 16 inputs" in err and len(err.strip().splitlines()) == 1
