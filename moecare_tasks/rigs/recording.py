"""Record wrist-camera frames from any Camera backend into a folder that `ReplayCamera` reads.

Folder layout (one recorded session):

    camera.json    {"format": "moecare-rgbd-1", "width_px", "height_px", "depth_scale_m",
                    "K": 3x3, "T_tcp_cam": 4x4}
    frames.jsonl   one line per frame: {"index", "stamp_s", "color", "depth"}
    color/000000.png   8-bit RGB
    depth/000000.png   16-bit depth in units of depth_scale_m (0: no reading)

Each frame's images are written before its line in frames.jsonl, and the line is flushed, so an
interrupted recording keeps every frame it listed. The default depth unit (0.1 mm) is the
D405's own; 65535 units (6.5 m) is far beyond its range.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from moecare_tasks.rigs.interfaces import Camera, Clock, RgbdFrame

FORMAT = "moecare-rgbd-1"
DEFAULT_DEPTH_SCALE_M = 1e-4


class Recorder:
    """Writes frames into `out_dir` (which must not hold a recording already)."""

    def __init__(self, out_dir: str | Path, depth_scale_m: float = DEFAULT_DEPTH_SCALE_M):
        if depth_scale_m <= 0:
            raise ValueError("depth_scale_m must be positive")
        self.out_dir = Path(out_dir)
        if (self.out_dir / "frames.jsonl").exists():
            raise ValueError(f"{self.out_dir} already holds a recording; choose a new folder")
        (self.out_dir / "color").mkdir(parents=True, exist_ok=True)
        (self.out_dir / "depth").mkdir(exist_ok=True)
        self.depth_scale_m = depth_scale_m
        self.count = 0
        self._camera: tuple[np.ndarray, np.ndarray, tuple[int, int]] | None = None
        self._lines = (self.out_dir / "frames.jsonl").open("w", encoding="utf-8")

    def write(self, frame: RgbdFrame) -> None:
        """Append one frame."""
        height, width = frame.depth_m.shape
        if self._camera is None:
            self._camera = (frame.K.copy(), frame.T_tcp_cam.copy(), (width, height))
            meta = {
                "format": FORMAT,
                "width_px": width,
                "height_px": height,
                "depth_scale_m": self.depth_scale_m,
                "K": frame.K.tolist(),
                "T_tcp_cam": frame.T_tcp_cam.tolist(),
            }
            (self.out_dir / "camera.json").write_text(json.dumps(meta, indent=2) + "\n")
        K, T, size = self._camera
        if (width, height) != size or not (
            np.array_equal(frame.K, K) and np.array_equal(frame.T_tcp_cam, T)
        ):
            raise ValueError("the camera's size, intrinsics or T_tcp_cam changed mid-recording")
        name = f"{self.count:06d}.png"
        depth = np.round(np.nan_to_num(frame.depth_m, nan=0.0) / self.depth_scale_m)
        depth_units = np.clip(depth, 0, np.iinfo(np.uint16).max).astype(np.uint16)
        _imwrite(self.out_dir / "color" / name, cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        _imwrite(self.out_dir / "depth" / name, depth_units)
        line = {
            "index": self.count,
            "stamp_s": float(frame.stamp_s),
            "color": f"color/{name}",
            "depth": f"depth/{name}",
        }
        self._lines.write(json.dumps(line) + "\n")
        self._lines.flush()
        self.count += 1

    def close(self) -> None:
        self._lines.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def record(
    camera: Camera,
    out_dir: str | Path,
    *,
    step: Callable[[], None],
    clock: Clock,
    n_frames: int | None = None,
    duration_s: float | None = None,
    timeout_s: float = 30.0,
    depth_scale_m: float = DEFAULT_DEPTH_SCALE_M,
) -> int:
    """Record every new frame of `camera` until `n_frames` are written or `duration_s` passes.

    Args:
        step: advances the world between polls: `lambda: rig.step(dt_s)` for a simulated rig,
            a short sleep for a real camera.
        clock: the time `duration_s` and `timeout_s` are measured on (the rig's clock).
        timeout_s: give up after this long (clock time) without reaching `n_frames`, s.

    Returns:
        The number of frames written.

    Raises:
        ValueError: neither n_frames nor duration_s given, or the folder holds a recording.
        TimeoutError: `n_frames` were not reached within `timeout_s`.
    """
    if n_frames is None and duration_s is None:
        raise ValueError("give n_frames or duration_s")
    if n_frames is not None and n_frames < 1:
        raise ValueError("n_frames must be at least 1")
    start = clock.now()
    limit_s = duration_s if duration_s is not None else timeout_s
    last_stamp = -np.inf
    with Recorder(out_dir, depth_scale_m) as recorder:
        while clock.now() - start < limit_s:
            frame = camera.latest()
            if frame is not None and frame.stamp_s > last_stamp:
                recorder.write(frame)
                last_stamp = frame.stamp_s
                if n_frames is not None and recorder.count >= n_frames:
                    return recorder.count
            step()
        if duration_s is None:
            raise TimeoutError(
                f"only {recorder.count} of {n_frames} frames arrived within {timeout_s} s"
            )
        return recorder.count
