"""Wrist cameras: record the simulated rig's camera and replay it (same frames, intrinsics,
timestamps, and the same markers found by the perception chain); the D405 backend against a
stand-in pyrealsense2 module (the real one is an optional extra, absent here)."""

from __future__ import annotations

import json
import sys
import time
import types

import numpy as np
import pytest

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import RgbdFrame, RigFault, SafetyLimits
from moecare_tasks.rigs.realsense_camera import RealsenseCamera, RealsenseConfig
from moecare_tasks.rigs.recording import DEFAULT_DEPTH_SCALE_M, Recorder, record
from moecare_tasks.rigs.replay_camera import ReplayCamera
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.rig import SimRig
from moecare_tasks.sim.settings import CameraConfig
from perception.keypoints import detect_markers

HOME = np.array([[1.0, 0, 0, 0.45], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.45], [0, 0, 0, 1]])


class Tee:
    """Passes a camera through and keeps every distinct frame it gave."""

    def __init__(self, camera):
        self.camera, self.frames = camera, []

    def latest(self) -> RgbdFrame | None:
        frame = self.camera.latest()
        if frame is not None and (not self.frames or frame.stamp_s > self.frames[-1].stamp_s):
            self.frames.append(frame)
        return frame


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Three half-resolution frames of the simulated rig with the fingers in view."""
    rig = SimRig(SimRigConfig(camera=CameraConfig().resized(424, 240)), SafetyLimits(), HOME)
    rig.tendons.set_goal(np.array([0.003, 0.0, -0.002, 0.0]))
    live = Tee(rig.camera)
    folder = tmp_path_factory.mktemp("recording") / "session"
    count = record(live, folder, step=lambda: rig.step(1 / 30), clock=rig.clock, n_frames=3)
    return folder, live.frames, count


def test_replay_gives_the_recorded_frames_intrinsics_and_timestamps(recorded):
    folder, live, count = recorded
    assert count == 3 and len(live) == 3
    replay = ReplayCamera(folder)
    assert len(replay) == 3
    for i, original in enumerate(live):
        frame = replay.frame(i)
        assert frame.stamp_s == original.stamp_s
        np.testing.assert_array_equal(frame.color, original.color)
        np.testing.assert_array_equal(frame.K, original.K)
        np.testing.assert_array_equal(frame.T_tcp_cam, original.T_tcp_cam)
        assert frame.depth_m.dtype == np.float32
        np.testing.assert_array_equal(frame.depth_m > 0, original.depth_m > 0)
        error = np.abs(frame.depth_m - original.depth_m).max()
        assert error <= DEFAULT_DEPTH_SCALE_M / 2 + 1e-6


def test_replayed_frames_give_the_same_markers_as_the_live_camera(recorded):
    folder, live, _ = recorded
    replay = ReplayCamera(folder)
    for i, original in enumerate(live):
        expected = detect_markers(original.color, original.depth_m, original.K)
        found = detect_markers(*_images(replay.frame(i)))
        assert len(expected) >= 4  # the fingers' markers are in view
        assert found.shape == expected.shape
        order = [np.argmin(np.linalg.norm(expected - point, axis=1)) for point in found]
        np.testing.assert_allclose(found, expected[order], atol=2e-4)


def _images(frame: RgbdFrame):
    return frame.color, frame.depth_m, frame.K


def test_latest_plays_the_recording_on_a_clock(recorded):
    folder, live, _ = recorded
    clock = SimClock(start_s=100.0)
    replay = ReplayCamera(folder, clock)
    offsets = [f.stamp_s - live[0].stamp_s for f in live]
    first = replay.latest()
    assert first.stamp_s == 100.0
    np.testing.assert_array_equal(first.color, live[0].color)
    clock.advance(offsets[1] + 1e-6)
    second = replay.latest()
    np.testing.assert_array_equal(second.color, live[1].color)
    assert second.stamp_s == pytest.approx(100.0 + offsets[1])
    clock.advance(10.0)
    np.testing.assert_array_equal(replay.latest().color, live[-1].color)  # stays on the last


def test_looping_replay_stays_fresh(recorded):
    folder, _, _ = recorded
    clock = SimClock()
    replay = ReplayCamera(folder, clock, loop=True)
    replay.latest()
    for _ in range(40):
        clock.advance(0.05)
        assert clock.now() - replay.latest().stamp_s < 0.1


def test_interrupted_recording_keeps_its_frames(tmp_path):
    frame = RgbdFrame(
        np.full((4, 6, 3), 200, np.uint8),
        np.full((4, 6), 0.25, np.float32),
        np.array([[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]]),
        np.eye(4),
        1.5,
    )
    recorder = Recorder(tmp_path / "cut")
    recorder.write(frame)  # never closed: the process "died" here
    replay = ReplayCamera(tmp_path / "cut")
    assert len(replay) == 1 and replay.frame(0).stamp_s == 1.5
    assert replay.frame(0).depth_m[0, 0] == pytest.approx(0.25, abs=1e-4)


def test_record_refuses_to_overwrite_and_reports_missing_frames(recorded, tmp_path):
    folder, _, _ = recorded
    with pytest.raises(ValueError, match="already holds a recording"):
        Recorder(folder)

    class Dark:
        def latest(self):
            return None

    clock = SimClock()
    with pytest.raises(TimeoutError, match="only 0 of 2 frames"):
        record(
            Dark(),
            tmp_path / "dark",
            step=lambda: clock.advance(0.1),
            clock=clock,
            n_frames=2,
            timeout_s=1.0,
        )


def test_replay_of_a_folder_that_is_not_a_recording(tmp_path):
    with pytest.raises(ValueError, match=r"camera.json and frames.jsonl are needed"):
        ReplayCamera(tmp_path)
    Recorder(tmp_path / "bad").close()
    (tmp_path / "bad" / "camera.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="expected 'moecare-rgbd-1'"):
        ReplayCamera(tmp_path / "bad")


# -- the D405 backend ---------------------------------------------------------------------


def test_without_pyrealsense2_the_camera_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as if not installed
    with pytest.raises(RigFault, match=r"pip install pyrealsense2"):
        RealsenseCamera(RealsenseConfig())


def fake_pyrealsense2(serials: list[str]) -> types.ModuleType:
    """The part of pyrealsense2's API the backend uses; `pipeline.emit` delivers a frameset."""
    rs = types.ModuleType("pyrealsense2")
    rs.stream = types.SimpleNamespace(color="color", depth="depth")
    rs.format = types.SimpleNamespace(z16="z16", rgb8="rgb8")
    rs.camera_info = types.SimpleNamespace(serial_number="serial")
    rs.timestamp_domain = types.SimpleNamespace(global_time="global", system_time="system")
    intrinsics = types.SimpleNamespace(fx=420.0, fy=421.0, ppx=423.5, ppy=239.5)

    class Image:
        def __init__(self, data):
            self.data = data
            profile = types.SimpleNamespace(get_intrinsics=lambda: intrinsics)
            self.profile = types.SimpleNamespace(as_video_stream_profile=lambda: profile)

        def get_data(self):
            return self.data

    class Frameset:
        def __init__(self, number, color, depth, stamp_ms):
            self.number, self.color, self.depth, self.stamp_ms = number, color, depth, stamp_ms
            self.kept = False

        def as_frameset(self):
            return self

        def keep(self):
            self.kept = True

        def get_frame_timestamp_domain(self):
            return "global"

        def get_timestamp(self):
            return self.stamp_ms

        def get_frame_number(self):
            return self.number

        def get_color_frame(self):
            return Image(self.color)

        def get_depth_frame(self):
            return Image(self.depth)

    class Align:
        def __init__(self, to):
            assert to == "color"
            self.processed = 0

        def process(self, frameset):
            self.processed += 1
            return frameset

    class Config:
        def __init__(self):
            self.device, self.streams = None, []

        def enable_device(self, serial):
            self.device = serial

        def enable_stream(self, *args):
            self.streams.append(args)

    class Pipeline:
        def start(self, config, callback):
            self.config, self.callback = config, callback
            rs.last_pipeline = self
            self.emit(1)
            sensor = types.SimpleNamespace(get_depth_scale=lambda: 1e-4)
            device = types.SimpleNamespace(first_depth_sensor=lambda: sensor)
            return types.SimpleNamespace(get_device=lambda: device)

        def emit(self, number, age_s=0.0):
            color = np.full((4, 6, 3), number, np.uint8)
            depth = np.full((4, 6), 1000 * number, np.uint16)
            self.callback(Frameset(number, color, depth, (time.time() - age_s) * 1000.0))

        def stop(self):
            self.stopped = True

    devices = [types.SimpleNamespace(get_info=lambda key, s=s: s) for s in serials]
    rs.context = lambda: types.SimpleNamespace(devices=devices)
    rs.config, rs.pipeline, rs.align = Config, Pipeline, Align
    return rs


def test_d405_frames_are_aligned_scaled_stamped_and_always_the_newest(monkeypatch):
    rs = fake_pyrealsense2(["123456789012"])
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    clock = SimClock(start_s=50.0)
    camera = RealsenseCamera(RealsenseConfig(serial="123456789012", fps=60), clock)
    pipeline = rs.last_pipeline
    assert pipeline.config.device == "123456789012"
    assert ("depth", 848, 480, "z16", 60) in pipeline.config.streams
    pipeline.emit(2)
    pipeline.emit(3, age_s=0.02)  # newer framesets replace older ones: one slot
    frame = camera.latest()
    assert frame.color[0, 0, 0] == 3
    np.testing.assert_allclose(frame.depth_m, 0.3, rtol=1e-6)
    np.testing.assert_allclose(frame.K, [[420.0, 0, 423.5], [0, 421.0, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(frame.T_tcp_cam, RealsenseConfig().T_tcp_cam)
    assert frame.stamp_s == pytest.approx(50.0 - 0.02, abs=0.01)  # capture time on the clock
    assert camera.latest() is frame and camera._align.processed == 1  # aligned once per frame
    camera.close()
    assert pipeline.stopped


def test_d405_with_another_serial_lists_the_connected_ones(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2(["111"]))
    with pytest.raises(
        RigFault, match=r"no RealSense camera with serial 222; connected: \['111'\]"
    ):
        RealsenseCamera(RealsenseConfig(serial="222"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake_pyrealsense2([]))
    with pytest.raises(RigFault, match="no RealSense camera is connected"):
        RealsenseCamera(RealsenseConfig())
