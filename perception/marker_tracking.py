"""Marker identities from frame to frame: gated optimal assignment, missing and returning markers.

Each frame's unordered detections are matched to a prediction of every marker by an optimal
assignment (scipy's linear_sum_assignment) on distance, with a gate: a detection farther than the
gate from a marker's prediction can never be that marker. The first prediction is the undeformed
pose (the template markers in the camera frame). A marker tracked in the last frame is predicted
where it was (or where the caller predicts it, e.g. from the last shape fit); a missing marker is
predicted at its last known position moved as its tracked neighbours (nearest in the template)
have moved since it was lost, and is matched with a wider gate, so a marker that comes back is
re-identified. A marker without a detection within its gate is reported missing (NaN), never
guessed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from perception.service import Markers


@dataclass(frozen=True)
class TrackingConfig:
    """Marker identification settings.

    Attributes:
        gate_m: largest distance between a tracked marker's prediction and its detection, m
            (keep it below half the marker spacing).
        reacquire_gate_m: the same for a marker that was missing, m.
        neighbours: markers (nearest in the template) whose motion predicts a missing one.
    """

    gate_m: float = 0.004
    reacquire_gate_m: float = 0.005
    neighbours: int = 2


class MarkerTracker:
    """Gives the detections of each frame their marker identities.

    Args:
        initial_positions_cam_m: (M, 3) marker positions in the undeformed pose, camera frame.
        config: gates and prediction settings.
    """

    def __init__(
        self, initial_positions_cam_m: np.ndarray, config: TrackingConfig = TrackingConfig()
    ) -> None:
        initial = np.array(initial_positions_cam_m, dtype=float)
        if initial.ndim != 2 or initial.shape[1] != 3 or not np.all(np.isfinite(initial)):
            raise ValueError(f"initial_positions_cam_m must be finite (M, 3), got {initial.shape}")
        if config.gate_m <= 0 or config.reacquire_gate_m <= 0 or config.neighbours < 0:
            raise ValueError("gates must be > 0 m and neighbours >= 0")
        self.config = config
        M = len(initial)
        d = np.linalg.norm(initial[:, None] - initial[None], axis=2)
        np.fill_diagonal(d, np.inf)
        self._neighbours = np.argsort(d, axis=1)[:, : min(config.neighbours, M - 1)]
        self.reset(initial)

    def reset(self, initial_positions_cam_m: np.ndarray) -> None:
        """Start again from the undeformed pose (M, 3), every marker taken as tracked."""
        self._last = np.array(initial_positions_cam_m, dtype=float)
        self._tracked = np.ones(len(self._last), dtype=bool)
        self._anchor = np.repeat(self._last[None], len(self._last), axis=0)

    @property
    def last_known_cam_m(self) -> np.ndarray:
        """(M, 3) where each marker was last seen (the initial pose until then)."""
        return self._last.copy()

    def predict(self) -> np.ndarray:
        """(M, 3) predicted marker positions for the next frame, camera frame."""
        prediction = self._last.copy()
        for i in np.flatnonzero(~self._tracked):
            nbrs = self._neighbours[i][self._tracked[self._neighbours[i]]]
            if len(nbrs):
                prediction[i] += (self._last[nbrs] - self._anchor[i, nbrs]).mean(axis=0)
        return prediction

    def prediction(self, predicted_cam_m: np.ndarray | None = None) -> np.ndarray:
        """(M, 3) where `update` will look for each marker: `predict()`, replaced by the rows
        of `predicted_cam_m` (M, 3) that are finite."""
        prediction = self.predict()
        if predicted_cam_m is not None:
            given = np.asarray(predicted_cam_m, dtype=float)
            if given.shape != prediction.shape:
                raise ValueError(f"predicted_cam_m must be {prediction.shape}, got {given.shape}")
            usable = np.all(np.isfinite(given), axis=1)
            prediction[usable] = given[usable]
        return prediction

    def update(
        self, detections_cam_m: np.ndarray, predicted_cam_m: np.ndarray | None = None
    ) -> Markers:
        """Identify one frame's detections.

        Args:
            detections_cam_m: (N, 3) unordered marker centres, camera frame (N may be 0).
            predicted_cam_m: (M, 3) optional better predictions (e.g. the handle vertices of the
                last shape fit, in the camera frame); NaN rows fall back to the tracker's own.

        Returns:
            The markers of this frame: positions (NaN where missing) and visibility.
        """
        detections = np.asarray(detections_cam_m, dtype=float).reshape(-1, 3)
        prediction = self.prediction(predicted_cam_m)
        M = len(prediction)
        positions = np.full((M, 3), np.nan)
        visible = np.zeros(M, dtype=bool)
        if len(detections):
            distance = np.linalg.norm(prediction[:, None] - detections[None], axis=2)
            gate = np.where(self._tracked, self.config.gate_m, self.config.reacquire_gate_m)
            inside = distance <= gate[:, None]
            # Pairs outside the gate cost more than any set of pairs inside, so the assignment
            # first maximises the number of gated matches, then minimises their total distance.
            cost = np.where(inside, distance, 1e3 * (1.0 + gate.max() * M))
            rows, cols = linear_sum_assignment(cost)
            keep = inside[rows, cols]
            rows, cols = rows[keep], cols[keep]
            positions[rows] = detections[cols]
            visible[rows] = True
        lost = self._tracked & ~visible
        self._anchor[lost] = self._last
        self._last[visible] = positions[visible]
        self._tracked = visible
        return Markers(positions_cam_m=positions, visible=visible)
