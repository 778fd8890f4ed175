"""The wrist RealSense D405 through pyrealsense2 (an optional extra, imported only when used).

Colour and depth stream at the configured size and rate; a frame callback keeps only the newest
frameset (a one-slot queue, so `latest()` is always the newest frame and nothing piles up);
`latest()` aligns depth to colour, reads the intrinsics from the device's stream profile, and
stamps the frame with its capture time on the rig clock (from the device's global timestamp
where the device gives one, else the arrival time).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.rigs.clock import WallClock
from moecare_tasks.rigs.interfaces import Clock, RgbdFrame, RigFault

INSTALL_HINT = (
    "the RealSense camera needs pyrealsense2: `pip install pyrealsense2` "
    "(or `pip install -e .[realsense]`)"
)


@dataclass(frozen=True)
class RealsenseConfig:
    """The wrist D405 and its hand-eye calibration.

    Attributes:
        serial: the camera's serial number (`rs-enumerate-devices -s`); empty: the only one.
        width_px, height_px, fps: stream size (px) and rate (Hz); D405: 848x480 at 30 or 60.
        tcp_to_cam_m, tcp_to_cam_rpy_rad: the optical frame (x right, y down, z forward) in
            the TCP frame, from the hand-eye calibration, m and rad (extrinsic xyz).
        first_frame_timeout_s: how long to wait for the first frame at start, s.
    """

    serial: str = ""
    width_px: int = 848
    height_px: int = 480
    fps: int = 30
    tcp_to_cam_m: tuple[float, float, float] = (0.0, -0.065, -0.045)
    tcp_to_cam_rpy_rad: tuple[float, float, float] = (-0.5764, 0.0, 0.0)
    first_frame_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("width_px and height_px must be positive")
        if self.fps not in (5, 15, 30, 60, 90):
            raise ValueError("fps must be one of 5, 15, 30, 60, 90 Hz")

    @property
    def T_tcp_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", self.tcp_to_cam_rpy_rad).as_matrix()
        T[:3, 3] = self.tcp_to_cam_m
        return T


def _import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RigFault(INSTALL_HINT) from exc
    return rs


class RealsenseCamera:
    """The D405 (Camera interface).

    Raises:
        RigFault: pyrealsense2 is missing (says how to install it), no camera with the serial
            is connected, or no frame arrives within `first_frame_timeout_s`.
    """

    def __init__(self, config: RealsenseConfig, clock: Clock | None = None):
        rs = _import_pyrealsense2()
        self.rs, self.config = rs, config
        self.clock = clock or WallClock()
        self.T_tcp_cam = config.T_tcp_cam
        self._lock = threading.Lock()
        self._newest: tuple[Any, float] | None = None
        self._cached: tuple[int, RgbdFrame] | None = None
        self._align = rs.align(rs.stream.color)
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().devices]
        if not serials:
            raise RigFault(
                "no RealSense camera is connected (check the USB 3 cable: `rs-enumerate-devices`)"
            )
        if config.serial and config.serial not in serials:
            raise RigFault(f"no RealSense camera with serial {config.serial}; connected: {serials}")
        stream_config = rs.config()
        if config.serial:
            stream_config.enable_device(config.serial)
        w, h, fps = config.width_px, config.height_px, config.fps
        stream_config.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        stream_config.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(stream_config, self._on_frames)
        except RuntimeError as exc:
            raise RigFault(
                f"the RealSense camera refused {w}x{h} at {fps} Hz ({exc}); is it on a USB 3 port?"
            ) from exc
        self.depth_scale_m = profile.get_device().first_depth_sensor().get_depth_scale()
        deadline = time.monotonic() + config.first_frame_timeout_s
        while self._newest is None and time.monotonic() < deadline:
            time.sleep(0.01)
        if self._newest is None:
            self.close()
            raise RigFault(
                f"no frame from the RealSense camera within {config.first_frame_timeout_s} s"
            )

    def _on_frames(self, frame: Any) -> None:
        """librealsense's callback thread: keep only the newest frameset."""
        frameset = frame.as_frameset()
        frameset.keep()
        stamp = self.clock.now()
        if frameset.get_frame_timestamp_domain() == self.rs.timestamp_domain.global_time:
            stamp -= max(0.0, time.time() - frameset.get_timestamp() / 1000.0)
        with self._lock:
            self._newest = (frameset, stamp)

    def latest(self) -> RgbdFrame | None:
        with self._lock:
            newest = self._newest
        if newest is None:
            return None
        frameset, stamp = newest
        number = frameset.get_frame_number()
        if self._cached and self._cached[0] == number:
            return self._cached[1]
        aligned = self._align.process(frameset)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        intrinsics = color.profile.as_video_stream_profile().get_intrinsics()
        K = np.array(
            [[intrinsics.fx, 0.0, intrinsics.ppx], [0.0, intrinsics.fy, intrinsics.ppy], [0, 0, 1]]
        )
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * self.depth_scale_m
        frame = RgbdFrame(
            np.asanyarray(color.get_data()).copy(), depth_m, K, self.T_tcp_cam.copy(), stamp
        )
        self._cached = (number, frame)
        return frame

    def close(self) -> None:
        with contextlib.suppress(RuntimeError):
            self._pipeline.stop()
