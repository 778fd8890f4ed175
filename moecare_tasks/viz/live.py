"""Records a run into rerun as it goes: a runner observer (`moecare run ... --rerun FILE`).

The observer reads what the run exposes after every control step (the rig's readings, the
tree's statuses, the blackboard's frame, finger shape, contact estimate and force, the run
folder's probes, the simulator's ground truth) and wraps the perception service to see what
only passes through it: the identified markers, and the contacts each surface update takes.
After each update it asks the service for its surface estimate (`reconstruct`) and the
estimate's standard deviation (through `surface_clearance`); this adds one reconstruction per
update to the run's time. All logging happens on the runner's thread; the wrapper only queues.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees

from moecare_tasks.report import error_to_truth_m, force_limit_of, surface_std_m
from moecare_tasks.viz import scene as entities
from moecare_tasks.viz.scene import RerunScene, status_line
from skills import keys

if TYPE_CHECKING:
    from moecare_tasks.runner import Session

CAMERA_PERIOD_S = 0.5
"""Camera frames are recorded at most this often (rig time): frames are large, s."""
SHAPE_PERIOD_S = 0.1
"""Finger shapes, markers and contact estimates are recorded at most this often (rig time), s."""
RECENT_FRAMES = 8
"""Frames kept to match the markers found in them."""


class ObservedPerception:
    """The perception service, passing every call through and queueing what the recorder
    shows: markers found in a frame, each surface update's contacts and the estimate after.

    Args:
        inner: the perception service.
        clock: the rig clock (stamps the updates), s.
    """

    def __init__(self, inner: Any, clock: Any):
        self.inner = inner
        self.clock = clock
        self.queue: list[tuple[str, Any]] = []
        self.lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _put(self, kind: str, item: Any) -> None:
        with self.lock:
            self.queue.append((kind, item))

    def take(self) -> list[tuple[str, Any]]:
        """Everything queued since the last call."""
        with self.lock:
            items, self.queue = self.queue, []
        return items

    def find_markers(self, color: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> Any:
        markers = self.inner.find_markers(color, depth_m, K)
        self._put("markers", (id(color), markers, np.asarray(K)))
        return markers

    def update_surface(self, points_base_m: np.ndarray, approach_base: np.ndarray) -> Any:
        summary = self.inner.update_surface(points_base_m, approach_base)
        self._put("contacts", (self.clock.now(), np.asarray(points_base_m).reshape(-1, 3)))
        self._estimate()
        return summary

    def update_free_space(self, start_base_m: np.ndarray, end_base_m: np.ndarray) -> Any:
        summary = self.inner.update_free_space(start_base_m, end_base_m)
        self._estimate()
        return summary

    def _estimate(self) -> None:
        try:
            surface = self.inner.reconstruct()
            std_m = surface_std_m(self.inner, surface.vertices_base_m)
        except (ValueError, RuntimeError):  # nothing to reconstruct from yet
            return
        self._put("surface", (self.clock.now(), surface.vertices_base_m, surface.faces, std_m))


class RerunRecorder:
    """Runner observer writing the run's recording to `path` (entities: `moecare_tasks.viz`).

    Args:
        path: the .rrd file.
        camera_period_s: least rig time between recorded camera frames, s.
    """

    def __init__(
        self,
        path: str | Path,
        camera_period_s: float = CAMERA_PERIOD_S,
        shape_period_s: float = SHAPE_PERIOD_S,
    ):
        self.path = Path(path)
        self.camera_period_s = camera_period_s
        self.shape_period_s = shape_period_s

    def started(self, session: Session) -> None:
        self.scene = scene = RerunScene(self.path, session.folder.path.name)
        self.clock = session.rig.clock
        scene.tcp_axes()
        scene.mount(session.config.rig.mount.T_tcp_moe)
        self.perception = ObservedPerception(session.context.perception, self.clock)
        session.context.perception = self.perception
        self.board = py_trees.blackboard.Client(name="rerun recorder")
        for key in (keys.FRAME, keys.SHAPE, keys.CONTACT_POINTS, keys.CONTACT_FORCE):
            self.board.register_key(key, access=py_trees.common.Access.READ)
        self.seen: dict[str, Any] = {}
        self.frames: OrderedDict[int, tuple[Any, np.ndarray]] = OrderedDict()
        self.camera_s = self.shape_s = self.markers_s = self.estimate_s = -np.inf
        self.statuses: dict[Any, str] = {}
        self.n_targets = self.n_closed = self.n_truth = self.n_safety = 0
        self.contacts: list[np.ndarray] = []
        self.contact_probe: list[np.ndarray] = []
        self.limit_n = force_limit_of(session.spec)
        self.truth = getattr(session.rig, "ground_truth", None)
        if self.truth is not None:
            surface = self.truth.surface_base()
            scene.surface(entities.TRUTH_SURFACE, None, surface.vertices, surface.faces)
        now = self.clock.now()
        if self.limit_n is not None:
            scene.scalar(entities.FORCE_LIMIT, now, self.limit_n)
        self._readings(session, now)

    def ticked(self, session: Session) -> None:
        now = self.clock.now()
        self._statuses(session, now)
        self._probes(session, now)
        self._blackboard(session, now)
        self._queued(session)
        self._truth(now)
        if session.ticks % session.readings_every == 0:
            self._readings(session, now)

    def finished(self, session: Session) -> None:
        now = self.clock.now()
        scene = self.scene
        self._statuses(session, now)
        self._probes(session, now)
        self._queued(session)
        self._truth(now)
        self._readings(session, now)
        scene.tcp_path(now)
        self._fingertips(session)
        surface = session.folder.reconstruction
        if surface is not None and len(surface.faces):
            values = (
                error_to_truth_m(self.truth, surface.vertices_base_m)
                if self.truth is not None
                else surface_std_m(self.perception.inner, surface.vertices_base_m)
            )
            scene.surface(
                entities.RECONSTRUCTION, now, surface.vertices_base_m, surface.faces, values
            )
        if self.limit_n is not None:
            scene.scalar(entities.FORCE_LIMIT, now, self.limit_n)
        metrics = session.folder.metrics
        scene.text(entities.EVENTS, now, f"run ended: {metrics['status']}")
        scene.close()

    # ----- one source each ---------------------------------------------------------------
    def _statuses(self, session: Session, now: float) -> None:
        for behaviour in session.tree.root.iterate():
            status = behaviour.status.value
            if self.statuses.get(behaviour.id) != status:
                self.statuses[behaviour.id] = status
                text, level = status_line(behaviour.name, status, behaviour.feedback_message)
                self.scene.text(entities.STATUS, now, text, level)

    def _probes(self, session: Session, now: float) -> None:
        probes = session.folder.probes
        if len(probes) > self.n_targets:
            self.n_targets = len(probes)
            self.scene.targets(now, [p["target_m"] for p in probes])
            self.scene.text(entities.EVENTS, now, f"probe {len(probes)} begins")
        closed = [p for p in probes if p["ok"] is not None]
        for probe in closed[self.n_closed :]:
            outcome = "ok" if probe["ok"] else f"failed: {probe.get('reason', '')}"
            level = "INFO" if probe["ok"] else "WARN"
            self.scene.text(entities.EVENTS, now, f"probe {probe['index']} {outcome}", level)
            self.scene.tcp_path(now)
        self.n_closed = len(closed)
        events = getattr(session.rig, "safety_events", [])
        for message in events[self.n_safety :]:
            self.scene.text(entities.EVENTS, now, f"rig safety stop: {message}", "ERROR")
        self.n_safety = len(events)

    def _changed(self, key: str) -> Any:
        """The blackboard value of `key` if it is new since the last look, else None."""
        value = self.board.get(key) if self.board.exists(key) else None
        if value is None or value is self.seen.get(key):
            return None
        self.seen[key] = value
        return value

    def _blackboard(self, session: Session, now: float) -> None:
        scene = self.scene
        frame = self._changed(keys.FRAME)
        if frame is not None:
            self.frames[id(frame.color)] = (frame, session.rig.arm.state().T_base_tcp)
            while len(self.frames) > RECENT_FRAMES:
                self.frames.popitem(last=False)
            if frame.stamp_s >= self.camera_s + self.camera_period_s:
                self.camera_s = frame.stamp_s
                scene.camera(frame.stamp_s, frame.color, frame.depth_m, frame.K, frame.T_tcp_cam)
        shape = self._changed(keys.SHAPE)
        if shape is not None and now >= self.shape_s + self.shape_period_s:
            self.shape_s = now
            scene.fingers(now, shape.vertices_moe_m, shape.faces)
        points = self._changed(keys.CONTACT_POINTS)
        if points is not None and now >= self.estimate_s + self.shape_period_s:
            self.estimate_s = now
            scene.contact_estimate(now, points)
        force = self._changed(keys.CONTACT_FORCE)
        if force is not None:
            scene.scalar(entities.FORCE_DEFORMATION, force[1], np.linalg.norm(force[0]))

    def _queued(self, session: Session) -> None:
        scene = self.scene
        for kind, item in self.perception.take():
            if kind == "markers":
                color_id, markers, K = item
                if color_id not in self.frames:
                    continue
                frame, T_base_tcp = self.frames[color_id]
                if frame.stamp_s < self.markers_s + self.shape_period_s:
                    continue
                self.markers_s = frame.stamp_s
                T_base_cam = T_base_tcp @ frame.T_tcp_cam
                seen = markers.visible
                scene.markers(frame.stamp_s, markers.positions_cam_m, seen, K, T_base_cam)
            elif kind == "contacts":
                t_s, points = item
                probe = session.folder.probes[-1]["index"] if session.folder.probes else 0
                self.contacts.append(points)
                self.contact_probe.append(np.full(len(points), probe))
                scene.contacts(t_s, np.vstack(self.contacts), np.concatenate(self.contact_probe))
            else:
                t_s, vertices, faces, std_m = item
                scene.surface(entities.SURFACE_ESTIMATE, t_s, vertices, faces, std_m)

    def _fingertips(self, session: Session) -> None:
        """The fitted (and true) fingertips of every control step, from the run's trajectory."""
        arrays = session.trajectory.arrays()
        t_s = arrays["t_s"]
        for name, entity in (
            ("fingertips_base_m", entities.FINGERTIPS),
            ("fingertips_true_base_m", entities.TRUTH_FINGERTIPS),
        ):
            if name in arrays:
                self.scene.fingertips_series(entity, t_s, arrays[name])

    def _truth(self, now: float) -> None:
        if self.truth is None:
            return
        records = self.truth.contacts
        for record in records[self.n_truth :]:
            self.scene.truth_contacts(record.stamp_s, record.points_base_m)
        self.n_truth = len(records)

    def _readings(self, session: Session, now: float) -> None:
        arm = session.rig.arm
        self.scene.tcp(now, arm.state().T_base_tcp)
        self.scene.scalar(entities.FORCE_WRIST, now, arm.wrench().force_magnitude_n)
        if self.truth is not None:
            records = self.truth.contacts
            touching = records and now - records[-1].stamp_s <= 1.5 * session.dt_s
            force = np.linalg.norm(records[-1].force_n) if touching else 0.0
            self.scene.scalar(entities.FORCE_TRUE, now, force)
