"""One controller interface for the three implementations of a policy.

Each adapter maps states, (n, 13) float64 SI (or one state (13,)), to saturated commands [F (N), L (N*m)]
in I, (n, 6) float64 (or (6,)):

* `TorchPolicyController(policy.pt)` - the reference (rpod.train.policy), re-exported here;
  `TorchController` is the same with the one-state convenience;
* `OnnxController(policy.onnx)` - ONNX Runtime, CPU, batched, fed in the model's input precision;
* `CController(c_dir)` - the generated C, built with cffi (rpod.sil.cbuild), batched in C through
  `step_batch`; `last_status` holds the status code of every state of the last call.

`make_controller(kind, ...)` picks one of them, or the LQR baseline, by name (`rpod mc --controller`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rpod.common.errors import InputError
from rpod.common.onnx_metadata import SCENARIO_HASH
from rpod.common.paths import DEFAULT_POLICY
from rpod.dynamics.plant import ACTION_NAMES, STATE_NAMES
from rpod.sil.cbuild import FLIGHT_FLAGS, BuiltModule, build
from rpod.train.policy import TorchPolicyController

__all__ = ["TorchPolicyController", "TorchController", "OnnxController", "CController", "make_controller",
           "require_state_io", "check_scenario", "scenario_hash_of"]


def _as_batch(x: np.ndarray, n_in: int) -> tuple[np.ndarray, bool]:
    a = np.asarray(x, dtype=np.float64)
    single = a.ndim == 1
    a = a.reshape(-1, n_in)
    return a, single


class TorchController(TorchPolicyController):
    """The Torch reference, accepting one state (13,) -> (6,) as well as a batch."""

    @torch.no_grad()
    def __call__(self, x: np.ndarray) -> np.ndarray:
        a, single = _as_batch(x, 13)
        out = super().__call__(a)
        return out[0] if single else out


class OnnxController:
    """ONNX Runtime on the CPU (one intra-op thread: deterministic and fair to the latency numbers)."""

    name = "onnx"

    def __init__(self, onnx_path: str | os.PathLike, threads: int = 1) -> None:
        import onnxruntime as ort

        p = Path(onnx_path)
        if not p.is_file():
            raise FileNotFoundError(2, "no such file", str(p))
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own exception types for unreadable models
            raise InputError(f"{p}: ONNX Runtime cannot load it ({type(exc).__name__}: {exc})") from None
        inp = self.session.get_inputs()
        if len(inp) != 1:
            raise InputError(f"{p}: expected one input, the model has {len(inp)}")
        self.input_name = inp[0].name
        self.output_name = self.session.get_outputs()[0].name
        self.n_in = int(inp[0].shape[-1])
        self.in_dtype = np.float64 if inp[0].type == "tensor(double)" else np.float32
        shape_out = self.session.get_outputs()[0].shape
        self.n_out = int(shape_out[-1]) if shape_out and isinstance(shape_out[-1], int) else None
        self.path = p

    def __call__(self, x: np.ndarray) -> np.ndarray:
        a, single = _as_batch(x, self.n_in)
        out = self.session.run([self.output_name], {self.input_name: a.astype(self.in_dtype)})[0]
        out = out.astype(np.float64)
        return out[0] if single else out


class CController:
    """The generated C controller through cffi. Status codes of the last call: `last_status` (int32)."""

    name = "c"

    def __init__(self, c_dir: str | os.PathLike, flags: tuple[str, ...] = FLIGHT_FLAGS,
                 build_root: str | os.PathLike | None = None) -> None:
        self.built: BuiltModule = build(c_dir, flags, build_root)
        self.info = self.built.info
        self.ffi, self.lib = self.built.ffi, self.built.lib
        self.dtype = np.dtype(self.info.np_dtype)
        self.n_in, self.n_out = self.info.n_in, self.info.n_out
        self._ptr = f"{self.info.ctype} *"
        self.last_status = np.zeros(0, dtype=np.int32)

    def run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A batch (n, n_in) -> (actions (n, n_out) in the C precision, status (n,) int32)."""
        a = np.ascontiguousarray(np.asarray(x).reshape(-1, self.n_in), dtype=self.dtype)
        n = a.shape[0]
        out = np.empty((n, self.n_out), dtype=self.dtype)
        status = np.empty(n, dtype=np.int32)
        if n:
            ffi = self.ffi
            self.lib.step_batch(ffi.cast(f"const {self._ptr}", ffi.from_buffer(a)),
                                ffi.cast(self._ptr, ffi.from_buffer(out)),
                                ffi.cast("int32_t *", ffi.from_buffer(status)), n)
        return out, status

    def __call__(self, x: np.ndarray) -> np.ndarray:
        a, single = _as_batch(x, self.n_in)
        out, status = self.run(a)
        self.last_status = status
        out = out.astype(np.float64)
        return out[0] if single else out

    def status_name(self, code: int) -> str:
        return self.info.status_names.get(int(code), str(int(code)))


def require_state_io(n_in: int, n_out: int | None, what: str) -> None:
    """Refuse a model that does not map the scenario's state (13 numbers) to its commands (6)."""
    if n_in != len(STATE_NAMES) or (n_out is not None and n_out != len(ACTION_NAMES)):
        raise InputError(f"{what}: the model takes {n_in} inputs and gives {n_out if n_out is not None else '?'} "
                         f"outputs; a controller of this scenario maps the {len(STATE_NAMES)}-number state to "
                         f"{len(ACTION_NAMES)} commands")


def scenario_hash_of(kind: str, source: str | os.PathLike) -> str | None:
    """The hash of the scenario a model was made for: a policy file's (kind "torch"), an ONNX model's
    rpod.scenario_hash metadata ("onnx"), or the one a generated C directory's manifest carries ("c");
    None when the model records none (a model from elsewhere)."""
    from rpod.common import onnx_metadata as metadata

    if kind == "torch":
        from rpod.train.checkpoint import load_policy

        return load_policy(Path(source)).scenario_hash
    if kind == "onnx":
        import onnx

        try:
            model = onnx.load(str(source), load_external_data=False)
        except Exception as exc:  # protobuf raises its own types on random bytes
            raise InputError(f"{source}: not an ONNX model ({type(exc).__name__}: {exc})") from None
        return metadata.read_metadata(model).get(metadata.SCENARIO_HASH)
    if kind == "c":
        from rpod.sil.cbuild import inspect_dir

        return inspect_dir(source).manifest.get("metadata", {}).get(metadata.SCENARIO_HASH)
    raise InputError(f"unknown controller '{kind}'")


def check_scenario(model_hash: str | None, scenario: Any, what: str, allow: bool = False) -> dict:
    """One rule for every controller: a model made for another scenario than the one it is to fly is
    refused, naming both hashes, unless `allow` (--allow-scenario-mismatch, a deliberate robustness study).
    Returns the record the command's JSON keeps: both hashes, whether they differ, whether that was allowed."""
    record = {"model_scenario_hash": model_hash, "scenario_hash": scenario.hash,
              "mismatch": bool(model_hash is not None and model_hash != scenario.hash),
              "allow_scenario_mismatch": bool(allow)}
    if record["mismatch"] and not allow:
        raise InputError(f"{what} was made for the scenario with hash {model_hash}, not for {scenario.path} "
                         f"(hash {scenario.hash}); pass --allow-scenario-mismatch to fly it there on purpose")
    return record


def make_controller(kind: str, scenario: Any, policy: str | os.PathLike | None = None,
                    onnx: str | os.PathLike | None = None, c_dir: str | os.PathLike | None = None,
                    allow_scenario_mismatch: bool = False, allow_modified_c: bool = False) -> Callable:
    """The controller named `kind` ("baseline", "guidance", "torch", "onnx" or "c"): states (n, 13) -> [F, L] (n, 6) in
    N and N*m. torch flies `policy` (default: the shipped one), onnx needs `onnx`, c `c_dir`; each is refused
    when made for another scenario than `scenario` (check_scenario) unless allow_scenario_mismatch. The
    controller's `scenario_check` attribute holds check_scenario's record."""
    if kind == "baseline":
        from rpod.control.baseline import BaselineController

        return BaselineController(scenario)
    if kind == "guidance":
        from rpod.control.guidance import GuidanceController

        return GuidanceController(scenario)
    # the adapters share no base class: the records below are attached to whichever one is built
    ctrl: Any
    if kind == "torch":
        path = policy or DEFAULT_POLICY
        record = check_scenario(scenario_hash_of("torch", path), scenario, str(path), allow_scenario_mismatch)
        ctrl = TorchPolicyController(Path(path), None if record["mismatch"] else scenario)
    elif kind == "onnx":
        if not onnx:
            raise InputError("--controller onnx needs --onnx FILE")
        ctrl = OnnxController(onnx)
        require_state_io(ctrl.n_in, ctrl.n_out, str(onnx))
        record = check_scenario(scenario_hash_of("onnx", onnx), scenario, str(onnx), allow_scenario_mismatch)
    elif kind == "c":
        if not c_dir:
            raise InputError("--controller c needs --c-dir DIR (a directory written by `rpod codegen`)")
        from rpod.sil.cbuild import check_unmodified

        c_record = check_unmodified(c_dir, allow_modified_c)  # before the build: a hand edit is refused
        ctrl = CController(c_dir)
        ctrl.c_dir_check = c_record
        require_state_io(ctrl.n_in, ctrl.n_out, str(c_dir))
        record = check_scenario(ctrl.info.manifest.get("metadata", {}).get(SCENARIO_HASH), scenario,
                                str(c_dir), allow_scenario_mismatch)
    else:
        raise InputError(f"unknown controller '{kind}'")
    ctrl.scenario_check = record
    return ctrl
