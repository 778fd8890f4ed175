"""Tests of marker keypoints (segmentation, back-projection, DBSCAN) and marker identities."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.keypoints import KeypointConfig, detect_markers, red_mask
from perception.marker_tracking import MarkerTracker, TrackingConfig

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
H, W = 480, 640
RADIUS_M = 0.0025
MARKER_RGB = (200, 22, 18)
BACKGROUND_RGB = (215, 210, 200)


def plane_points(normal: np.ndarray, offset_m: float) -> np.ndarray:
    """Camera-frame points (H, W, 3) where each pixel's ray meets the plane n.x = offset."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return rays * (offset_m / (rays @ normal))[..., None]


def render(
    centres_cam_m: np.ndarray, normal=(0.0, 0.3, -1.0), offset_m: float = -0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour, depth and the points of a plane carrying red discs around the given centres
    (each projected onto the plane first); returns the projected centres too."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    offset = offset_m / np.linalg.norm(normal)
    points = plane_points(n, offset)
    centres = centres_cam_m - ((centres_cam_m @ n) - offset)[:, None] * n
    color = np.empty((H, W, 3), np.uint8)
    color[:] = BACKGROUND_RGB
    d2 = ((points[:, :, None, :] - centres[None, None]) ** 2).sum(-1)
    color[d2.min(axis=2) <= RADIUS_M**2] = MARKER_RGB
    return color, points[..., 2].astype(np.float32), centres


def layout() -> np.ndarray:
    """14 marker centres (two rows of 7, 10 mm apart, 30 mm between the rows), camera frame."""
    z = np.linspace(-0.03, 0.03, 7)
    return np.array([[x, y, 0.1] for x in (-0.015, 0.015) for y in z])


def match_error_m(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance from each true centre to the nearest detection."""
    return np.linalg.norm(truth[:, None] - found[None], axis=2).min(axis=1)


def test_red_mask_takes_both_ends_of_the_hue_circle() -> None:
    hsv = np.array(
        [[[0, 230, 200], [5, 230, 200], [176, 230, 200], [12, 230, 200], [0, 60, 200]]],
        np.uint8,
    )  # hue 0, 10, 352 deg (red); 24 deg (orange); pale red
    color = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    mask = red_mask(color, KeypointConfig(open_px=0, close_px=0))
    np.testing.assert_array_equal(mask[0], [True, True, True, False, False])


def test_exact_recovery_on_a_clean_frame() -> None:
    color, depth, truth = render(layout())
    found = detect_markers(color, depth, K)
    assert found.shape == (14, 3)
    assert match_error_m(found, truth).max() < 0.1e-3
    # No two detections belong to one marker.
    assert len(np.unique(np.argmin(np.linalg.norm(truth[:, None] - found[None], axis=2), 0))) == 14


def test_red_specks_and_blobs_are_not_markers() -> None:
    color, depth, truth = render(layout())
    color[20:22, 30:32] = MARKER_RGB  # a 2 px speck
    color[400:406, 40:46] = MARKER_RGB  # a 6 px square (1.2 mm at 10 cm)
    cv2.circle(color, (560, 80), 40, MARKER_RGB, -1)  # a red patch 16 mm across
    cv2.line(color, (20, 300), (200, 470), MARKER_RGB, 3)  # a red strand
    rng = np.random.default_rng(0)
    noise = rng.random((H, W)) < 0.002  # salt: isolated red pixels
    color[noise] = MARKER_RGB
    found = detect_markers(color, depth, K)
    assert len(found) == 14
    assert match_error_m(found, truth).max() < 0.1e-3


def test_depth_holes_are_tolerated_and_markers_without_depth_are_not_guessed() -> None:
    color, depth, truth = render(layout())
    rng = np.random.default_rng(1)
    depth[rng.random((H, W)) < 0.3] = 0.0  # scattered holes
    u, v = (K[:2, :2] @ (truth[0, :2] / truth[0, 2]) + K[:2, 2]).round().astype(int)
    depth[v - 2 : v + 3, :] = 0.0  # a band without depth through marker 0
    u, v = (K[:2, :2] @ (truth[9, :2] / truth[9, 2]) + K[:2, 2]).round().astype(int)
    depth[v - 20 : v + 21, u - 20 : u + 21] = 0.0  # marker 9 without any depth
    found = detect_markers(color, depth, K)
    assert len(found) == 13
    error = match_error_m(found, np.delete(truth, 9, axis=0))
    assert error.max() < 0.25e-3


def test_identities_after_occlusion_and_return() -> None:
    start = layout()
    tracker = MarkerTracker(start, TrackingConfig(gate_m=0.004, reacquire_gate_m=0.005))
    rng = np.random.default_rng(2)
    hidden = {3: range(5, 12), 10: range(4, 9), 11: range(4, 9)}
    for frame in range(16):
        # The second row bends away, 0.4 mm per frame at its far end; all drift 0.2 mm/frame.
        truth = start.copy()
        truth[7:, 2] += 0.4e-3 * frame * np.linspace(0, 1, 7)
        truth[:, 0] += 0.2e-3 * frame
        seen = [i for i in range(14) if frame not in hidden.get(i, ())]
        detections = truth[seen] + rng.normal(0, 0.05e-3, (len(seen), 3))
        extra = truth[12] + [0.0, 0.0, 0.009] if frame % 2 else truth[0] + [0.02, 0.0, 0.0]
        detections = np.vstack([detections, extra])  # a spurious detection each frame
        order = rng.permutation(len(detections))
        markers = tracker.update(detections[order])
        np.testing.assert_array_equal(markers.visible, [i in seen for i in range(14)])
        assert np.all(np.isnan(markers.positions_cam_m[~markers.visible]))
        error = np.linalg.norm(markers.positions_cam_m[seen] - truth[seen], axis=1)
        assert error.max() < 0.3e-3, f"frame {frame}: a marker took a wrong detection"


def test_caller_prediction_is_used_for_a_returning_marker() -> None:
    start = layout()
    tracker = MarkerTracker(start, TrackingConfig(neighbours=0))
    tracker.update(np.delete(start, 5, axis=0))  # marker 5 hidden
    moved = start.copy()
    moved[5, 1] += 0.008  # it came back 8 mm away: outside the gate of its own prediction
    markers = tracker.update(moved)
    assert not markers.visible[5]
    prediction = np.full_like(start, np.nan)
    prediction[5] = moved[5] + 0.001
    markers = tracker.update(moved, predicted_cam_m=prediction)
    assert markers.visible.all()
    np.testing.assert_allclose(markers.positions_cam_m, moved)


def test_rendered_sequence_with_a_hair_over_a_marker() -> None:
    start = render(layout())[2]  # the marker centres on the plane
    tracker = MarkerTracker(start)
    for frame in range(6):
        color, depth, truth = render(start, offset_m=-0.1 - 0.5e-3 * frame)
        if frame in (2, 3):  # a dark hair lock covers marker 4
            u, v = (K[:2, :2] @ (truth[4, :2] / truth[4, 2]) + K[:2, 2]).round().astype(int)
            cv2.line(color, (u - 30, v - 30), (u + 30, v + 30), (60, 40, 25), 18)
        markers = tracker.update(detect_markers(color, depth, K))
        expected = np.ones(14, bool)
        expected[4] = frame not in (2, 3)
        np.testing.assert_array_equal(markers.visible, expected)
        error = np.linalg.norm(markers.positions_cam_m[expected] - truth[expected], axis=1)
        assert error.max() < 0.15e-3  # well below a pixel (0.2 mm here)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="uint8"):
        red_mask(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="match"):
        detect_markers(np.zeros((4, 4, 3), np.uint8), np.zeros((5, 4), np.float32), K)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        MarkerTracker(np.zeros((3, 2)))
