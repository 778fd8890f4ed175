"""The simulated rig's finger solver in a process of its own, so that the rig's solve of a
control step runs on one core while the caller does other work on another (a pipelined run's
perception, `moecare_tasks.pipelined`)."""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import time
from multiprocessing.connection import Connection

import numpy as np

from moecare_tasks.moe.moe_model import SolveResult
from moecare_tasks.rigs.interfaces import RigFault
from moecare_tasks.rigs.sim.finger_solver import FingerSolver

CLOSE_WAIT_S = 2.0
"""How long `close()` waits for the process to end by itself before ending it, s."""


class SolverProcess:
    """A `FingerSolver` served by a forked process: `start()` sends the request and returns
    at once, `result()` waits for the answer. The process owns the solver's state from the
    fork on, so the answers are those the solver would give in this process, in order.

    Args:
        solver: the solver to serve (copied into the process by the fork; this process's
            copy is not used after).

    Attributes:
        last_solve: the last answer's convergence figures (`FingerSolver.last_solve`).
        cpu_time_s: the process's CPU time as of its last answer, s.
    """

    def __init__(self, solver: FingerSolver) -> None:
        context = multiprocessing.get_context("fork")
        self._connection, child_end = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(solver, child_end), name="moecare-finger-solver", daemon=True
        )
        self._process.start()
        child_end.close()
        self._waiting = False
        self.last_solve: dict[str, float | bool] = {}
        self.cpu_time_s = 0.0

    @property
    def alive(self) -> bool:
        """Whether the process still runs."""
        return self._process.is_alive()

    def start(self, T_base_moe: np.ndarray, tendon_m: np.ndarray) -> None:
        """Send a solve request (as `FingerSolver.start`); the answer to one that was never
        collected (a step cut short by Ctrl-C) is read and dropped first."""
        if self._waiting:
            self._receive()
        try:
            self._connection.send((np.asarray(T_base_moe, float), np.asarray(tendon_m, float)))
        except (BrokenPipeError, OSError) as exc:
            raise RigFault(f"the simulator's finger solver process has ended ({exc})") from exc
        self._waiting = True

    def result(self) -> SolveResult:
        """The answer to the last request (waits for it); the solver's error is raised here."""
        if not self._waiting:
            raise RuntimeError("result() without start()")
        result, self.last_solve = self._receive()
        return result

    def _receive(self) -> tuple[SolveResult, dict]:
        """The next answer (the process's CPU time kept from it)."""
        try:
            reply = self._connection.recv()
        except (EOFError, OSError) as exc:
            code = self._process.exitcode
            raise RigFault(
                f"the simulator's finger solver process has ended (exit code {code})"
            ) from exc
        self._waiting = False
        reply, self.cpu_time_s = reply
        if isinstance(reply, BaseException):
            raise reply
        return reply

    def close(self) -> None:
        """End the process (asked to; ended after `CLOSE_WAIT_S` if it does not)."""
        if self._connection.closed:
            return
        with contextlib.suppress(BrokenPipeError, OSError):
            self._connection.send(None)
        self._connection.close()
        self._process.join(CLOSE_WAIT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(CLOSE_WAIT_S)


def _serve(solver: FingerSolver, connection: Connection) -> None:
    """The process: answer each request with the solve and its figures, or the error, and
    the process's CPU time so far, until asked to stop or the parent's end closes. Ctrl-C is
    the parent's to handle: it closes this process when it has stopped the arm."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            reply: object = (solver.solve(*request), solver.last_solve)
        except Exception as exc:  # handed to the parent, which raises it in result()
            reply = exc
        try:
            connection.send((reply, time.process_time()))
        except (BrokenPipeError, OSError):
            return
        except Exception as exc:  # an error that does not pickle: its words instead
            connection.send((RuntimeError(f"{reply!r} ({exc})"), time.process_time()))
