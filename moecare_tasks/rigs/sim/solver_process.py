"""The simulated rig's finger solver in a process of its own, so that the rig's solve of a
control step runs on one core while the caller does other work on another (a pipelined run's
perception, `moecare_tasks.background`)."""

from __future__ import annotations

import numpy as np

from moecare_tasks.moe.moe_model import SolveResult
from moecare_tasks.rigs.sim.finger_solver import FingerSolver
from moecare_tasks.rigs.sim.forked_server import ForkedServer


class SolverProcess:
    """A `FingerSolver` served by a forked process (`ForkedServer`), with the solver's
    interface: `start()` sends the request, `result()` waits for the answer. The answers are
    those the solver would give in this process, in order.

    Args:
        solver: the solver to serve (copied into the process by the fork; this process's
            copy is not used after).

    Attributes:
        last_solve: the last answer's convergence figures (`FingerSolver.last_solve`).
    """

    def __init__(self, solver: FingerSolver) -> None:
        def solve(request: tuple[np.ndarray, np.ndarray]) -> tuple[SolveResult, dict, float]:
            return solver.solve(*request), solver.last_solve, solver.helper_cpu_s

        self._server = ForkedServer(solve, "finger solver")
        self.last_solve: dict[str, float | bool] = {}
        self._helper_cpu_s = 0.0

    @property
    def alive(self) -> bool:
        return self._server.alive

    @property
    def cpu_time_s(self) -> float:
        """The process's CPU time as of its last answer, with its press executor's, s."""
        return self._server.cpu_time_s + self._helper_cpu_s

    def start(self, T_base_moe: np.ndarray, tendon_m: np.ndarray) -> None:
        """Send a solve request (as `FingerSolver.start`)."""
        self._server.start((np.asarray(T_base_moe, float), np.asarray(tendon_m, float)))

    def result(self) -> SolveResult:
        """The answer to the last request (waits for it); the solver's error is raised here."""
        result, self.last_solve, self._helper_cpu_s = self._server.result()
        return result

    def close(self) -> None:
        self._server.close()
