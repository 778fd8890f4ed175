"""`moecare bench solver`: the simulated rig's finger solves on a fixed workload.

A task runs once on the simulated rig (as `moecare run` runs it with the same overrides:
pipelined by default) with every finger solve the rig asks for logged (`SimRig.solve_log`:
the MOE's pose and tendons, and the fingertips it gave). The log is then replayed in this
process on one thread through a fresh inline rig's solver, with the run's config ("ours": it
must give the run's fingertips bit for bit, which the bench checks) and with a peer config
(the run's config and `against` overrides, by default scipy's sparse LU for every linear
solve: the solver's reference path). The two replays solve the same requests one after the
other, so their ratio is the speed-up; the peer's fingertips are compared with the run's (how
far the other settings move them).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from moecare_tasks.errors import InputError

if TYPE_CHECKING:
    from moecare_tasks.runner import Session

DEFAULT_AGAINST = ("moe.newton.linear_solver=splu",)
"""The peer's overrides: the reference linear solver."""


@dataclass(frozen=True)
class SolverBenchConfig:
    """What the bench runs and replays.

    Attributes:
        tree: the task whose run is logged.
        assignments: `--set` overrides of the run (tree parameters and config).
        against: the peer's overrides, on top of `assignments`.
    """

    tree: str = "haircare"
    assignments: tuple[str, ...] = ("n_probes=3", "max_strokes=1")
    against: tuple[str, ...] = DEFAULT_AGAINST


class _SolveLogger:
    """A run observer that switches the simulated rig's solve log on."""

    def __init__(self) -> None:
        self.log: list | None = None

    def started(self, session: Session) -> None:
        if not hasattr(session.rig, "solve_log"):
            raise InputError(
                "bench solver replays the simulated rig's finger solves; this run has none",
                hint="run it on the simulated rig (rig.backend: sim, the default)",
            )
        self.log = session.rig.solve_log = []

    def ticked(self, session: Session) -> None:
        pass

    def finished(self, session: Session) -> None:
        pass


def record_solves(tree: str, assignments: Sequence[str]) -> list:
    """Run `tree` with `assignments` (its run folder in a temporary directory) and return the
    finger solves its rig asked for (`SolveRequest`s)."""
    from moecare_tasks.runner import run_task

    logger = _SolveLogger()
    with tempfile.TemporaryDirectory() as folder:
        run_task(tree, None, list(assignments), f"{folder}/run", observers=[logger])
    return logger.log or []


def replay(tree: str, assignments: Sequence[str], requests: Sequence) -> dict:
    """The requests solved in turn by a fresh inline rig's solver built from `tree`'s config
    with `assignments`: wall and CPU time, per request (ms), Newton iterations, converged
    solves and the largest fingertip distance from the logged ones (mm)."""
    from moecare_tasks.runner import check_task
    from moecare_tasks.wiring import make_rig

    config = check_task(tree, None, [*assignments, "run.background=inline"])[1]
    rig = make_rig(config)
    try:
        solver, tip_ids = rig.solver, rig.fingertip_ids
        per_request, iterations, converged, deviation = [], 0, 0, 0.0
        start, start_cpu = time.perf_counter(), time.process_time()
        for request in requests:
            began = time.perf_counter()
            result = solver.solve(request.T_base_moe, request.tendon_m)
            per_request.append(time.perf_counter() - began)
            iterations += int(solver.last_solve.get("iterations", 0))
            converged += bool(solver.last_solve.get("converged", True))
            tips = result.surface_m[tip_ids]
            deviation = max(deviation, float(np.abs(tips - request.fingertips_moe_m).max()))
        seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - start_cpu
    finally:
        rig.close()
    ms = 1e3 * np.asarray(per_request)
    return {
        "requests": len(requests),
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "ms_median": float(np.median(ms)) if len(ms) else 0.0,
        "ms_p95": float(np.percentile(ms, 95)) if len(ms) else 0.0,
        "newton_iterations": iterations,
        "converged": converged,
        "max_tip_deviation_mm": 1e3 * deviation,
    }


def run_solver_bench(
    config: SolverBenchConfig = SolverBenchConfig(),
    progress: Callable[[str], None] | None = None,
    requests: Sequence | None = None,
) -> list[dict]:
    """Log a run's solves (or take `requests`, a log of a run with `config`), replay them with
    the run's config and the peer's; one row each, with the speed-up of ours over the peer
    (CPU time)."""
    say = progress or (lambda line: None)
    if requests is None:
        say(f"running {config.tree} with {' '.join(config.assignments) or 'no overrides'}")
        requests = record_solves(config.tree, config.assignments)
    rows = []
    for path, extra in (("ours", ()), ("peer: " + " ".join(config.against), config.against)):
        say(f"replaying {len(requests)} solves, {path}")
        row = {"path": path, **replay(config.tree, [*config.assignments, *extra], requests)}
        row["identical_to_run"] = row["max_tip_deviation_mm"] == 0.0
        rows.append(row)
    ours, peer = rows
    ours["speedup_vs_peer"] = peer["cpu_seconds"] / max(ours["cpu_seconds"], 1e-9)
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a text table."""
    head = (
        f"{'path':40s} {'solves':>6s} {'CPU s':>7s} {'ms p50':>7s} {'ms p95':>7s} "
        f"{'Newton':>7s} {'tips off, mm':>12s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['path'][:40]:40s} {r['requests']:6d} {r['cpu_seconds']:7.1f} "
            f"{r['ms_median']:7.2f} {r['ms_p95']:7.2f} {r['newton_iterations']:7d} "
            f"{r['max_tip_deviation_mm']:12.2e}"
        )
    ours = rows[0]
    lines.append(f"ours against the peer: {ours['speedup_vs_peer']:.2f}x less CPU time")
    return "\n".join(lines)


def goals(rows: list[dict]) -> dict[str, bool]:
    """The solver goal (`goals.GOALS['solver.replay_deviation']`): the replay with the run's
    config gives the run's fingertips bit for bit, so the workload timed is the run's."""
    from moecare_tasks.benches.goals import GOALS

    goal = GOALS["solver.replay_deviation"]
    return {"replay identical to the run": goal.met(rows[0]["max_tip_deviation_mm"])}
