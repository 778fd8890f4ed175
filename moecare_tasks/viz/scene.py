"""Writes a run's entities into a rerun recording (.rrd), one method per kind of data.

The entity paths are listed in the package docstring; the live recorder and the run-folder
reader both write through this class, so the two recordings agree. Times are rig time, s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from perception import poses

APP_ID = "moecare"
TIMELINE = "rig_time"

WORLD = "world"
TCP = "world/tcp"
MOE = "world/tcp/moe"
FINGERS = "world/tcp/moe/fingers"
CAMERA = "world/tcp/camera"
COLOR = "world/tcp/camera/color"
DEPTH = "world/tcp/camera/depth"
MARKERS_IMAGE = "world/tcp/camera/markers"
MARKERS = "world/markers"
TCP_PATH = "world/tcp_path"
FINGERTIPS = "world/fingertips"
TARGETS = "world/probes/targets"
CONTACTS = "world/contacts/conditioned"
CONTACT_ESTIMATE = "world/contacts/estimate"
SURFACE_ESTIMATE = "world/surface/estimate"
RECONSTRUCTION = "world/surface/reconstruction"
TRUTH_SURFACE = "world/truth/surface"
TRUTH_CONTACTS = "world/truth/contacts"
TRUTH_FINGERTIPS = "world/truth/fingertips"
FORCE_WRIST = "force/wrist"
FORCE_DEFORMATION = "force/deformation"
FORCE_TRUE = "force/true"
FORCE_LIMIT = "force/limit"
STATUS = "tree/status"
EVENTS = "tree/events"

COLOUR_RANGE_M = 0.01
"""Standard deviation and error are coloured from 0 to this (viridis), m."""
PATH_STEP_M = 0.002
"""The TCP path keeps a point once the TCP has moved this far from the last one, m."""
SERIES = {
    FORCE_WRIST: ("wrist sensor", (31, 119, 180)),
    FORCE_DEFORMATION: ("finger deformation", (44, 160, 44)),
    FORCE_TRUE: ("true contact force", (127, 127, 127)),
    FORCE_LIMIT: ("limit", (214, 39, 40)),
}


def value_colours(values_m: np.ndarray, range_m: float = COLOUR_RANGE_M) -> np.ndarray:
    """(N, 3) uint8 viridis colours of values from 0 to `range_m`; NaN (not scored) grey."""
    from matplotlib import colormaps

    values = np.asarray(values_m, float)
    colours = colormaps["viridis"](np.clip(np.nan_to_num(values) / range_m, 0.0, 1.0))[:, :3]
    colours[~np.isfinite(values)] = 0.75
    return (255 * colours).astype(np.uint8)


def _mat(T: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T, float)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


class RerunScene:
    """One recording, saved to `path` as it is written.

    Args:
        path: the .rrd file.
        name: the recording's name (the run folder's).
    """

    def __init__(self, path: Path, name: str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(APP_ID)
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self.rec.save(self.path)
        self.rec.send_recording_name(name)
        self.rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._styled: set[str] = set()
        self._finger_faces = False
        self._path_points: list[np.ndarray] = []
        self._path_times: list[float] = []

    def at(self, t_s: float) -> None:
        """Set the time of what is logged next."""
        self.rec.set_time(TIMELINE, duration=float(t_s))

    # ----- the arm and the end-effector --------------------------------------------------
    def tcp_axes(self) -> None:
        """Axes drawn at the TCP (static)."""
        self.rec.log(TCP, rr.TransformAxes3D(0.05), static=True)

    def mount(self, T_tcp_moe: np.ndarray) -> None:
        """The MOE base on the TCP (static)."""
        self.rec.log(MOE, _mat(T_tcp_moe), static=True)

    def tcp(self, t_s: float, T_base_tcp: np.ndarray) -> None:
        """The TCP pose at `t_s`; its position also extends the path."""
        self.at(t_s)
        self.rec.log(TCP, _mat(T_base_tcp))
        self.extend_path(t_s, np.asarray(T_base_tcp)[:3, 3])

    def tcp_series(self, t_s: np.ndarray, T_base_tcp: np.ndarray) -> None:
        """TCP poses (N, 4, 4), or positions (N, 3) when the orientation is unknown."""
        T = np.asarray(T_base_tcp, float)
        if T.ndim == 2:
            columns = rr.Transform3D.columns(translation=T)
            positions = T
        else:
            columns = rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3])
            positions = T[:, :3, 3]
        self.rec.send_columns(TCP, [self._times(t_s)], columns)
        for t, point in zip(t_s, positions, strict=True):
            self.extend_path(float(t), point)

    def extend_path(self, t_s: float, point_m: np.ndarray) -> None:
        """Add the TCP's position at `t_s` to the path (once it has moved `PATH_STEP_M`);
        positions come in time order."""
        points = self._path_points
        if not points or np.linalg.norm(points[-1] - point_m) >= PATH_STEP_M:
            points.append(np.array(point_m, float))
            self._path_times.append(t_s)

    def tcp_path(self, t_s: float) -> None:
        """The TCP's path up to `t_s`, at `t_s`."""
        n = int(np.searchsorted(self._path_times, t_s, side="right"))
        if n >= 2:
            self.at(t_s)
            strip = np.array(self._path_points[:n])
            self.rec.log(TCP_PATH, rr.LineStrips3D([strip], radii=0.001))

    def fingers(self, t_s: float, vertices_moe_m: np.ndarray, faces: np.ndarray) -> None:
        """Both fitted finger surfaces (MOE frame); the template's triangles are logged once
        (static), the vertices at every call."""
        faces = np.asarray(faces, np.uint32).reshape(-1, 3)
        if len(faces) and not self._finger_faces:
            style = rr.Mesh3D.from_fields(triangle_indices=faces, albedo_factor=(230, 200, 170))
            self.rec.log(FINGERS, style, static=True)
            self._finger_faces = True
        self.at(t_s)
        vertices = np.asarray(vertices_moe_m, float)
        self.rec.log(FINGERS, rr.Mesh3D.from_fields(vertex_positions=vertices))

    def fingertips_series(self, entity: str, t_s: np.ndarray, tips_m: np.ndarray) -> None:
        """Fingertip positions over time, (N, 2, 3), at `entity` (FINGERTIPS or the truth's)."""
        tips = np.asarray(tips_m, float).reshape(len(t_s), -1, 3)
        columns = rr.Points3D.columns(positions=tips.reshape(-1, 3)).partition(
            [tips.shape[1]] * len(tips)
        )
        self.rec.send_columns(entity, [self._times(t_s)], columns)

    # ----- the camera ----------------------------------------------------------------------
    def camera(
        self,
        t_s: float,
        color: np.ndarray,
        depth_m: np.ndarray,
        K: np.ndarray,
        T_tcp_cam: np.ndarray,
    ) -> None:
        """One wrist-camera frame: pose, intrinsics, colour (JPEG) and depth (whole mm)."""
        self.at(t_s)
        height, width = np.asarray(depth_m).shape[:2]
        self.rec.log(CAMERA, _mat(T_tcp_cam))
        pinhole = rr.Pinhole(image_from_camera=np.asarray(K), resolution=[width, height])
        self.rec.log(CAMERA, pinhole)
        self.rec.log(COLOR, rr.Image(np.ascontiguousarray(color)).compress(jpeg_quality=80))
        depth_mm = np.clip(np.rint(1e3 * np.asarray(depth_m, float)), 0, np.iinfo(np.uint16).max)
        self.rec.log(DEPTH, rr.DepthImage(depth_mm.astype(np.uint16), meter=1000.0))

    def markers(
        self,
        t_s: float,
        positions_cam_m: np.ndarray,
        visible: np.ndarray,
        K: np.ndarray,
        T_base_cam: np.ndarray,
    ) -> None:
        """Identified markers: in the image (projected) and in the base frame, labelled by
        their identity (their row)."""
        self.at(t_s)
        visible = np.asarray(visible, bool)
        points = np.asarray(positions_cam_m, float)[visible]
        labels = [str(i) for i in np.flatnonzero(visible)]
        pixels = points @ np.asarray(K).T
        pixels = pixels[:, :2] / np.maximum(pixels[:, 2:3], 1e-9)
        self.rec.log(MARKERS_IMAGE, rr.Points2D(pixels, labels=labels, radii=3.0))
        base = poses.apply(np.asarray(T_base_cam, float), points)
        self.rec.log(MARKERS, rr.Points3D(base, labels=labels, radii=0.001, colors=(220, 30, 30)))

    # ----- probes, contacts, surfaces ------------------------------------------------------
    def targets(self, t_s: float, points_m: np.ndarray) -> None:
        """All probe targets so far, labelled 1, 2, ..."""
        self.at(t_s)
        points = np.asarray(points_m, float).reshape(-1, 3)
        labels = [str(i + 1) for i in range(len(points))]
        self.rec.log(TARGETS, rr.Points3D(points, labels=labels, radii=0.002, colors=(255, 80, 0)))

    def contacts(self, t_s: float, points_m: np.ndarray, probe_index: np.ndarray) -> None:
        """All contact points conditioned on so far; class id = probe number."""
        self.at(t_s)
        self.rec.log(
            CONTACTS,
            rr.Points3D(
                np.asarray(points_m, float).reshape(-1, 3),
                class_ids=np.asarray(probe_index, int),
                radii=0.0015,
            ),
        )

    def contact_estimate(self, t_s: float, points_m: np.ndarray) -> None:
        """The latest contact estimate (base frame)."""
        self.at(t_s)
        points = np.asarray(points_m, float).reshape(-1, 3)
        self.rec.log(CONTACT_ESTIMATE, rr.Points3D(points, radii=0.0012, colors=(255, 255, 0)))

    def surface(
        self,
        entity: str,
        t_s: float | None,
        vertices_m: np.ndarray,
        faces: np.ndarray,
        values_m: np.ndarray | None = None,
    ) -> None:
        """A surface mesh (base frame) at `entity`, coloured by `values_m` (std or error) when
        given; static when `t_s` is None."""
        if t_s is not None:
            self.at(t_s)
        colours = None if values_m is None else value_colours(values_m)
        mesh = rr.Mesh3D(
            vertex_positions=np.asarray(vertices_m, float),
            triangle_indices=np.asarray(faces, np.uint32),
            vertex_colors=colours,
            albedo_factor=None if colours is not None else (180, 180, 200),
        )
        self.rec.log(entity, mesh, static=t_s is None)

    def truth_contacts(self, t_s: float, points_m: np.ndarray) -> None:
        """The true contact points at one step (simulated rig)."""
        self.at(t_s)
        points = np.asarray(points_m, float).reshape(-1, 3)
        self.rec.log(TRUTH_CONTACTS, rr.Points3D(points, radii=0.0008, colors=(255, 255, 255)))

    # ----- scalars and text ----------------------------------------------------------------
    def _style(self, entity: str) -> None:
        """Name and colour a force plot's line (static), the first time it is written."""
        if entity in SERIES and entity not in self._styled:
            label, colour = SERIES[entity]
            self.rec.log(entity, rr.SeriesLines(names=label, colors=[colour]), static=True)
            self._styled.add(entity)

    def scalar(self, entity: str, t_s: float, value: float) -> None:
        self._style(entity)
        self.at(t_s)
        self.rec.log(entity, rr.Scalars(float(value)))

    def scalar_series(self, entity: str, t_s: np.ndarray, values: np.ndarray) -> None:
        if len(t_s):
            self._style(entity)
            columns = rr.Scalars.columns(scalars=np.asarray(values, float))
            self.rec.send_columns(entity, [self._times(t_s)], columns)

    def text(self, entity: str, t_s: float, text: str, level: str = "INFO") -> None:
        """One line of a text log (STATUS or EVENTS)."""
        self.at(t_s)
        self.rec.log(entity, rr.TextLog(text, level=level))

    def _times(self, t_s: np.ndarray) -> rr.TimeColumn:
        return rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, float))

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()


def status_line(node: str, status: str, feedback: str) -> tuple[str, str]:
    """The status log's line for a change and its level (WARN for a failure)."""
    text = f"{node}: {status}" + (f" ({feedback})" if feedback else "")
    return text, "WARN" if status == "FAILURE" else "INFO"
