"""run_pil: processor in the loop. The generated controller runs on an emulated Cortex-M for whole docking runs.

One firmware image per target (sil.pil_target.build_firmware) boots once in qemu-system-arm and serves
step requests over its UART (a Unix socket on the host side) for the whole campaign. The Python plant
(rpod.sim.montecarlo.simulate) flies the testing range with the target's actions. Every call is checked on
the spot against the host build of the same C (sil.cbuild, cffi): status and every output bit must be
identical, and any difference is kept with its input. The outcomes are compared with SIL: the host C
in the loop from the same initial states (docked, collided, steps flown, state deviation).

Measured per call on the target:
  - instructions from the first instruction of the step function to its return, by a QEMU TCG plugin
    (c_runtime/targets/pil_icount_plugin.c) that counts executed guest instructions: deterministic and
    counted the same way on every target. QEMU is not cycle accurate: this is an instruction count; the
    time per call at the stated clock assumes 1 instruction per cycle and is a lower bound (no flash wait
    states, no FPU/divider latencies, no pipeline stalls).
  - cross-check: SysTick (processor clock) ticks around the call under `-icount shift=0` (1 ns of virtual
    time per instruction, 40 ns per tick of the boards' 25 MHz clock): ticks * 40 must agree with the
    plugin's count within one tick plus the few instructions of the window that are not the step's.
  - stack: bytes written below the caller's stack pointer, by stack painting (pil_main.c); beside it the
    worst case from -fstack-usage (the step's frame plus every kernel frame kept out of line).
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rpod.common.records import Record, json_key
from rpod.dynamics.initial import initial_states
from rpod.scenario.config import Scenario
from rpod.sil.cbuild import CBuildError, CInfo, inspect_dir
from rpod.sil.controllers import CController
from rpod.sil.pil import cycles
from rpod.sil.pil.targets import Firmware, PilError, Target, build_firmware, build_plugin, get_target
from rpod.sim.montecarlo import simulate

MAX_BATCH = 65535
MISMATCH_EXAMPLES = 20
BOOT_TIMEOUT_S = 30.0
SYSTICK_SLACK_INSTR = 8  # instructions inside the SysTick window that are not the step's (reads, bl)


# ------------------------------------------------------------------------------------------ session
class PilSession:
    """The firmware running in QEMU; `step(x)` sends a batch of states and returns what the target computed."""

    def __init__(self, fw: Firmware, info: CInfo, plugin: Path, work: Path, timeout_s: float = 600.0,
                 rta: bool = False, profile_range: tuple[int, int] | None = None) -> None:
        self.fw, self.info, self.rta = fw, info, rta
        self.dtype = np.dtype(info.np_dtype)
        self.counts_path = work / f"icount-{fw.target.name}.txt"
        self.profile_path = work / f"profile-{fw.target.name}.txt" if profile_range is not None else None
        sock_dir = Path(tempfile.mkdtemp(prefix="rpod-pil-"))  # short path: AF_UNIX limits it to ~100 bytes
        self.sock_path = sock_dir / "uart0"
        sites = ",".join(f"site={a:#x}:{b:#x}" for a, b in fw.call_sites)
        self.cmd = ["qemu-system-arm", "-M", fw.target.machine, "-display", "none", "-monitor", "none",
                    "-icount", "shift=0", "-semihosting-config", "enable=on,target=native",
                    "-plugin", f"{plugin},{sites},out={self.counts_path}" + (
                        f",prof={self.profile_path},range={profile_range[0]:#x}:{profile_range[1]:#x}"
                        if profile_range is not None else ""),
                    "-chardev", f"socket,id=uart0,path={self.sock_path},server=on,wait=on",
                    "-serial", "chardev:uart0", "-kernel", str(fw.elf)]
        self.log = open(work / f"qemu-{fw.target.name}.log", "w")
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        t0 = time.monotonic()
        while True:
            try:
                self.sock.connect(str(self.sock_path))
                break
            except (FileNotFoundError, ConnectionRefusedError):
                if self.proc.poll() is not None or time.monotonic() - t0 > BOOT_TIMEOUT_S:
                    self._fail("QEMU did not open the serial socket")
                time.sleep(0.02)
        self.sock.settimeout(timeout_s)
        hello = self._recv(8)
        want = (b"PILR" if rta else b"PIL1") + bytes([info.n_in, info.n_out, self.dtype.itemsize, 0])
        if hello != want:
            self._fail(f"unexpected greeting {hello!r} (expected {want!r})")
        self.calls = 0
        self.rec = np.dtype([("status", "<i4"), ("out", f"<{self.dtype.str[1:]}", (info.n_out,)),
                             ("ticks", "<u4"), ("stack", "<u4")])
        self.rta_rec = np.dtype([("status", "<i4"), ("out", f"<{self.dtype.str[1:]}", (info.n_out,)),
                                 ("info", "<i4", (6,)), ("ticks", "<u4"), ("stack", "<u4")])

    def _fail(self, why: str) -> None:
        self.close(kill=True)
        tail = Path(self.log.name).read_text(errors="replace")[-1500:]
        raise PilError(f"{self.fw.target.name} ({self.fw.target.machine}): {why}\n{tail}")

    def _recv(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            try:
                chunk = self.sock.recv(n - len(buf))
            except TimeoutError:
                chunk = b""
            if not chunk:
                self._fail(f"serial link closed or timed out after {len(buf)} of {n} bytes")
            buf += chunk
        return bytes(buf)

    def _exchange(self, cmd: bytes, req: np.ndarray, rec: np.dtype) -> np.ndarray:
        """Send the requests in batches of at most MAX_BATCH under `cmd`; the target's records, in order."""
        recs = []
        for i in range(0, len(req), MAX_BATCH):
            part = req[i:i + MAX_BATCH]
            self.sock.sendall(cmd + struct.pack("<H", len(part)) + part.tobytes())
            recs.append(np.frombuffer(self._recv(rec.itemsize * len(part)), dtype=rec))
        self.calls += len(req)
        return np.concatenate(recs) if recs else np.zeros(0, rec)

    def step(self, x: np.ndarray) -> np.ndarray:
        """States (n, n_in) in the controller's precision -> structured records (status, out, ticks, stack)."""
        a = np.ascontiguousarray(x, dtype=self.dtype.newbyteorder("<")).reshape(-1, self.info.n_in)
        return self._exchange(b"S", a, self.rec)

    def rta_init(self, n: int) -> None:
        """<prefix>_rta_init for runs 0 .. n-1 on the target (an RTA firmware)."""
        self.sock.sendall(b"I" + struct.pack("<H", n))
        if self._recv(1) != b"K":
            self._fail(f"the target refused to initialise {n} RTA states")

    def rta_step(self, runs: np.ndarray, x: np.ndarray) -> np.ndarray:
        """One RTA period for each (run, state): records (status, out, info[6], ticks, stack)."""
        a = np.ascontiguousarray(x, dtype=self.dtype.newbyteorder("<")).reshape(-1, self.info.n_in)
        req = np.zeros(len(a), dtype=[("run", "<u2"), ("x", a.dtype, (self.info.n_in,))])
        req["run"], req["x"] = runs, a
        return self._exchange(b"R", req, self.rta_rec)

    def close(self, kill: bool = False) -> list[int]:
        """End the firmware (exit status 0 expected) and return the instruction count of every call."""
        if not kill and self.proc.poll() is None:
            try:
                self.sock.sendall(b"Q")
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                kill = True
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.sock.close()
        self.log.close()
        try:
            self.sock_path.unlink(missing_ok=True)
            self.sock_path.parent.rmdir()
        except OSError:
            pass
        if kill:
            return []
        if self.proc.returncode != 0:
            raise PilError(f"{self.fw.target.name}: the firmware ended with status {self.proc.returncode} "
                           f"(see {self.log.name})")
        lines = self.counts_path.read_text().splitlines()
        if not lines or not lines[-1].startswith("total "):
            raise PilError(f"{self.counts_path}: the instruction-count plugin did not finish its report")
        return [int(v) for v in lines[:-1]]


# ------------------------------------------------------------------------------------------ controller
class PilController:
    """Controller interface (states (n, 13) float64 -> actions (n, 6) float64) backed by the target.

    Each call also runs the host build on the same inputs and records any difference of status or bits."""

    def __init__(self, session: PilSession, host: CController) -> None:
        self.s, self.host = session, host
        self.dtype = session.dtype
        self.calls = 0
        self.mismatches = 0
        self.examples: list[dict] = []
        self.ticks: list[np.ndarray] = []
        self.stack_max = 0
        self.status_counts: dict[int, int] = {}

    def run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.ascontiguousarray(np.asarray(x).reshape(-1, self.s.info.n_in), dtype=self.dtype)
        rec = self.s.step(a)
        out, status = rec["out"].astype(self.dtype), rec["status"].astype(np.int32)
        h_out, h_status = self.host.run(a)
        bits = self.dtype.str.replace("f", "u")
        differ = (status != h_status) | np.any(out.view(bits) != h_out.view(bits), axis=1)
        for k in np.flatnonzero(differ):
            if len(self.examples) < MISMATCH_EXAMPLES:
                self.examples.append({"input": a[k].tolist(), "input_hex": [float(v).hex() for v in a[k]],
                                      "target_status": int(status[k]), "host_status": int(h_status[k]),
                                      "target_out": out[k].tolist(), "host_out": h_out[k].tolist()})
        self.mismatches += int(differ.sum())
        self.calls += len(a)
        self.ticks.append(rec["ticks"].astype(np.int64))
        self.stack_max = max(self.stack_max, int(rec["stack"].max(initial=0)))
        for v, c in zip(*np.unique(status, return_counts=True)):
            self.status_counts[int(v)] = self.status_counts.get(int(v), 0) + int(c)
        return out, status

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out, _ = self.run(x)
        return out.astype(np.float64)


# ------------------------------------------------------------------------------------------ inputs
def probe_states(sc: Scenario, seed: int) -> np.ndarray:
    """Open-loop states that exercise every path: testing/training range, far outside the envelope,
    the quaternion's other hemisphere, and bad inputs (NaN, +-Inf, FLT_MAX, -1e30)."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([initial_states(sc, "test", 16, seed + 11), initial_states(sc, "train", 16, seed + 12)])
    wild = x[:16].copy()
    wild[:, 0:6] *= rng.uniform(-30, 30, (16, 6))
    flipped = x[:8].copy()
    flipped[:, 6:10] *= -1.0
    bad = np.repeat(x[:1], 6, axis=0)
    bad[0, 0], bad[1, 4], bad[2, 7], bad[3, 11] = np.nan, np.inf, -np.inf, np.finfo(np.float32).max
    bad[4, 2], bad[5, :] = -1e30, 3e38
    return np.concatenate([x, wild, flipped, bad])


def dense_multiply_adds(info: CInfo) -> int | None:
    """The multiply-adds of one evaluation of the network: in x out summed over the dense layers of the
    manifest (padding the kernels add is not counted); None without a layer table."""
    layers = info.manifest.get("layers") or []
    if not layers:
        return None
    return int(sum(int(L["in"]) * int(L["out"]) for L in layers))


def open_loop_vectors(c_dir: str | os.PathLike, n: int, seed: int) -> np.ndarray:
    """`rpod pil --open-loop N`: n inputs of the C directory's envelope box (rpod.export.box_samples: inside,
    on its faces, at its corners, outside; [-1, 1] per input without an envelope), then NaN, +-Inf and
    +-FLT_MAX in the first input (the status paths), in the controller's precision."""
    from rpod.export.box_samples import box_samples

    try:
        info = inspect_dir(c_dir)
    except CBuildError as exc:
        raise PilError(str(exc)) from None
    env = info.envelope
    lo = np.asarray(env["lo"], np.float64) if env else -np.ones(info.n_in)
    hi = np.asarray(env["hi"], np.float64) if env else np.ones(info.n_in)
    x = np.concatenate(list(box_samples(lo, hi, n, seed).values()))
    bad = np.repeat(((lo + hi) / 2)[None], 5, axis=0)
    bad[:, 0] = [np.nan, np.inf, -np.inf, 3.4028235e38, -3.4028235e38]
    return np.concatenate([x, bad])


def count_summary(v: np.ndarray) -> dict:
    v = np.asarray(v, dtype=np.float64)
    if v.size == 0:
        return {"min": None, "median": None, "max": None, "mean": None}
    return {"min": int(v.min()), "median": float(np.median(v)), "max": int(v.max()), "mean": float(v.mean())}


# ------------------------------------------------------------------------------------------ the result
@dataclass(kw_only=True)
class SystickCrosscheck(Record):
    """The instruction counts against SysTick on the processor clock (under -icount shift=0)."""

    ns_per_tick: float
    max_abs_dev_instructions: float | None  # None: no call was counted
    method: str = ("SysTick on the processor clock under -icount shift=0 "
                   "(1 instruction = 1 ns of virtual time)")


@dataclass(kw_only=True)
class PilStack(Record):
    """The step's stack: painted and measured on the target, and as -fstack-usage states it."""

    painted_max_bytes: int
    fstack_usage_step_bytes: int | None
    fstack_usage: list[dict]


@dataclass(kw_only=True)
class PilTarget(Record):
    """One target's result in pil.json (docs/schemas/pil.schema.json, $defs/target)."""

    target: str
    machine: str  # the QEMU board
    fpu: str
    cpu_flags: list[str]
    compile: list[str]
    c_dir: str
    prefix: str
    precision: str
    runs: int  # 0: open loop on given vectors
    range: str | None
    seed: int
    max_time_s: float | None
    scenario: str | None
    scenario_hash: str | None
    calls: int
    probe_calls: int
    closed_loop_calls: int
    mismatches: int  # calls whose output differs from the host build's
    mismatch_examples: list
    status_counts: dict[str, int]
    probe_status_counts: dict[str, int]
    closed_loop: dict | None  # _compare_with_sil
    instructions_per_call: dict[str, Any]  # count_summary of a full evaluation's calls
    cycles_estimate: dict | None
    instructions_per_call_all_calls: dict[str, Any]
    multiply_adds_per_call: int | None  # the dense layers' multiply-adds (dense_multiply_adds)
    instructions_per_multiply_add: float | None  # median instructions per call / multiply_adds_per_call
    instruction_method: str = ("QEMU TCG plugin pil_icount_plugin.so: guest instructions executed from the "
                               "step function's first instruction to its return, on every call "
                               "(deterministic; QEMU is not cycle accurate)")
    systick_crosscheck: SystickCrosscheck
    stack: PilStack
    sizes_controller: dict[str, int]
    sizes_firmware: dict[str, int]
    clock_hz: float
    time_per_call_us_lower_bound: float | None
    time_note: str = ("worst closed-loop call at 1 instruction per cycle: a lower bound (no wait states, "
                      "FPU/divide latency or stalls)")
    checks: dict[str, bool]
    passed: bool = field(metadata=json_key("pass"))
    failed: list[str]
    timings_s: dict[str, float]


@dataclass(kw_only=True)
class PilRun(Record):
    """pil.json (`rpod pil --json`): every target's result (PilTarget, or with --rta rpod.sil.pil.with_rta's),
    the checks that failed (target.check), the per-target table, and the checks of the inputs."""

    targets: list[dict[str, Any]]
    passed: bool = field(metadata=json_key("pass"))
    failed: list[str]
    table_md: str
    c_dir_check: dict
    scenario_check: dict | None


# ------------------------------------------------------------------------------------------ run_pil
@dataclass
class TargetFlight:
    """What one QEMU session of run_pil produced: the firmware, the controller that served the calls (its
    call, mismatch and stack counters), the instructions of every call, the probes' statuses, and in closed
    loop the initial states, the horizon (s) and the simulated runs."""
    fw: Firmware
    ctrl: PilController
    counts: list[int]
    probe_status: np.ndarray
    n_probe: int
    x0: np.ndarray | None
    t_max: float | None
    res_pil: Any
    cycle_est: dict | None


def _fly_on_target(info: CInfo, host: CController, tgt: Target, sc: Scenario | None, vectors: np.ndarray | None,
                   runs: int, seed: int, range_name: str, max_time_s: float | None,
                   work_dir: str | os.PathLike | None, extra_cflags: tuple[str, ...],
                   timings: dict[str, float], say: Callable[[str], None]) -> TargetFlight:
    """Build the firmware, boot it under QEMU, send the probes (or `vectors`) and in closed loop fly the
    runs; the session is killed on any error. Build and PIL times go into `timings`."""
    closed = vectors is None
    with tempfile.TemporaryDirectory(prefix="rpod-pil-build-") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        t = time.perf_counter()
        fw = build_firmware(info, tgt, work / tgt.name, tuple(extra_cflags))
        plugin = build_plugin(work)
        timings["build_s"] = time.perf_counter() - t
        say(f"{tgt.name}: firmware {fw.elf.name} for {tgt.machine} ({', '.join(tgt.cpu_flags)}), "
            f"step called at {', '.join(hex(a) for a, _ in fw.call_sites)}")
        t = time.perf_counter()
        code = cycles.code_range(fw.elf, work / tgt.name / f"{info.prefix}.o")
        session = PilSession(fw, info, plugin, work / tgt.name, profile_range=code)
        try:
            ctrl = PilController(session, host)
            probes = probe_states(sc, seed) if closed and sc is not None else np.asarray(vectors)
            _, probe_status = ctrl.run(probes)
            n_probe = ctrl.calls
            x0, t_max, res_pil = None, None, None
            if closed and sc is not None:
                x0 = initial_states(sc, range_name, runs, seed)
                t_max = sc.test_episode_s if max_time_s is None else float(max_time_s)
                res_pil = simulate(ctrl, x0, sc, t_max)
        except BaseException:
            session.close(kill=True)
            raise
        counts = session.close()
        timings["pil_s"] = time.perf_counter() - t
        assert session.profile_path is not None
        profile = cycles.read_profile(session.profile_path)
        cycle_est = cycles.estimate(fw.elf, code, profile, ctrl.calls, tgt.name, float(np.mean(counts))) \
            if counts else None
    return TargetFlight(fw, ctrl, counts, probe_status, n_probe, x0, t_max, res_pil, cycle_est)


def _check_calls(ctrl: PilController, counts_a: np.ndarray, ns_per_tick: float) -> tuple[dict[str, bool], float | None]:
    """The per-call checks (bit identity, every call counted, SysTick agrees with the plugin's count) and
    the largest SysTick deviation in instructions (None when calls went uncounted)."""
    ticks = np.concatenate(ctrl.ticks) if ctrl.ticks else np.zeros(0, np.int64)
    checks: dict[str, bool] = {}
    checks["bit_identical"] = ctrl.mismatches == 0
    checks["every_call_counted"] = len(counts_a) == ctrl.calls
    tick_dev = None
    if checks["every_call_counted"] and len(counts_a):
        tick_dev = float(np.max(np.abs(ticks * ns_per_tick - counts_a)))
        # one tick of quantisation plus the few instructions between the two SysTick reads besides the step
        checks["systick_agrees"] = tick_dev <= ns_per_tick + SYSTICK_SLACK_INSTR
    return checks, tick_dev


def _compare_with_sil(res_pil: Any, res_sil: Any, checks: dict[str, bool]) -> dict:
    """The closed-loop comparison of PIL with SIL (outcomes, lengths, states); its checks go into `checks`."""
    mism = (res_pil.docked != res_sil.docked) | (res_pil.collided != res_sil.collided)
    checks["outcomes_match_sil"] = bool(mism.sum() == 0 and np.array_equal(res_pil.lengths, res_sil.lengths))
    both = np.isfinite(res_pil.states) & np.isfinite(res_sil.states)
    max_dev = float(np.max(np.abs(np.where(both, res_pil.states - res_sil.states, 0.0))))
    checks["trajectories_identical"] = max_dev == 0.0
    return {
        "docked_pil": int(res_pil.docked.sum()), "docked_sil": int(res_sil.docked.sum()),
        "collided_pil": int(res_pil.collided.sum()), "collided_sil": int(res_sil.collided.sum()),
        "outcome_mismatches": int(mism.sum()),
        "length_mismatches": int(np.sum(res_pil.lengths != res_sil.lengths)),
        "max_state_dev": max_dev,
    }


def _evaluation_counts(counts_a: np.ndarray, flight: TargetFlight, closed: bool) -> np.ndarray:
    """Instructions of a full evaluation: closed-loop calls, or (open loop) the calls with a valid status;
    every count when some call went uncounted."""
    if len(counts_a) != flight.ctrl.calls:
        return counts_a
    if closed:
        return counts_a[flight.n_probe:]
    return counts_a[np.asarray(flight.probe_status) >= 0]


def run_pil(c_dir: str | os.PathLike, target: str = "cortex-m7", runs: int = 20, seed: int = 2026,
            scenario: Scenario | None = None, work_dir: str | os.PathLike | None = None,
            max_time_s: float | None = None, range_name: str = "test",
            log: Callable[[str], None] | None = None, extra_cflags: tuple[str, ...] = (),
            vectors: np.ndarray | None = None) -> dict:
    """Fly `runs` docking runs with the controller in c_dir running on `target` under QEMU.

    With `vectors` (n, n_in) instead, no plant: those inputs only (open loop, for a controller that is not
    a docking policy; `runs` is ignored). extra_cflags go to the target compiler only (an experiment such
    as -ffp-contract=fast shows up as actions that differ from the host build)."""
    say = log or (lambda s: None)
    tgt: Target = get_target(target)
    closed = vectors is None
    if closed and runs <= 0:
        raise PilError(f"runs must be positive, got {runs}")
    if closed and scenario is None:
        raise PilError("closed-loop PIL needs the scenario the policy flies (pass scenario=)")
    sc = scenario
    try:
        info = inspect_dir(c_dir)
        host = CController(c_dir)
    except CBuildError as exc:
        raise PilError(str(exc)) from None
    timings: dict[str, float] = {}
    flight = _fly_on_target(info, host, tgt, sc, vectors, runs, seed, range_name, max_time_s, work_dir,
                            tuple(extra_cflags), timings, say)
    fw, ctrl, n_probe, t_max = flight.fw, flight.ctrl, flight.n_probe, flight.t_max
    say(f"{tgt.name}: {ctrl.calls} calls on the target in {timings['pil_s']:.1f} s, "
        f"{ctrl.mismatches} differing from the host build")
    t = time.perf_counter()
    res_sil = None
    if closed:
        if flight.x0 is None or sc is None or t_max is None:
            raise PilError("internal: a closed-loop flight without its initial states")
        res_sil = simulate(host, flight.x0, sc, t_max)
    timings["sil_s"] = time.perf_counter() - t

    counts_a = np.asarray(flight.counts, dtype=np.int64)
    ns_per_tick = 1e9 / tgt.board_clock_hz
    checks, tick_dev = _check_calls(ctrl, counts_a, ns_per_tick)
    closed_loop = _compare_with_sil(flight.res_pil, res_sil, checks) if closed else None
    instr = count_summary(_evaluation_counts(counts_a, flight, closed))
    instr_all = count_summary(counts_a)
    per_call_s = (instr["max"] / tgt.clock_hz) if instr["max"] is not None else None
    macs = dense_multiply_adds(info)
    return PilTarget(
        target=tgt.name, machine=tgt.machine, fpu=tgt.fpu, cpu_flags=list(tgt.cpu_flags),
        compile=fw.compile_flags, c_dir=str(info.c_dir), prefix=info.prefix, precision=info.precision,
        runs=int(runs) if closed else 0, range=range_name if closed else None, seed=int(seed),
        max_time_s=t_max,
        scenario=sc.name if sc else None, scenario_hash=sc.hash if sc else None,
        calls=int(ctrl.calls), probe_calls=int(n_probe), closed_loop_calls=int(ctrl.calls - n_probe),
        mismatches=int(ctrl.mismatches), mismatch_examples=ctrl.examples,
        status_counts={str(k): v for k, v in sorted(ctrl.status_counts.items())},
        probe_status_counts={str(int(k)): int(v) for k, v in zip(*np.unique(flight.probe_status, return_counts=True))},
        closed_loop=closed_loop,
        instructions_per_call=instr,
        cycles_estimate=flight.cycle_est,
        instructions_per_call_all_calls=instr_all,
        multiply_adds_per_call=macs,
        instructions_per_multiply_add=(instr["median"] / macs) if macs and instr["median"] is not None else None,
        systick_crosscheck=SystickCrosscheck(ns_per_tick=ns_per_tick, max_abs_dev_instructions=tick_dev),
        stack=PilStack(painted_max_bytes=int(ctrl.stack_max), fstack_usage_step_bytes=fw.step_static_stack,
                       fstack_usage=fw.stack_usage),
        sizes_controller=fw.sizes_controller, sizes_firmware=fw.sizes_firmware,
        clock_hz=tgt.clock_hz,
        time_per_call_us_lower_bound=per_call_s * 1e6 if per_call_s is not None else None,
        checks=checks, passed=all(checks.values()),
        failed=[k for k, v in checks.items() if not v],
        timings_s=timings,
    ).to_json()


# ------------------------------------------------------------------------------------------ report
def table_markdown(results: list[dict]) -> str:
    """One row per target: instructions, time at the stated clock, stack, sizes, bit identity."""
    head = ("| target (QEMU board) | instructions per call (min / median / max) | cycles per call, ESTIMATE "
            "(llvm-mca) | at clock, 1 instr/cycle (lower bound) | stack painted / -fstack-usage (B) | .text | "
            ".rodata | .data | .bss | calls bit-identical | runs docked PIL / SIL |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|")
    rows = [head]
    for r in results:
        i, s, z, cl = r["instructions_per_call"], r["stack"], r["sizes_controller"], r["closed_loop"]
        su = s["fstack_usage_step_bytes"]
        docked = f"{cl['docked_pil']} / {cl['docked_sil']} of {r['runs']}" if cl else "open loop only"
        est = r.get("cycles_estimate")
        cyc = f"~{est['cycles_per_call_estimate']:,} ({est['cpu']} model)" if est else "n/a"
        rows.append(
            f"| {r['target']} ({r['machine']}) | {i['min']:,} / {i['median']:,.0f} / {i['max']:,} | {cyc} | "
            f"{r['time_per_call_us_lower_bound']:.0f} us at {r['clock_hz'] / 1e6:.0f} MHz | "
            f"{s['painted_max_bytes']} / {su if su is not None else 'n/a'} | {z['.text']} | {z['.rodata']} | "
            f"{z['.data']} | {z['.bss']} | {r['calls'] - r['mismatches']} / {r['calls']} | "
            f"{docked} |")
    notes = [
        "",
        "Instructions: counted by a QEMU TCG plugin (c_runtime/targets/pil_icount_plugin.c) from the first "
        "instruction of the step function to its return, every call, closed-loop calls only; cross-checked "
        "with SysTick under `-icount shift=0`. QEMU is not cycle accurate: the time column assumes one "
        "instruction per cycle and is a lower bound. Sizes: the controller's object file "
        "(arm-none-eabi-size). Stack: painting below the caller's stack pointer (max over all calls) and the "
        "step's worst case from -fstack-usage: its frame plus the frames of the kernels kept out of line (on "
        "Cortex-M3 painting also sees the frames of libgcc's "
        "soft-float routines, which -fstack-usage of the controller's object does not).",
        "",
        "Cycles: an ESTIMATE, not a measurement: " + cycles.ASSUMPTIONS + " (sil/pil/cycles.py).",
    ]
    return "\n".join(rows + notes) + "\n"


def summary_lines(r: dict) -> list[str]:
    i, cl = r["instructions_per_call"], r["closed_loop"]
    ok = "PASS" if r["pass"] else "FAIL: " + ", ".join(r["failed"])
    loop = (f"docked PIL {cl['docked_pil']} / SIL {cl['docked_sil']} of {r['runs']}, "
            f"{cl['outcome_mismatches']} outcome mismatches, max state deviation {cl['max_state_dev']:.3g}; "
            if cl else "open loop only; ")
    return [f"{r['target']} ({r['machine']}): {r['calls']} calls, {r['mismatches']} differ from the host build; "
            f"{loop}"
            f"{i['median']:,.0f} instructions per call (max {i['max']:,}), "
            + (f"~{r['cycles_estimate']['cycles_per_call_estimate']:,} cycles per call ESTIMATED by llvm-mca "
               f"({r['cycles_estimate']['cpu']}, zero wait states), " if r.get("cycles_estimate") else "")
            + f">= {r['time_per_call_us_lower_bound']:.0f} us at {r['clock_hz'] / 1e6:.0f} MHz; "
            f"stack {r['stack']['painted_max_bytes']} B; {ok}"]
