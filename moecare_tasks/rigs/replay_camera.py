"""A Camera that replays a recorded folder (see moecare_tasks.rigs.recording for the layout).

`frame(i)` gives recorded frame i exactly as recorded (stamp included). `latest()` plays the
recording on a clock: from the first call, the newest frame whose recorded offset from the first
frame has passed, stamped in that clock's time base (start + offset) so that staleness checks
work in a live run; with `loop` it starts over after the last frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from moecare_tasks.rigs.clock import WallClock
from moecare_tasks.rigs.interfaces import Clock, RgbdFrame
from moecare_tasks.rigs.recording import FORMAT


class ReplayCamera:
    """Frames of a recorded session.

    Args:
        folder: the recording.
        clock: paces `latest()`; default the wall clock.
        loop: start over after the last frame (otherwise the last frame stays latest).

    Raises:
        ValueError: the folder is not a readable recording (says what is missing).
    """

    def __init__(self, folder: str | Path, clock: Clock | None = None, loop: bool = False):
        self.folder = Path(folder)
        self.clock = clock or WallClock()
        self.loop = loop
        meta_path, lines_path = self.folder / "camera.json", self.folder / "frames.jsonl"
        if not meta_path.is_file() or not lines_path.is_file():
            raise ValueError(
                f"{self.folder} is not a camera recording: camera.json and frames.jsonl are "
                "needed (write one with moecare_tasks.rigs.recording.record)"
            )
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        self.K = np.asarray(meta["K"], dtype=float)
        self.T_tcp_cam = np.asarray(meta["T_tcp_cam"], dtype=float)
        self.depth_scale_m = float(meta["depth_scale_m"])
        self.size_px = (int(meta["width_px"]), int(meta["height_px"]))
        self.entries = [
            json.loads(line) for line in lines_path.read_text().splitlines() if line.strip()
        ]
        if not self.entries:
            raise ValueError(f"{lines_path} lists no frames")
        self.stamps_s = np.array([entry["stamp_s"] for entry in self.entries])
        self._start_s: float | None = None
        self._cache: tuple[int, RgbdFrame] | None = None

    def __len__(self) -> int:
        return len(self.entries)

    def frame(self, index: int) -> RgbdFrame:
        """Recorded frame `index`, with its recorded stamp."""
        if self._cache and self._cache[0] == index:
            return self._cache[1]
        entry = self.entries[index]
        color = self._read(entry["color"], cv2.IMREAD_COLOR)
        depth = self._read(entry["depth"], cv2.IMREAD_UNCHANGED)
        if depth.dtype != np.uint16:
            raise ValueError(f"{self.folder / entry['depth']} is not a 16-bit depth image")
        frame = RgbdFrame(
            cv2.cvtColor(color, cv2.COLOR_BGR2RGB),
            depth.astype(np.float32) * np.float32(self.depth_scale_m),
            self.K.copy(),
            self.T_tcp_cam.copy(),
            float(entry["stamp_s"]),
        )
        self._cache = (index, frame)
        return frame

    def latest(self) -> RgbdFrame:
        """The frame due now on the clock, stamped in the clock's time base."""
        now = self.clock.now()
        if self._start_s is None:
            self._start_s = now
        offsets = self.stamps_s - self.stamps_s[0]
        elapsed = now - self._start_s
        period = offsets[-1] + (offsets[-1] / max(1, len(offsets) - 1))
        base = 0.0
        if self.loop and period > 0 and elapsed > offsets[-1]:
            base = np.floor(elapsed / period) * period
            elapsed -= base
        index = int(np.searchsorted(offsets, elapsed, side="right") - 1)
        recorded = self.frame(max(index, 0))
        stamp = self._start_s + base + offsets[max(index, 0)]
        return RgbdFrame(recorded.color, recorded.depth_m, recorded.K, recorded.T_tcp_cam, stamp)

    def _read(self, relative: str, flags: int) -> np.ndarray:
        path = self.folder / relative
        image = cv2.imread(str(path), flags)
        if image is None:
            raise ValueError(f"cannot read {path} (listed in frames.jsonl)")
        return image
