"""Record the simulated rig's wrist camera, replay it: same frames, intrinsics, timestamps, and
the same markers found by the perception chain."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import RgbdFrame, SafetyLimits
from moecare_tasks.rigs.recording import DEFAULT_DEPTH_SCALE_M, Recorder, record
from moecare_tasks.rigs.replay_camera import ReplayCamera
from moecare_tasks.rigs.sim import SimRig, SimRigConfig
from moecare_tasks.sim.camera import CameraConfig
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
