"""The simulated wrist camera: frames at its rate, rendered when their pixels are read."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from moecare_tasks.moe.markers import MarkerPoints
from moecare_tasks.rigs.interfaces import (
    RgbdFrame,
)
from moecare_tasks.sim.camera import HairStrands, SceneMesh, StaticScene, finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig
from perception import poses


@dataclass
class FrameState:
    """What the camera sees at one frame time: finger surface and hair locks caught around the
    fingers (MOE frame), and poses."""

    index: int
    stamp_s: float
    T_base_moe: np.ndarray
    T_base_cam: np.ndarray
    finger_surface_m: np.ndarray
    caught_strands: HairStrands | None = None


class SimCamera:
    """The wrist D405: frames at the camera rate, rendered lazily on `latest()`."""

    def __init__(
        self,
        config: CameraConfig,
        T_tcp_cam: np.ndarray,
        scene: list[SceneMesh],
        strands: HairStrands | None,
        finger_faces: np.ndarray,
        finger_rest_m: np.ndarray,
        marker_rest_m: np.ndarray,
        seed: int,
    ):
        self.config, self.T_tcp_cam, self.scene, self.strands = config, T_tcp_cam, scene, strands
        self.finger_faces, self.finger_rest_m, self.marker_rest_m = (
            finger_faces,
            finger_rest_m,
            marker_rest_m,
        )
        self.seed = seed
        self.frame: FrameState | None = None
        self._cached: RgbdFrame | None = None
        self._cached_index = -1
        self._static: StaticScene | None = None
        self._static_near = np.zeros(0, dtype=bool)
        self._markers = MarkerPoints.nearest(finger_rest_m, finger_faces, marker_rest_m)
        self.K = config.K()

    def capture(self, frame: FrameState) -> None:
        """Take a frame of the present scene (called by the rig at the camera rate)."""
        self.frame = frame

    def latest(self) -> RgbdFrame | None:
        """The newest frame; its pixels are rendered when first read (the force guard reads
        only its stamp)."""
        if self.frame is None:
            return None
        if self._cached_index != self.frame.index:
            frame = self.frame
            self._cached = _RenderedOnRead(
                lambda: self._render(frame), self.K.copy(), self.T_tcp_cam.copy(), frame.stamp_s
            )
            self._cached_index = frame.index
        return self._cached

    def _render(self, frame: FrameState) -> tuple[np.ndarray, np.ndarray]:
        """The frame: the fingers, the strands they may push and the locks caught around them
        move; the rest of the scene (subject, table, the other strands) is cast as a static
        scene, rebuilt only when the set of strands near the fingers changes. The frame is
        exact where perception looks, around the markers (`CameraConfig.sharp_margin_m`)."""
        finger_moe = finger_mesh(
            frame.finger_surface_m, self.finger_faces, self.finger_rest_m, self.marker_rest_m
        )
        finger = finger_moe.transformed(frame.T_base_moe)
        meshes = [finger]
        near = np.zeros(0, dtype=bool)
        if self.strands is not None:
            near = self.strands.near(finger)
            if near.any():
                meshes.append(self.strands.subset(near).draped_over(finger).mesh())
        if self._static is None or not np.array_equal(near, self._static_near):
            static = list(self.scene)
            if self.strands is not None and not near.all():
                static.append(self.strands.subset(~near).mesh())
            self._static, self._static_near = StaticScene(static), near
        if frame.caught_strands is not None:
            caught = frame.caught_strands.draped_over(finger_moe)
            meshes.append(caught.transformed(frame.T_base_moe).mesh())
        rng = np.random.default_rng([self.seed, frame.index])
        markers = poses.apply(frame.T_base_moe, self._markers.at(frame.finger_surface_m))
        return render(
            self.config, frame.T_base_cam, meshes, rng, static=self._static, sharp_points_m=markers
        )


class _RenderedOnRead(RgbdFrame):
    """An RgbdFrame whose colour and depth are rendered when first read (then kept); the
    frame's content is fixed when it is taken, so when it is rendered changes nothing."""

    def __init__(
        self,
        render_fn: Callable[[], tuple[np.ndarray, np.ndarray]],
        K: np.ndarray,
        T_tcp_cam: np.ndarray,
        stamp_s: float,
    ) -> None:
        for name, value in (("K", K), ("T_tcp_cam", T_tcp_cam), ("stamp_s", stamp_s)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_render_fn", render_fn)
        object.__setattr__(self, "_pixels", None)

    def _rendered(self) -> tuple[np.ndarray, np.ndarray]:
        if self._pixels is None:
            object.__setattr__(self, "_pixels", self._render_fn())
            object.__setattr__(self, "_render_fn", None)
        return self._pixels

    def depth_is_finite(self) -> bool:
        """True without rendering: `render` writes 0 where there is no reading, never NaN or
        inf, so the guard's per-frame check need not render every frame."""
        return True

    @property
    def color(self) -> np.ndarray:
        return self._rendered()[0]

    @property
    def depth_m(self) -> np.ndarray:
        return self._rendered()[1]
