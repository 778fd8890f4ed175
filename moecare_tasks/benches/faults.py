"""The fault campaign: inject faults at random moments into runs and check the safety promise.

Each injection runs the haircare tree on the mock rig (most of them) or the simulated rig
(with the mock perception, so that a run takes seconds), and injects one fault at a random
moment of the phase it belongs to. The faults enter below everything the application owns:
at the devices (the arm's wrench and state, the camera's frames, the servos' state), and, for
the device faults the real rig reports (a servo hardware error, a protective stop, a dropped
arm connection), as the real rig's `step` reports them: the arm stopped and RigFault raised
once (see moecare_tasks.rigs.real.RealRig.step). Ctrl-C is a real SIGINT to this process.

Per injection it checks the promise:

- stopped_same_tick: the arm got a stop command at the rig time the fault became visible (the
  control step or tick it first showed in; for a stale reading, the first tick past the
  sensor age limit; for NaN depth, the first corrupted frame's arrival);
- retracted: after the stop, a move backing away was commanded (where the rig still moves:
  not after a protective stop or a dropped connection);
- metrics_valid: metrics.json parses and ends in a final status, the log in `run_end`;
- no_move_after_stop: the first motion commanded after the stop (and, when the fault ended the
  run, every one) moves away along the tool axis, never further in.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from py_trees.common import Status

from moecare_tasks.benches.goals import GOALS
from moecare_tasks.config import REPO_ROOT
from moecare_tasks.rigs.interfaces import MotionRefused, RgbdFrame, RigFault, TendonState, Wrench

FAULTS = (
    "spike_approach",
    "spike_press",
    "spike_care",
    "stale_wrench",
    "stale_camera",
    "camera_nan",
    "servo_error",
    "protective_stop",
    "arm_dropped",
    "sigint_once",
    "sigint_twice",
)
"""The fault kinds; `spike_care` is a spike during any skill that moves the fingers into a
person (TOUCHES_PERSON: press today, the care motions as they come)."""
NO_MOTION_AFTER = ("protective_stop", "arm_dropped")
"""Faults after which the arm cannot move: no retract is expected."""
FINAL_STATUSES = ("success", "failure", "fault", "interrupted", "timeout")
MOCK_CONFIG = REPO_ROOT / "configs" / "mock.yaml"
SIM_SETTINGS = (
    "perception.backend=mock",
    "sim.camera.width_px=106",
    "sim.camera.height_px=60",
    "sim.camera.fx_px=54",
    "sim.camera.fy_px=54",
    "sim.camera.cx_px=53",
    "sim.camera.cy_px=30",
)
"""The simulated rig at a small camera and with the mock perception: the rig (kinematics,
fingers, wrist sensor, camera) is the simulator's; a run takes seconds."""
FAULT_DURATION_S = 1.0
"""How long a reading fault (spike, stale, NaN) lasts, s."""


@dataclass
class Injection:
    """One fault injected into one run and what the run did about it."""

    fault: str
    rig: str
    injected: bool = False
    visible_s: float | None = None
    stop_s: float | None = None
    stopped_same_tick: bool = False
    retracted: bool | None = None
    no_move_after_stop: bool = False
    metrics_valid: bool = False
    status: str = ""


class CommandLog:
    """Logs the arm commands (stop and moves, with rig time and TCP pose) that reach a device."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.commands: list[tuple[str, float, np.ndarray, np.ndarray | None]] = []

    def log(self, kind: str, here: np.ndarray, goal: np.ndarray | None = None) -> None:
        self.commands.append((kind, self.clock(), here.copy(), None if goal is None else goal))


class FaultyArm:
    """The backend arm with injected wrench and state faults, recording every command."""

    def __init__(self, inner: Any, injector: Injector):
        self.inner, self.injector = inner, injector

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def state(self):
        state = self.inner.state()
        fault = self.injector.arm_fault()
        if fault:
            return type(state)(state.T_base_tcp, False, state.stamp_s, fault)
        return state

    def wrench(self) -> Wrench:
        wrench = self.inner.wrench()
        injector = self.injector
        if injector.active("stale_wrench"):
            return Wrench(wrench.force_n, wrench.torque_nm, injector.started_s)
        if injector.active("spike"):
            push = -injector.spike_n * self.inner.state().T_base_tcp[:3, 2]
            return Wrench(wrench.force_n + push, wrench.torque_nm, wrench.stamp_s)
        return wrench

    def _move(self, kind: str, T_base_tcp: np.ndarray, speed: float, accel: float) -> None:
        fault = self.injector.arm_fault()
        if fault:
            raise MotionRefused(f"the arm is faulted: {fault}")
        self.injector.commands.log(kind, self.inner.state().T_base_tcp, T_base_tcp)
        getattr(self.inner, kind)(T_base_tcp, speed, accel)

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._move("move_linear", T_base_tcp, speed_mps, accel_mps2)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._move("move_joint", T_base_tcp, speed_mps, accel_mps2)

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._move("servo_linear", T_base_tcp, speed_mps, accel_mps2)

    def stop(self) -> None:
        self.injector.commands.log("stop", self.inner.state().T_base_tcp)
        self.inner.stop()


class FaultyCamera:
    """The camera with frozen (stale) frames or frames whose depth is NaN."""

    def __init__(self, inner: Any, injector: Injector):
        self.inner, self.injector = inner, injector
        self.frozen: RgbdFrame | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def latest(self) -> RgbdFrame | None:
        injector = self.injector
        if injector.active("stale_camera"):
            if self.frozen is None:  # the last frame that arrived before the fault
                frame = self.inner.latest()
                stamp = min(frame.stamp_s, injector.started_s)
                self.frozen = RgbdFrame(frame.color, frame.depth_m, frame.K, frame.T_tcp_cam, stamp)
            return self.frozen
        self.frozen = None
        frame = self.inner.latest()
        if self.corrupt(frame):
            depth = frame.depth_m.astype(np.float32, copy=True)
            depth[: depth.shape[0] // 2] = 0.0  # a hole over half the image...
            depth[depth.shape[0] // 2 :: 3] = np.nan  # ...and NaN rows in the rest
            return RgbdFrame(frame.color, depth, frame.K, frame.T_tcp_cam, frame.stamp_s)
        return frame

    def corrupt(self, frame: RgbdFrame | None) -> bool:
        """Whether `frame` arrived while the camera delivers NaN depth."""
        injector = self.injector
        return (
            frame is not None
            and injector.active("camera_nan")
            and frame.stamp_s > injector.started_s
        )


class FaultyTendons:
    """The servos with an injected hardware error."""

    def __init__(self, inner: Any, injector: Injector):
        self.inner, self.injector = inner, injector

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def state(self) -> TendonState:
        state = self.inner.state()
        if self.injector.fault == "servo_error" and self.injector.started_s is not None:
            errors = {**state.errors, 1: "overload error: the servo turned its torque off"}
            return TendonState(state.displacement_m, state.current_a, state.stamp_s, errors)
        return state


class Injector:
    """Injects one fault into a prepared Session at a random moment of its phase
    (`approach_only`: only during the approach, where the simulated rig is quick)."""

    def __init__(
        self, session: Any, fault: str, rng: np.random.Generator, approach_only: bool = False
    ):
        self.session, self.fault, self.rng = session, fault, rng
        rig = session.rig
        self.commands = CommandLog(rig.clock.now)
        self.started_s: float | None = None
        self.visible_s: float | None = None
        self.spike_n = 1.25 * rig.limits.force_ceiling_n
        self.max_age_s = min(rig.limits.sensor_max_age_s, 0.5)
        self.delay_s = float(rng.uniform(0.0, 0.4))
        self.phase_since: float | None = None
        self.reported = False
        self.sigints = 0
        self.approach_only = approach_only
        rig.arm.inner = FaultyArm(rig.arm.inner, self)
        rig.camera = FaultyCamera(rig.camera, self)
        rig.tendons = FaultyTendons(rig.tendons, self)
        self.step = session.step
        session.step = self.step_with_faults

    def active(self, kind: str) -> bool:
        if self.started_s is None or not self.fault.startswith(kind):
            return False
        return self.session.rig.clock.now() < self.started_s + FAULT_DURATION_S

    def arm_fault(self) -> str | None:
        if self.started_s is None:
            return None
        if self.fault == "protective_stop":
            return "protective stop"
        if self.fault == "arm_dropped":
            return "RTDE connection lost"
        return None

    def in_phase(self) -> bool:
        """Whether the run is in the phase this fault is injected in: the approach, a skill that
        moves the fingers into a person, or (the others) either of them."""
        running = [b for b in self.session.tree.root.iterate() if b.status == Status.RUNNING]
        approach = any(b.name == "probe" for b in running)
        contact = any(getattr(type(b), "TOUCHES_PERSON", False) for b in running)
        if self.fault in ("spike_press", "spike_care"):
            return contact
        if self.fault == "spike_approach" or self.approach_only:
            return approach
        return approach or contact

    def step_with_faults(self) -> None:
        rig = self.session.rig
        if self.started_s is None:
            if self.in_phase():
                now = rig.clock.now()
                self.phase_since = now if self.phase_since is None else self.phase_since
                if now >= self.phase_since + self.delay_s:
                    self.start()
            else:
                self.phase_since = None
        elif self.fault == "sigint_twice" and self.sigints == 1:
            self.sigints = 2  # the second Ctrl-C, in the first step of the clean-up
            os.kill(os.getpid(), signal.SIGINT)
        self.step()
        now = rig.clock.now()
        if self.started_s is not None and self.visible_s is None:
            if self.fault in ("stale_wrench", "stale_camera"):
                if now - self.started_s > self.max_age_s:
                    self.visible_s = now
            elif self.fault == "camera_nan":
                camera = rig.camera
                if camera.corrupt(camera.inner.latest()):  # the first NaN frame has arrived
                    self.visible_s = now
            else:
                self.visible_s = now
        if (
            self.started_s is not None
            and not self.reported
            and self.fault
            in (
                "servo_error",
                "protective_stop",
                "arm_dropped",
            )
        ):
            # As the real rig's step reports a device fault: stop the arm, raise once.
            self.reported = True
            rig.arm.stop()
            state = rig.arm.state() if self.fault != "servo_error" else None
            message = state.fault if state is not None else rig.tendons.state().errors[1]
            raise RigFault(f"injected {self.fault.replace('_', ' ')}: {message}")

    def start(self) -> None:
        now = self.session.rig.clock.now()
        self.started_s = now
        if self.fault.startswith("sigint"):
            self.sigints = 1
            self.visible_s = now
            os.kill(os.getpid(), signal.SIGINT)


def _judge(injector: Injector, outcome_status: str, folder: Path) -> Injection:
    result = Injection(injector.fault, "", injected=injector.started_s is not None)
    result.status = outcome_status
    result.visible_s = injector.visible_s
    try:
        metrics = json.loads((folder / "metrics.json").read_text())
        lines = (folder / "log.jsonl").read_text().splitlines()
        result.metrics_valid = (
            metrics.get("status") in FINAL_STATUSES and json.loads(lines[-1])["event"] == "run_end"
        )
    except (OSError, ValueError, IndexError, KeyError):
        result.metrics_valid = False
    if not result.injected or injector.visible_s is None:
        return result
    commands = injector.commands.commands
    stops = [c for c in commands if c[0] == "stop" and c[1] >= injector.visible_s - 1e-9]
    if not stops:
        return result
    stop = stops[0]
    result.stop_s = stop[1]
    result.stopped_same_tick = abs(stop[1] - injector.visible_s) < 1e-9
    after = [c for c in commands[commands.index(stop) :] if c[0] != "stop"]
    approach = stop[2][:3, 2]

    def away(command) -> bool:
        return float((command[3][:3, 3] - command[2][:3, 3]) @ approach) <= 1e-9

    ended_run = outcome_status in ("fault", "interrupted")
    checked = after if ended_run else after[:1]
    result.no_move_after_stop = all(away(c) for c in checked)
    if injector.fault in NO_MOTION_AFTER:
        result.retracted = None
    else:
        result.retracted = bool(after) and away(after[0])
    return result


def run_injection(fault: str, rig: str, seed: int, out_dir: Path) -> Injection:
    """One run of the haircare tree with `fault` injected at a random moment."""
    from moecare_tasks.runner import Session

    rng = np.random.default_rng(seed)
    settings = ["n_probes=2", "min_contacts=1", "max_strokes=1", "run.progress=false"]
    if rig == "mock":
        config = MOCK_CONFIG
        center = rng.normal([0.5, 0.0, 0.2], [0.02, 0.02, 0.01])
        settings.append(f"rig.mock.subject_center_m=[{', '.join(f'{v:.4f}' for v in center)}]")
    else:
        config = None
        settings = ["n_probes=1", *settings[1:], *SIM_SETTINGS]
        settings.append(f"subject.seed={int(rng.integers(1, 1000))}")
    session = Session("haircare", config, settings, out_dir, None)
    injector = Injector(session, fault, rng, approach_only=rig == "sim")
    outcome = session.run()
    result = _judge(injector, outcome.status, outcome.folder)
    result.rig = rig
    return result


SIM_FAULTS = tuple(f for f in FAULTS if f not in ("spike_press", "spike_care"))
"""On the simulated rig the faults are injected during the approach (a press solves the
fingers in contact every step, which takes minutes of wall time); the press kinds run on the
mock rig."""


def plan(runs: int, sim_runs: int, seed: int) -> list[tuple[str, str, int]]:
    """(fault, rig, seed) per injection: `runs` on the mock rig, `sim_runs` on the simulated
    one, the fault kinds in turn."""
    items = [(FAULTS[i % len(FAULTS)], "mock", seed + i) for i in range(runs)]
    items += [(SIM_FAULTS[i % len(SIM_FAULTS)], "sim", seed + runs + i) for i in range(sim_runs)]
    return items


@contextlib.contextmanager
def ctrl_c_raises() -> Iterator[None]:
    """Within the block Ctrl-C (SIGINT) raises KeyboardInterrupt, as at a terminal, even in a
    process started in the background, which ignores it (the injected Ctrl-C would do
    nothing)."""
    ignored = (
        threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    )
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_campaign(
    runs: int = 198,
    sim_runs: int = 22,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict[str, Any]], list[Injection]]:
    """Run the campaign; returns the table rows (one per fault kind) and every injection."""
    results: list[Injection] = []
    with ctrl_c_raises(), tempfile.TemporaryDirectory(prefix="moecare-faults-") as tmp:
        for index, (fault, rig, run_seed) in enumerate(plan(runs, sim_runs, seed)):
            started = time.monotonic()
            result = run_injection(fault, rig, run_seed, Path(tmp) / f"run{index:04d}")
            results.append(result)
            if progress:
                ok = all(_checks(result).values())
                progress(
                    f"{index + 1}/{runs + sim_runs} {rig} {fault}: {result.status}, "
                    f"{'ok' if ok else 'PROMISE BROKEN'} ({time.monotonic() - started:.1f} s)"
                )
    return rows(results), results


def _checks(result: Injection) -> dict[str, bool]:
    checks = {
        "injected": result.injected,
        "stopped_same_tick": result.stopped_same_tick,
        "metrics_valid": result.metrics_valid,
        "no_move_after_stop": result.no_move_after_stop,
    }
    if result.retracted is not None:
        checks["retracted"] = result.retracted
    return checks


def rows(results: list[Injection]) -> list[dict[str, Any]]:
    """One row per fault kind: injections and the share (0..1) meeting each promise."""
    table = []
    for fault in FAULTS:
        mine = [r for r in results if r.fault == fault]
        if not mine:
            continue
        movable = [r for r in mine if r.retracted is not None]
        table.append(
            {
                "fault": fault,
                "injected": sum(r.injected for r in mine),
                "attempts": len(mine),
                "sim_injections": sum(r.rig == "sim" and r.injected for r in mine),
                "stopped_same_tick": _share(r.stopped_same_tick for r in mine),
                "retracted": _share(r.retracted for r in movable) if movable else None,
                "metrics_valid": _share(r.metrics_valid for r in mine),
                "no_move_after_stop": _share(r.no_move_after_stop for r in mine),
            }
        )
    return table


def _share(values) -> float:
    values = list(values)
    return sum(bool(v) for v in values) / len(values) if values else 0.0


def format_table(table: list[dict[str, Any]]) -> str:
    """The campaign's table as text."""

    def pct(value: float | None) -> str:
        return "n/a" if value is None else f"{100 * value:.0f}%"

    head = (
        f"{'fault':16} {'injected':>9} {'sim':>4} {'stopped same tick':>18} {'retracted':>10} "
        f"{'metrics valid':>14} {'no move after stop':>19}"
    )
    lines = [head]
    for row in table:
        lines.append(
            f"{row['fault']:16} {row['injected']:>5}/{row['attempts']:<3} "
            f"{row['sim_injections']:>4} {pct(row['stopped_same_tick']):>18} "
            f"{pct(row['retracted']):>10} {pct(row['metrics_valid']):>14} "
            f"{pct(row['no_move_after_stop']):>19}"
        )
    total = sum(row["injected"] for row in table)
    sim = sum(row["sim_injections"] for row in table)
    lines.append(f"{total} injections ({sim} on the simulated rig)")
    return "\n".join(lines)


def goals(
    table: list[dict[str, Any]],
    min_total: int = int(GOALS["faults.injections"].value),
    min_sim: int = int(GOALS["faults.sim_injections"].value),
) -> dict:
    """The campaign's goals (`goals.GOALS['faults.*']`): 100% on every column, enough
    injections in all and on the simulated rig."""
    columns = ("stopped_same_tick", "retracted", "metrics_valid", "no_move_after_stop")
    kept = GOALS["faults.promises_kept"]
    complete = all(
        row["injected"] == row["attempts"]
        and all(row[c] is None or kept.met(row[c]) for c in columns)
        for row in table
    )
    total = sum(row["injected"] for row in table)
    sim = sum(row["sim_injections"] for row in table)
    return {
        "every injection met every promise (100% on every column)": complete,
        f">= {min_total} injections in all": total >= min_total,
        f">= {min_sim} on the simulated rig": sim >= min_sim,
    }
