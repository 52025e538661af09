"""The selection test that keeps the best policy: the paper's 128 edge cases, flown deterministically.

The test reads the policy and nothing else of the training state, and consumes no random numbers, so it
may run beside the training instead of inside it: `BackgroundTest` runs it in a second process (the
machine's second core, while the trainer keeps one thread on the first) and the trainer takes the results
in update order, so the selected policy is the one an in-process test (`InlineTest`) selects, bit for bit.
"""

from __future__ import annotations

import collections
import contextlib
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Protocol

import torch

from rpod.common.errors import RpodError
from rpod.control.reward import reward_terms, split_rewards
from rpod.dynamics.constraints import path_constraints_violated
from rpod.dynamics.plant import collided, docked, step
from rpod.scenario.config import Scenario, scenario_from_table
from rpod.train.networks import Actor, RunningNormalizer
from rpod.train.vec_env import edge_case_states

Evaluator = Callable[[Actor, RunningNormalizer], dict]


def selection_key(test: dict) -> tuple:
    """Best-policy order: most docks, then (ours) fewest collisions, then fewest runs violating a path
    constraint, then the higher score (paper: docks, then score; a policy may dock after clipping the LM or
    leaving the corridor, which the paper's order would not rank lower)."""
    return (test["docks"], -test.get("collided", 0), -test.get("violated", 0), test["score"])


def edge_case_evaluator(scenario: Scenario) -> Evaluator:
    """The paper's selection test: deterministic mean action on the 128 edge cases for a test episode."""
    x0 = edge_case_states(scenario)
    limit = torch.tensor(scenario.action_limit)

    @torch.no_grad()
    def evaluate(actor: Actor, obs_norm: RunningNormalizer) -> dict:
        sc = scenario
        x = x0.clone()
        n = x.shape[0]
        active = torch.ones(n, dtype=torch.bool)
        score = torch.zeros(n, dtype=torch.float64)
        hit = torch.zeros(n, dtype=torch.bool)
        violated = torch.zeros(n, dtype=torch.bool)  # a path constraint (speed, corridor, fov, plume) had h < 0
        for _ in range(sc.test_steps):
            idx = torch.nonzero(active).squeeze(1)
            if idx.numel() == 0:
                break
            xa = x[idx]
            u = actor(obs_norm.normalize(xa)).to(torch.float64).clamp(-1, 1) * limit
            xn = step(xa, u, sc.dt, sc)
            is_docked = docked(xn, sc)
            r1, r2 = split_rewards(reward_terms(xa, u, xn, sc, is_docked))
            score[idx] += r1 + r2
            hit[idx] |= collided(xn, sc)
            if sc.constraints is not None:
                violated[idx] |= path_constraints_violated(xa, u, xn, sc)
            x[idx] = xn
            active[idx[is_docked]] = False
        out = {"docks": int((~active).sum()), "score": float(score.mean()), "collided": int(hit.sum())}
        if sc.constraints is not None:
            out["violated"] = int(violated.sum())
        return out

    return evaluate


class SelectionTest(Protocol):
    """Where the trainer sends a policy to be tested: `submit` returns the test's result as a future."""

    def submit(self, actor: Actor, obs_norm: RunningNormalizer) -> Future: ...
    def close(self, wait: bool = True) -> None: ...


class InlineTest:
    """The test in the training process: the future is done when `submit` returns."""

    def __init__(self, evaluate: Evaluator) -> None:
        self.evaluate = evaluate

    def submit(self, actor: Actor, obs_norm: RunningNormalizer) -> Future:
        done: Future = Future()
        done.set_result(self.evaluate(actor, obs_norm))
        return done

    def close(self, wait: bool = True) -> None:
        pass


def build_policy(shape: tuple[int, int, list[int]], actor_state: dict,
                 norm_state: dict) -> tuple[Actor, RunningNormalizer]:
    """The actor and normaliser of copied states, as modules. Building an Actor draws initial weights:
    the global generator is put back after, so a trainer may call it without changing its random stream."""
    obs_dim, act_dim, hidden = shape
    with torch.random.fork_rng(devices=[]):
        actor = Actor(obs_dim, act_dim, hidden, init_log_std=0.0)
    actor.load_state_dict(actor_state)
    norm = RunningNormalizer(obs_dim)
    norm.load_state_dict(norm_state)
    return actor, norm


def _worker_main() -> None:
    """`python -m rpod.train.selection`: the worker of BackgroundTest. Reads pickled messages on stdin (first
    the scenario table, its path and the thread count, then one job per test) and answers each job on
    stdout with (True, result) or (False, the error); ends at end of input."""
    # a terminal's Ctrl-C reaches the whole process group: the trainer stops at an update boundary and ends
    # the worker itself, so the worker does not die first and fail the tests the trainer is taking
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # stdout carries the answers: nothing else may print there
    table, path, threads = pickle.load(inp)
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)  # as the trainer: the same arithmetic as an in-process test
    evaluate = edge_case_evaluator(scenario_from_table(table, path))
    while True:
        try:
            job = pickle.load(inp)
        except EOFError:
            return
        answer: tuple[bool, dict | str]  # (True, the evaluation) or (False, the worker's error message)
        try:
            answer = (True, evaluate(*build_policy(*job)))
        except Exception as exc:  # noqa: BLE001  (the trainer raises it, with the worker's message)
            answer = (False, f"{type(exc).__name__}: {exc}")
        pickle.dump(answer, out)
        out.flush()


class SelectionTestError(RpodError):
    """The background selection test failed or its worker process ended."""


class BackgroundTest:
    """The edge-case test of `scenario` in a worker process (`python -m rpod.train.selection`, a fresh
    interpreter: nothing of the caller's script is re-run in it). One worker, so results come back in
    submission order, each computed from a copy of the policy taken at `submit`."""

    def __init__(self, scenario: Scenario, threads: int = 1) -> None:
        self._start_message = (scenario.table, scenario.path, threads)
        self._proc: subprocess.Popen | None = None  # started by the first submit
        self._reader: threading.Thread | None = None
        self._waiting: collections.deque[Future] = collections.deque()
        self._lock = threading.Lock()

    def _start(self) -> None:
        self._proc = subprocess.Popen([sys.executable, "-m", "rpod.train.selection"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._send(self._start_message)
        self._reader = threading.Thread(target=self._read_answers, name="selection-test", daemon=True)
        self._reader.start()

    def _send(self, message: object) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        pickle.dump(message, self._proc.stdin)
        self._proc.stdin.flush()

    def _read_answers(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        while True:
            try:
                ok, value = pickle.load(self._proc.stdout)
            except (EOFError, pickle.UnpicklingError, OSError):
                break
            with self._lock:
                done = self._waiting.popleft()
            if ok:
                done.set_result(value)
            else:
                done.set_exception(SelectionTestError(f"selection test failed in its worker: {value}"))
        code = self._proc.wait()
        with self._lock:
            while self._waiting:
                self._waiting.popleft().set_exception(
                    SelectionTestError(f"the selection-test worker ended (exit code {code}) before answering"))

    def submit(self, actor: Actor, obs_norm: RunningNormalizer) -> Future:
        hidden = [m.out_features for m in actor.mean_net if isinstance(m, torch.nn.Linear)][:-1]
        state = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        job = ((actor.mean_net[0].in_features, actor.log_std.numel(), hidden), state, obs_norm.state_dict())
        answer: Future = Future()
        with self._lock:
            self._waiting.append(answer)
        try:
            if self._proc is None:
                self._start()
            self._send(job)
        except OSError as exc:  # the worker is gone: its exit code is reported by the reader
            raise SelectionTestError(f"the selection-test worker is not running: {exc}") from exc
        return answer

    def close(self, wait: bool = True) -> None:
        """End the worker: after the tests already sent are answered (none are dropped), or with
        `wait=False` at once (the unanswered ones then fail with SelectionTestError)."""
        if self._proc is None:
            return
        if not wait:
            self._proc.terminate()
        if self._proc.stdin is not None and not self._proc.stdin.closed:
            with contextlib.suppress(OSError):  # a terminated worker's pipe may be broken
                self._proc.stdin.close()
        if self._reader is not None:
            self._reader.join()
        self._proc = self._reader = None  # a later submit starts a new worker


def as_selection_test(evaluate: Evaluator | SelectionTest | None) -> SelectionTest | None:
    """A plain evaluator runs inline; a SelectionTest is used as it is."""
    if evaluate is None or hasattr(evaluate, "submit"):
        return evaluate  # type: ignore[return-value]
    return InlineTest(evaluate)


if __name__ == "__main__":
    _worker_main()
