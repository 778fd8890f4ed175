"""The run's trajectory: one row per control step of what the arm did and what the rig read.

`TrajectoryRecorder` is a run observer that writes `trajectory.npz` into the run folder
(atomically, every `flush_every_s` of rig time and at the end, so an interrupted run keeps
its rows). The arrays, all in the base frame, loadable with `numpy.load` without pickle:

- `t_s` (T,): the rig clock, s.
- `phase` (T,) str: what the arm is doing, the running skill's phase (`travel`, `approach`,
  `press`, `stroke`, `pat`, `dress`, `retract`, ...); `idle` when none.
- `T_base_tcp` (T, 4, 4): the TCP pose.
- `fingertips_base_m` (T, 2, 3): both fingertips of the latest fitted finger shape, carried
  at this step's TCP pose (NaN before the first fit), m.
- `force_wrist_n` (T, 3): the wrist sensor's force, N.
- `force_deformation_n` (T, 3): the force estimated from the fingers' deformation, N; NaN
  where no estimate is fresh.

On a simulated rig the truth is kept apart in its own arrays: `fingertips_true_base_m`
(T, 2, 3), `force_true_n` (T, 3), the true contact force on the tool, and
`force_true_normal_n` (T, 3), its normal part (friction and the hair's tangles left out; the
whole force where the simulator does not tell them apart).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees
from py_trees.common import Status

from moecare_tasks.rigs.interfaces import SimulatedRig
from moecare_tasks.run_folder import write_atomic
from perception import poses
from skills import keys

if TYPE_CHECKING:
    from moecare_tasks.runner import Session

FILE_NAME = "trajectory.npz"
IDLE = "idle"
FRESH_FORCE_S = 0.2
"""A deformation-force estimate older than this (rig time) is not this step's, s."""


def current_phase(root: py_trees.behaviour.Behaviour) -> str:
    """The phase of the first running behaviour that declares one (`Skill.phase()`), or idle."""
    for node in root.iterate():
        phase = getattr(node, "phase", None)
        if node.status == Status.RUNNING and callable(phase):
            value = phase()
            if value is not None:
                return value
    return IDLE


def fingertip_ids(vertices_m: np.ndarray) -> np.ndarray:
    """The tip vertex of each finger, (2,): the highest along the MOE's z axis in each half of
    the vertices (finger 0's come first); a shape of one vertex gives it for both."""
    half = len(vertices_m) // 2
    if half == 0:
        return np.zeros(2, int)
    return np.array([np.argmax(vertices_m[:half, 2]), half + np.argmax(vertices_m[half:, 2])])


class TrajectoryRecorder:
    """Collects one row per control step and writes `trajectory.npz` (see the module docstring).

    Args:
        path: where the file goes.
        flush_every_s: rewrite the file after this much rig time, s.
    """

    def __init__(self, path: Path, flush_every_s: float = 10.0):
        self.path = path
        self.flush_every_s = flush_every_s
        self.rows: dict[str, list[Any]] = {}
        self._tip_ids: np.ndarray | None = None
        self._flushed_s = 0.0

    def started(self, session: Session) -> None:
        self._record(session, session.phase())

    def ticked(self, session: Session) -> None:
        self._record(session, session.step_phase)
        now = session.rig.clock.now()
        if now - self._flushed_s >= self.flush_every_s:
            self.write()
            self._flushed_s = now

    def finished(self, session: Session) -> None:
        self.write()

    def arrays(self) -> dict[str, np.ndarray]:
        """The rows so far as arrays (see the module docstring)."""
        return {name: np.asarray(values) for name, values in self.rows.items()}

    def write(self) -> None:
        """Write the rows so far to `path`, atomically."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **self.arrays())
        write_atomic(self.path, buffer.getvalue())

    def _append(self, name: str, value: Any) -> None:
        self.rows.setdefault(name, []).append(value)

    def _record(self, session: Session, phase: str) -> None:
        rig = session.rig
        now = rig.clock.now()
        state, wrench = rig.arm.state(), rig.arm.wrench()
        self._append("t_s", now)
        self._append("phase", phase)
        self._append("T_base_tcp", state.T_base_tcp.copy())
        self._append("fingertips_base_m", self._fitted_tips(session, state.T_base_tcp))
        self._append("force_wrist_n", np.asarray(wrench.force_n, float).copy())
        estimate = session.watched(keys.CONTACT_FORCE)
        fresh = estimate is not None and now - estimate[1] <= FRESH_FORCE_S
        force = np.asarray(estimate[0], float) if fresh else np.full(3, np.nan)
        self._append("force_deformation_n", force)
        if isinstance(rig, SimulatedRig):
            tool = rig.ground_truth.tool
            tips = np.full((2, 3), np.nan) if tool is None else tool.fingertips_base_m
            force = np.full(3, np.nan) if tool is None else tool.force_n
            normal = force if tool is None or tool.normal_force_n is None else tool.normal_force_n
            self._append("fingertips_true_base_m", np.asarray(tips, float).copy())
            self._append("force_true_n", np.asarray(force, float).copy())
            self._append("force_true_normal_n", np.asarray(normal, float).copy())

    def _fitted_tips(self, session: Session, T_base_tcp: np.ndarray) -> np.ndarray:
        shape = session.watched(keys.SHAPE)
        if shape is None:
            return np.full((2, 3), np.nan)
        if self._tip_ids is None or self._tip_ids.max() >= len(shape.vertices_moe_m):
            self._tip_ids = fingertip_ids(shape.vertices_moe_m)
        tips_moe = shape.vertices_moe_m[self._tip_ids]
        return poses.apply(T_base_tcp @ session.context.T_tcp_moe, tips_moe)
