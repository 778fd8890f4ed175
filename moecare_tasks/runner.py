"""Run a tree on a rig: tick at the configured rate, record, stop safely.

The runner owns the safety net around a tree: whatever ends the run (success, failure, a rig
fault, a time limit, Ctrl-C), the arm is stopped, the fingers are backed off from the subject
and the run folder keeps everything measured so far.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import py_trees
from py_trees.common import Status

from moecare_tasks.background import PipelinedWork, inline_submit
from moecare_tasks.config import AppConfig, dump_config, load_config
from moecare_tasks.errors import InputError, InputErrors
from moecare_tasks.evaluation import (
    error_picture,
    evaluate,
    evaluate_strokes,
    sleeve_figures,
    tangle_figures,
)
from moecare_tasks.observers import RunObserver
from moecare_tasks.report import ReportSheet
from moecare_tasks.rigs.interfaces import MotionRefused, Rig, RigFault, SimulatedRig
from moecare_tasks.run_folder import RunFolder, check_run_folder, clear_run_folder
from moecare_tasks.trajectory import FILE_NAME as TRAJECTORY_FILE
from moecare_tasks.trajectory import TrajectoryRecorder, current_phase
from moecare_tasks.tree_files import resolve_tree
from moecare_tasks.tree_language import TreeSpec, build_tree, dump_resolved, iter_skills, load_tree
from moecare_tasks.tree_nodes import Ensure
from moecare_tasks.tree_render import render_dot, render_png
from moecare_tasks.typed_yaml import parse_assignments
from moecare_tasks.wall_split import WallSplit
from moecare_tasks.wiring import make_perception, make_rig
from skills import keys
from skills.base import SkillContext
from skills.io import unclosed_probe_outcome
from skills.ways import backed_off

EXIT_SUCCESS, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
PROBE_OUTCOME_KEYS = (keys.PROBE_OK, keys.PROBE_FAILURE, keys.CONTACT_POINTS)
"""Blackboard keys that say how an open probe ended (skills.io.unclosed_probe_outcome)."""
RETRACT_TIMEOUT_S = 20.0
"""Longest rig time the safe retract after an interruption may take, s."""


def split_overrides(assignments: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    """`--set` items → (tree parameters, config keys): dotted keys are config keys."""
    pairs = parse_assignments(assignments)
    tree = {k: v for k, v in pairs.items() if "." not in k}
    config = {k: v for k, v in pairs.items() if "." in k}
    return tree, config


LIMITED_PARAMS = {
    "force_limit_n": ("force_ceiling_n", "N"),
    "press_force_n": ("force_ceiling_n", "N"),
    "speed_mps": ("speed_mps", "m/s"),
    "accel_mps2": ("accel_mps2", "m/s^2"),
    "max_age_s": ("sensor_max_age_s", "s"),
}
"""Skill parameters that may tighten, never loosen, a rig limit: parameter → (limit, unit)."""


def check_against_rig(spec: TreeSpec, config: AppConfig) -> None:
    """Refuse a tree that asks for more than the rig's safety limits allow.

    Raises:
        InputErrors: one error per offending skill parameter, at its line.
    """
    limits = config.rig.limits
    errors = []
    for node in iter_skills(spec):
        for param, (limit_name, unit) in LIMITED_PARAMS.items():
            if param in node.params and node.params[param] > getattr(limits, limit_name):
                errors.append(
                    InputError(
                        f"{node.skill} {param} = {node.params[param]} {unit} exceeds the rig's "
                        f"{limit_name} of {getattr(limits, limit_name)} {unit}",
                        node.mark,
                        "trees may tighten the rig's limits, never loosen them",
                    )
                )
    if errors:
        raise InputErrors(errors)


def check_references(config: AppConfig) -> None:
    """Load every file the config names, whichever rig runs (nothing is built that moves).

    Raises:
        InputError: a file is missing or not what its key needs (names the key).
    """
    subject = config.subject
    if subject.kind == "mesh":
        from moecare_tasks.sim.subjects import load_subject_mesh, mesh_arm_axis

        try:
            mesh = load_subject_mesh(subject.mesh)
            if subject.resolved_cover == "gown":
                mesh_arm_axis(mesh, subject.mesh)
        except InputError as exc:
            raise InputError(f"subject.mesh: {exc.message}", exc.mark, exc.hint) from None
    perception = config.perception
    if perception.backend == "moecare" and perception.contact == "dgcnn":
        from perception.contact_model import DEFAULT_CHECKPOINT
        from perception.dgcnn import load_checkpoint

        path = Path(perception.contact_model.checkpoint or DEFAULT_CHECKPOINT)
        key = "perception.contact_model.checkpoint"
        if not path.is_file():
            raise InputError(
                f"{key}: no checkpoint at {path}",
                hint="train one with `moecare train contact`, or leave the key empty for the "
                "shipped one",
            )
        try:
            load_checkpoint(path)
        except ValueError as exc:
            raise InputError(f"{key}: {exc}") from None
    if perception.backend == "moecare" and perception.contact_offset is not None:
        from moecare_tasks.contact_offset_file import load_contact_offset

        load_contact_offset(perception.contact_offset, config)
    if perception.backend == "moecare" and perception.template is not None:
        from moecare_tasks.template_calibration import load_template_calibration

        load_template_calibration(perception.template, config.moe)
    real = config.rig.real
    replay = config.rig.backend == "real" and real.camera_backend == "replay"
    if replay and not Path(real.replay_folder).is_dir():
        raise InputError(
            f"rig.real.replay_folder: no recording at {real.replay_folder}",
            hint="record one with `moecare record --out FOLDER`",
        )


def check_task(
    tree: str, config_path: str | Path | None = None, assignments: list[str] | None = None
) -> tuple[TreeSpec, AppConfig]:
    """Load and validate a tree, its config with the overrides, every file they name and the
    tree's limits against the rig's; builds nothing (`moecare run TREE --check`).

    Raises:
        InputError: the first problem found (or all of a tree's, together).
    """
    tree_overrides, config_overrides = split_overrides(assignments or [])
    spec = load_tree(resolve_tree(tree), tree_overrides)
    config = load_config(config_path or spec.config, config_overrides)
    check_against_rig(spec, config)
    check_references(config)
    return spec, config


@contextlib.contextmanager
def deferred_interrupts(on_interrupt: Callable[[], None]) -> Iterator[None]:
    """Within the block, Ctrl-C (SIGINT) calls `on_interrupt` instead of raising
    KeyboardInterrupt, so that the clean-up it would cut short (the retract, the final
    metrics) finishes. Only the main thread receives signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda signum, frame: on_interrupt())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclass
class RunOutcome:
    """What a run ended with."""

    status: str
    exit_code: int
    folder: Path
    metrics: dict[str, Any]


class StatusLog:
    """Logs every change of a behaviour's status after each tick."""

    def __init__(self, folder: RunFolder):
        self.folder = folder
        self.last: dict[Any, Status] = {}
        self.cause = ""
        """Why a failed run failed ('node: message'): the latest failure with a message, of a
        skill or a node that fails on its own (a timeout); an `ensure` passes its child's on."""

    def __call__(self, tree: py_trees.trees.BehaviourTree) -> None:
        for behaviour in tree.root.iterate():
            if self.last.get(behaviour.id) != behaviour.status:
                self.last[behaviour.id] = behaviour.status
                failed = behaviour.status == Status.FAILURE and behaviour.feedback_message
                if failed and not isinstance(behaviour, Ensure):
                    self.cause = f"{behaviour.name}: {behaviour.feedback_message}"
                self.folder.event(
                    "status",
                    node=behaviour.name,
                    status=behaviour.status.value,
                    feedback=behaviour.feedback_message,
                )


def safe_retract(
    rig: Rig,
    standoff: np.ndarray | None,
    dt_s: float,
    step: Callable[[], None] | None = None,
    abort: Callable[[], bool] = lambda: False,
) -> str:
    """Stop the arm and back off: to the probe's stand-off if known and reachable, else the
    first the arm accepts of 3 cm (or half as far) up the tool axis or level against it
    (`skills.ways.backed_off`).

    Args:
        step: advances the rig one control period (default `rig.step(dt_s)`).
        abort: polled every period; True stops the arm where it is (a second Ctrl-C).
    """
    rig.arm.stop()
    here = rig.arm.state().T_base_tcp
    ways = ([] if standoff is None else [np.asarray(standoff, float)]) + backed_off(here, 0.03)
    goal = next((T for T in ways if rig.arm.can_reach(T)), None)
    if goal is None:
        return "retract refused: the arm refuses the stand-off and every back-off"
    try:
        rig.arm.move_linear(goal, min(0.02, rig.limits.speed_mps), min(0.2, rig.limits.accel_mps2))
    except MotionRefused as exc:
        return f"retract refused: {exc}"
    deadline = rig.clock.now() + RETRACT_TIMEOUT_S
    while rig.arm.state().moving and rig.clock.now() < deadline:
        if abort():
            rig.arm.stop()
            return "stopped: interrupted again during the retract"
        (step or (lambda: rig.step(dt_s)))()
    rig.arm.stop()
    return "retracted"


class Session:
    """One run, prepared: config and tree validated, rig, perception and tree built.

    `run()` ticks it to the end; tests may instead call `tick()` and `step()` themselves and
    `finish()` at the end. `observers` (a recording, a progress bar) are told of the start,
    every step and the end; the report sheet (`report.png`) is always one of them.

    Raises:
        InputError: the tree, config or an override is invalid (nothing has been built, so
            nothing has moved).
    """

    def __init__(
        self,
        tree: str,
        config_path: str | Path | None = None,
        assignments: list[str] | None = None,
        out_dir: str | Path | None = None,
        progress: Callable[[str], None] | None = None,
        observers: Sequence[RunObserver] = (),
        overwrite: bool = False,
    ):
        self.spec, self.config = spec, config = check_task(tree, config_path, assignments)
        if out_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
            out_dir = config.run.out_root / f"{spec.name}-{stamp}"
        check_run_folder(Path(out_dir), overwrite)
        if overwrite:
            clear_run_folder(Path(out_dir))

        py_trees.blackboard.Blackboard.clear()
        self.rig = rig = make_rig(config)
        self.wall_split = WallSplit()
        self.wall_split.label = "start"  # the first tick, before the rig has stepped
        self.rig_time_by_phase: dict[str, float] = {}
        self.step_phase = "start"  # the phase of the last control step (`phase` then)
        show = progress if config.run.progress else None
        n_planned = spec.parameters.get("n_probes")
        self.folder = folder = RunFolder(
            Path(out_dir),
            spec.name,
            rig.clock.now,
            n_planned,
            show,
            # With a simulated rig's solver process, its CPU time too.
            cpu_clock=lambda: time.process_time() + rig.helper_cpu_s,
            wall_split=self._wall_split_metrics,
        )
        folder.write_text("tree.yaml", dump_resolved(spec))
        folder.write_text("config.yaml", dump_config(config, str(config_path or spec.config or "")))
        folder.write_text("tree.dot", render_dot(spec))
        try:
            render_png(spec, folder.path / "tree.png")
        except RuntimeError as exc:
            folder.event("picture_skipped", reason=str(exc))

        background = config.run.background
        self.executor = ThreadPoolExecutor(max_workers=1) if background == "thread" else None
        self.pipelined_work = (
            PipelinedWork(config.run.pipeline_latency_steps) if background == "pipelined" else None
        )
        if self.executor:
            submit = self.executor.submit
        else:
            submit = self.pipelined_work.submit if self.pipelined_work else inline_submit
        self.context = SkillContext(
            rig=rig,
            perception=make_perception(config, rig),
            recorder=folder,
            submit=submit,
            T_tcp_moe=config.rig.mount.T_tcp_moe,
            finger_length_m=config.rig.mount.finger_length_m,
            home_T_base_tcp=config.rig.home_T_base_tcp,
        )
        self.tree = py_trees.trees.BehaviourTree(build_tree(spec, self.context))
        self.status_log = StatusLog(folder)
        self.tree.add_post_tick_handler(self.status_log)
        self.tree.setup(timeout=15.0)
        self.watcher = py_trees.blackboard.Client(name="runner")
        watched = (keys.PROBE_STANDOFF, keys.CONTACT_FORCE, keys.SHAPE, keys.ON_SUBJECT)
        for key in (*watched, *PROBE_OUTCOME_KEYS):
            self.watcher.register_key(key, access=py_trees.common.Access.READ)
        self.interrupts_in_cleanup = 0
        self.dt_s = 1.0 / config.rig.tick_hz
        self.readings_every = max(1, round(config.rig.tick_hz / 10))
        self.ticks = 0
        self.safety_logged = 0
        self.retracting_safely = False
        self.trajectory = TrajectoryRecorder(folder.path / TRAJECTORY_FILE)
        self.observers: list[RunObserver] = [ReportSheet(), self.trajectory, *observers]
        for observer in self.observers:
            observer.started(self)

    def _wall_split_metrics(self, wall_s: float) -> dict[str, Any]:
        by_phase = self.wall_split.labelled()
        wall = {phase: sum(parts.values()) for phase, parts in by_phase.items()}
        factors = {
            phase: round(self.rig_time_by_phase[phase] / spent, 3)
            for phase, spent in wall.items()
            if phase in self.rig_time_by_phase and spent > 0
        }
        return {
            "wall_split_s": self.wall_split.with_rest(wall_s),
            "wall_split_by_phase_s": by_phase,
            "real_time_factor_by_phase": factors,
        }

    def phase(self) -> str:
        """What the arm is doing (the trajectory's phase): retract while the run backs off
        safely, else the running skill's (`current_phase`)."""
        return "retract" if self.retracting_safely else current_phase(self.tree.root)

    def watched(self, key: str) -> Any:
        """The runner's view of a blackboard key it watches (None while unset)."""
        return self.watcher.get(key) if self.watcher.exists(key) else None

    def node(self, name: str) -> py_trees.behaviour.Behaviour:
        """The first behaviour called `name` (for tests and tools)."""
        return next(b for b in self.tree.root.iterate() if b.name == name)

    def tick(self) -> Status:
        """Tick the tree once; returns the root's status."""
        with self.wall_split.timing("tree_ticks"):
            self.tree.tick()
        return self.tree.root.status

    def preempt(self) -> None:
        """Stop every running behaviour (their terminate() stops the motion they started)."""
        self.tree.root.stop(Status.INVALID)

    def step(self) -> None:
        """Advance the rig one control period; log its safety stops and, now and then, a reading."""
        self.step_phase = phase = self.phase()
        self.wall_split.label = phase
        self.rig_time_by_phase[phase] = self.rig_time_by_phase.get(phase, 0.0) + self.dt_s
        work = self.pipelined_work
        beside = self.wall_split.timed("background_work", work.run) if work else None
        with self.wall_split.timing("rig_steps"):
            self.rig.step(self.dt_s, beside)
        events = self.rig.safety_events
        for message in events[self.safety_logged :]:
            self.folder.event("rig_safety_stop", message=message)
        self.safety_logged = len(events)
        self.observe_force()
        self.ticks += 1
        if self.ticks % self.readings_every == 0:
            state, wrench = self.rig.arm.state(), self.rig.arm.wrench()
            self.folder.event("reading", tcp_m=state.T_base_tcp[:3, 3], force_n=wrench.force_n)
        for observer in self.observers:
            observer.ticked(self)

    def observe_force(self) -> None:
        """Record the contact force the rig measures, whatever the tree does: the wrist
        sensor's, or the fingers' deformation estimate when it is larger (the run's and the open
        probe's max_force_n)."""
        force_n = self.rig.arm.wrench().force_magnitude_n
        estimate = self.watched(keys.CONTACT_FORCE)
        if estimate is not None:
            force_n = max(force_n, float(np.linalg.norm(estimate[0])))
        self.folder.observe_force(force_n)

    def run(
        self, max_ticks: int | None = None, after_tick: Callable[[], None] | None = None
    ) -> RunOutcome:
        """Tick until the tree ends, the time limit passes, the rig faults or Ctrl-C (or, for
        tests, `max_ticks` ticks have run: status interrupted); `after_tick` runs after each
        tick."""
        status, message = "failure", ""
        ticks = 0
        try:
            while True:
                root_status = self.tick()
                ticks += 1
                if after_tick is not None:
                    after_tick()
                if root_status in (Status.SUCCESS, Status.FAILURE):
                    status = "success" if root_status == Status.SUCCESS else "failure"
                    message = self.tree.root.feedback_message
                    if status == "failure":
                        message = self.status_log.cause or message
                    break
                if self.rig.clock.now() >= self.config.run.max_duration_s:
                    limit = self.config.run.max_duration_s
                    status, message = "timeout", f"stopped after {limit} s of rig time"
                    break
                if max_ticks is not None and ticks >= max_ticks:
                    status, message = "interrupted", f"stopped after {max_ticks} ticks"
                    break
                self.step()
        except KeyboardInterrupt:
            status, message = "interrupted", "interrupted by the operator"
        except RigFault as exc:
            status, message = "fault", str(exc)
        finally:
            outcome = self.finish(status, message)
        return outcome

    def evaluate(self) -> None:
        """On a simulated rig, score the run against its ground truth (metrics + picture)."""
        if not isinstance(self.rig, SimulatedRig):
            return
        ground_truth = self.rig.ground_truth
        folder = self.folder
        contacts = np.vstack(folder.contacts) if folder.contacts else np.zeros((0, 3))
        for key, value in sleeve_figures(getattr(self.rig, "sleeve", None)).items():
            folder.set_result(key, value)
        for key, value in tangle_figures(getattr(self.rig, "tangles", None)).items():
            folder.set_result(key, value)
        try:
            for key, value in evaluate(ground_truth, folder.reconstruction, contacts).items():
                folder.set_result(key, value)
            strokes = folder.metrics.get("strokes", [])
            if strokes:
                truth = evaluate_strokes(ground_truth, strokes, strokes[0]["force_n"])
                for key, value in truth.items():
                    folder.set_result(key, value)
            if folder.reconstruction is not None:
                error_picture(
                    ground_truth, folder.reconstruction, folder.path / "surface_error.png"
                )
        except (ValueError, RuntimeError) as exc:
            folder.event("evaluation_failed", error=str(exc))

    def finish(self, status: str, message: str = "") -> RunOutcome:
        """Stop the arm, retract if the tree did not end by itself, write the final metrics.

        Ctrl-C meanwhile does not cut this short: it stops the retract where it is, and the
        final metrics are written all the same."""
        with deferred_interrupts(self._interrupted_in_cleanup):
            return self._finish(status, message)

    def _interrupted_in_cleanup(self) -> None:
        self.interrupts_in_cleanup += 1

    def _finish(self, status: str, message: str) -> RunOutcome:
        rig = self.rig
        rig.arm.stop()
        ended_by_itself = status in ("success", "failure")
        if ended_by_itself:  # a probe it left open ends as the tree left it
            self.folder.end_probe(*unclosed_probe_outcome(self.watched))
        else:
            self.preempt()
        # Cut short, or ended with the fingers maybe still on the subject (its last
        # retract refused): back off.
        on_subject = self.watched(keys.ON_SUBJECT)
        if not ended_by_itself or on_subject:
            standoff = self.watched(keys.PROBE_STANDOFF)
            self.retracting_safely = True
            try:
                outcome = safe_retract(
                    rig, standoff, self.dt_s, self.step, lambda: self.interrupts_in_cleanup > 0
                )
                self.folder.event("safe_retract", outcome=outcome, reason=on_subject or status)
            except (RigFault, KeyboardInterrupt) as exc:
                rig.arm.stop()
                self.folder.event("safe_retract", outcome=f"aborted: {exc}")
        self.tree.shutdown()
        self.evaluate()
        if self.executor:
            self.executor.shutdown(wait=False, cancel_futures=True)
        if self.pipelined_work:
            self.pipelined_work.cancel()
        if self.interrupts_in_cleanup:
            self.folder.event("interrupted_in_cleanup", times=self.interrupts_in_cleanup)
        metrics = self.folder.finish(status, message)
        try:
            for observer in self.observers:
                observer.finished(self)
        finally:
            rig.close()
        exit_code = EXIT_SUCCESS if status == "success" else EXIT_FAILURE
        return RunOutcome(status, exit_code, self.folder.path, metrics)


def run_task(
    tree: str,
    config_path: str | Path | None = None,
    assignments: list[str] | None = None,
    out_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    observers: Sequence[RunObserver] = (),
    overwrite: bool = False,
) -> RunOutcome:
    """Load, validate and run a tree; write its run folder (`overwrite`: replace a run there).

    Raises:
        InputError: the tree, config, an override or the run folder is invalid (nothing has
            moved).
    """
    return Session(tree, config_path, assignments, out_dir, progress, observers, overwrite).run()


def print_progress(line: str) -> None:
    """Progress to stderr, so stdout stays for results."""
    print(line, file=sys.stderr, flush=True)


__all__ = [
    "EXIT_BAD_INPUT",
    "RunOutcome",
    "Session",
    "check_task",
    "print_progress",
    "resolve_tree",
    "run_task",
]
