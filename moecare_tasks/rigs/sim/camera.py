"""The simulated wrist camera: frames at its rate, rendered when their pixels are asked for
(here, or in a process of its own)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moecare_tasks.moe.markers import MarkerPoints
from moecare_tasks.rigs.interfaces import (
    RgbdFrame,
)
from moecare_tasks.rigs.sim.forked_server import ForkedServer
from moecare_tasks.sim.camera import HairStrands, SceneMesh, StaticScene, finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig
from perception import poses


@dataclass
class FrameState:
    """What the camera sees at one frame time: finger surface and hair locks caught around the
    fingers (MOE frame), and poses (the TCP's as the arm reports it)."""

    index: int
    stamp_s: float
    T_base_tcp: np.ndarray
    T_base_moe: np.ndarray
    T_base_cam: np.ndarray
    finger_surface_m: np.ndarray
    caught_strands: HairStrands | None = None


class SimCamera:
    """The wrist D405: frames at the camera rate, rendered lazily: when a frame's pixels are
    first read, or from when a reader asks for them ahead (`RgbdFrame.prefetch`) if the
    camera renders in a process of its own (`render_process`), which then renders meanwhile.
    A frame's pixels depend only on what it saw (its noise is drawn from the seed and its
    index), so where and when it is rendered changes no pixel.

    Attributes:
        cpu_time_s: CPU time of the render process so far, s (0 without one).
    """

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
        render_process: bool = False,
    ):
        self.config, self.T_tcp_cam, self.scene, self.strands = config, T_tcp_cam, scene, strands
        self.finger_faces, self.finger_rest_m, self.marker_rest_m = (
            finger_faces,
            finger_rest_m,
            marker_rest_m,
        )
        self.seed = seed
        self.frame: FrameState | None = None
        self._cached: _RenderedOnRead | None = None
        self._cached_index = -1
        self._static: StaticScene | None = None
        self._static_near = np.zeros(0, dtype=bool)
        self._markers = MarkerPoints.nearest(finger_rest_m, finger_faces, marker_rest_m)
        self.K = config.K()
        self._server = ForkedServer(self._render, "camera render") if render_process else None
        self._rendering: _RenderedOnRead | None = None  # the frame the process renders now

    @property
    def cpu_time_s(self) -> float:
        return 0.0 if self._server is None else self._server.cpu_time_s

    def capture(self, frame: FrameState) -> None:
        """Take a frame of the present scene (called by the rig at the camera rate)."""
        self.frame = frame

    def latest(self) -> RgbdFrame | None:
        """The newest frame; its pixels are rendered when asked for (the force guard reads
        only its stamp)."""
        if self.frame is None:
            return None
        if self._cached_index != self.frame.index:
            self._cached = _RenderedOnRead(self, self.frame, self.K.copy(), self.T_tcp_cam.copy())
            self._cached_index = self.frame.index
        return self._cached

    def close(self) -> None:
        """End the render process, if any."""
        if self._server is not None:
            self._server.close()

    def request(self, frame: _RenderedOnRead) -> None:
        """Start rendering `frame` in the render process (one frame at a time: one asked
        for before waits for its pixels first); without one, nothing."""
        if self._server is None or frame.rendered or self._rendering is frame:
            return
        self._collect()
        self._server.start(frame.state)
        self._rendering = frame

    def pixels(self, frame: _RenderedOnRead) -> tuple[np.ndarray, np.ndarray]:
        """Colour and depth of `frame`: rendered here, or collected from the render process."""
        if self._server is None:
            return self._render(frame.state)
        self.request(frame)
        return self._collect()

    def _collect(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Wait for the frame the render process renders and hand it its pixels."""
        frame, self._rendering = self._rendering, None
        if frame is None:
            return None
        pixels = self._server.result()
        frame.keep(pixels)
        return pixels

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
    """An RgbdFrame whose colour and depth its camera renders when first read, or from when
    asked for ahead (`prefetch`), then kept; the frame's content is fixed when it is taken,
    so when it is rendered changes nothing."""

    def __init__(
        self, camera: SimCamera, state: FrameState, K: np.ndarray, T_tcp_cam: np.ndarray
    ) -> None:
        fields = (("K", K), ("T_tcp_cam", T_tcp_cam), ("stamp_s", state.stamp_s))
        for name, value in (*fields, ("T_base_tcp", state.T_base_tcp)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "state", state)
        object.__setattr__(self, "_camera", camera)
        object.__setattr__(self, "_pixels", None)

    @property
    def rendered(self) -> bool:
        return self._pixels is not None

    def keep(self, pixels: tuple[np.ndarray, np.ndarray]) -> None:
        """Keep the rendered colour and depth (the camera's call)."""
        object.__setattr__(self, "_pixels", pixels)
        object.__setattr__(self, "_camera", None)

    def prefetch(self) -> None:
        if self._pixels is None:
            self._camera.request(self)

    def _rendered(self) -> tuple[np.ndarray, np.ndarray]:
        if self._pixels is None:
            self.keep(self._camera.pixels(self))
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
