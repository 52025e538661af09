"""The rpod contract carried in an ONNX model's metadata_props: the keys, the writer and the reader.

`rpod export` writes these string entries (JSON where structured); `rpod codegen` reads them into the
names, units, limits and envelope of the generated C, prints the other rpod.* entries as provenance in
the header, and copies all of them into manifest.json, where the SIL stage looks them up. Every key is
optional to the reader, so a plain ONNX MLP from elsewhere compiles too.

    rpod.scenario           scenario name                      rpod.scenario_hash  its config hash
    rpod.inputs             JSON [{"name", "unit"}] per input  rpod.outputs        the same per output
    rpod.output_limits      JSON [float] per output: the saturation bound (actuator limit, SI units)
    rpod.envelope           JSON {"lo": [float], "hi": [float], "source": str}: validated input box
    rpod.checkpoint_sha256  sha256 of the policy file          rpod.version        rpod version
    rpod.frames             free text: frames and units of the state and the action
    rpod.output_box         JSON {"lo": [float], "hi": [float]}: the action box, also where it is asymmetric
    rpod.source             free text: what produced the model (e.g. "stable-baselines3 2.3.2 SAC")
    rpod.normalization_sha256  sha256 of the observation-normalisation file baked into the graph

`rpod export` writes the entries of policy_metadata(); `rpod export --from-sb3` and `rpod envelope` write
those of io_metadata() (plus rpod.source and the hashes of their input files) into any ONNX model.

The format on disk is fixed: models written by earlier versions read the same.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rpod.common.errors import RpodError

if TYPE_CHECKING:  # only for annotations: reading a manifest must not need onnx
    import onnx

PREFIX = "rpod."
SCENARIO = "rpod.scenario"
SCENARIO_HASH = "rpod.scenario_hash"
INPUTS = "rpod.inputs"
OUTPUTS = "rpod.outputs"
OUTPUT_LIMITS = "rpod.output_limits"
ENVELOPE = "rpod.envelope"
CHECKPOINT_SHA256 = "rpod.checkpoint_sha256"
VERSION = "rpod.version"
FRAMES = "rpod.frames"
OUTPUT_BOX = "rpod.output_box"
SOURCE = "rpod.source"
NORMALIZATION_SHA256 = "rpod.normalization_sha256"

# Keys the generated C turns into code and declarations (not into provenance comment lines).
IO_KEYS = (INPUTS, OUTPUTS, OUTPUT_LIMITS, ENVELOPE)

# Two implementations of the policy agree when every output differs by at most this fraction of its
# limit (rpod.output_limits): ONNX Runtime vs Torch at export, the generated C vs both in SIL.
TOLERANCE_FRACTION = 1e-5
# An int16 (fixed-point) controller agrees with the policy within this fraction of each limit: a fixed
# budget, independent of the bound the manifest states (certify/fixed_error's; the shipped policy's worst
# sampled error is 0.03 % of the force and 0.14 % of the torque limits, its certified bound 0.67 % and 2.1 %;
# one hidden channel's requantisation shift one too large costs 1 to 6 %).
INT16_TOLERANCE_FRACTION = 5e-3


class MetadataError(RpodError):
    """An rpod.* entry that does not hold what the contract says."""


# ---------------------------------------------------------------------------------------------
# writer


def policy_metadata(*, scenario: str, scenario_hash: str, inputs: list[tuple[str, str]],
                    outputs: list[tuple[str, str]], output_limits: list[float], envelope: dict[str, Any],
                    checkpoint_sha256: str, version: str, frames: str) -> dict[str, str]:
    """The entries `rpod export` writes, in their on-disk order; inputs/outputs are (name, unit) pairs."""
    return {
        SCENARIO: scenario,
        SCENARIO_HASH: scenario_hash,
        INPUTS: json.dumps([{"name": n, "unit": u} for n, u in inputs]),
        OUTPUTS: json.dumps([{"name": n, "unit": u} for n, u in outputs]),
        OUTPUT_LIMITS: json.dumps([float(v) for v in output_limits]),
        ENVELOPE: json.dumps(envelope),
        CHECKPOINT_SHA256: checkpoint_sha256,
        VERSION: version,
        FRAMES: frames,
    }


def io_metadata(*, inputs: list[dict[str, str]], outputs: list[dict[str, str]], envelope: dict[str, Any] | None,
                output_limits: list[float] | None, output_box: dict[str, list[float]] | None,
                version: str) -> dict[str, str]:
    """The I/O entries of a model rpod did not train (SB3 export, `rpod envelope`): names and units as
    [{"name", "unit"}], and, where known, the envelope, the output limits and the output box."""
    entries = {INPUTS: json.dumps(inputs), OUTPUTS: json.dumps(outputs), VERSION: version}
    if envelope is not None:
        entries[ENVELOPE] = json.dumps(envelope)
    if output_limits is not None:
        entries[OUTPUT_LIMITS] = json.dumps([float(v) for v in output_limits])
    if output_box is not None:
        entries[OUTPUT_BOX] = json.dumps(output_box)
    return entries


def write_metadata(model: onnx.ModelProto, entries: dict[str, str]) -> None:
    """Replace the model's metadata_props by `entries` (in their order)."""
    del model.metadata_props[:]
    for key, value in entries.items():
        model.metadata_props.add(key=key, value=value)


def update_metadata(model: onnx.ModelProto, entries: dict[str, str]) -> None:
    """Add or replace `entries`, keeping every other metadata_props entry in its place."""
    existing = {p.key: p for p in model.metadata_props}
    for key, value in entries.items():
        if key in existing:
            existing[key].value = value
        else:
            model.metadata_props.add(key=key, value=value)


# ---------------------------------------------------------------------------------------------
# reader


def read_metadata(model: onnx.ModelProto) -> dict[str, str]:
    """All metadata_props of a model as a dict (rpod.* and any others)."""
    return {p.key: p.value for p in model.metadata_props}


def provenance(meta: dict[str, str]) -> list[tuple[str, str]]:
    """The rpod.* entries that are pure provenance (not IO_KEYS), sorted by key."""
    return [(k, v) for k, v in sorted(meta.items()) if k.startswith(PREFIX) and k not in IO_KEYS]


@dataclass
class IOInfo:
    inputs: list[dict[str, str]]
    outputs: list[dict[str, str]]
    limits: list[float] | None
    envelope: dict[str, list[float]] | None


def _json(meta: dict[str, str], key: str) -> Any:
    if key not in meta:
        return None
    try:
        return json.loads(meta[key])
    except json.JSONDecodeError as exc:
        raise MetadataError(f"metadata {key} is not valid JSON: {exc}") from None


def read_names(meta: dict[str, str], key: str, n: int, default: str) -> list[dict[str, str]]:
    """The {"name", "unit"} list under `key` (INPUTS or OUTPUTS) for n values; default0.. without units."""
    val = _json(meta, key)
    if val is None:
        return [{"name": f"{default}{i}", "unit": ""} for i in range(n)]
    if not isinstance(val, list) or len(val) != n or not all(isinstance(v, dict) and "name" in v for v in val):
        raise MetadataError(f"metadata {key} must be a JSON list of {n} {{\"name\", \"unit\"}} objects")
    return [{"name": str(v["name"]), "unit": str(v.get("unit", ""))} for v in val]


def _floats(val: Any, n: int, key: str) -> list[float]:
    if not isinstance(val, list) or len(val) != n:
        raise MetadataError(f"metadata {key} must hold {n} numbers")
    try:
        out = [float(v) for v in val]
    except (TypeError, ValueError):
        raise MetadataError(f"metadata {key} must hold {n} numbers") from None
    if not all(math.isfinite(v) for v in out):
        raise MetadataError(f"metadata {key} must hold finite numbers (use a large bound, not Infinity)")
    return out


def _box(val: Any, n: int, key: str) -> dict[str, list[float]]:
    if not isinstance(val, dict) or "lo" not in val or "hi" not in val:
        raise MetadataError(f'metadata {key} must be a JSON object {{"lo": [...], "hi": [...]}}')
    lo = _floats(val["lo"], n, f"{key}.lo")
    hi = _floats(val["hi"], n, f"{key}.hi")
    bad = [i for i in range(n) if lo[i] > hi[i]]
    if bad:
        raise MetadataError(f"metadata {key} has lo > hi for {'inputs' if key == ENVELOPE else 'outputs'} {bad}")
    return {"lo": lo, "hi": hi}


def read_output_limits(meta: dict[str, str], n_out: int) -> list[float] | None:
    """The saturation bound per output (OUTPUT_LIMITS), or None."""
    val = _json(meta, OUTPUT_LIMITS)
    return None if val is None else _floats(val, n_out, OUTPUT_LIMITS)


def read_output_box(meta: dict[str, str], n_out: int) -> dict[str, list[float]] | None:
    """The action box {"lo", "hi"} of the outputs (OUTPUT_BOX), or None."""
    val = _json(meta, OUTPUT_BOX)
    return None if val is None else _box(val, n_out, OUTPUT_BOX)


def read_io_info(meta: dict[str, str], n_in: int, n_out: int) -> IOInfo:
    """Names, units, limits and the validated input envelope of a network with n_in inputs and n_out
    outputs (every entry optional: default names in0.., out0.., no limits, no envelope)."""
    env = _json(meta, ENVELOPE)
    return IOInfo(
        inputs=read_names(meta, INPUTS, n_in, "in"),
        outputs=read_names(meta, OUTPUTS, n_out, "out"),
        limits=read_output_limits(meta, n_out),
        envelope=None if env is None else _box(env, n_in, ENVELOPE),
    )
