"""The path of a sleeve's held edge along a reconstructed arm: from beyond the hand, over the
wrist, along the forearm and the upper arm to the shoulder.

Stations lie along the arm's axis (the registered, bending arm prior), run on straight beyond
the wrist. At each, the held edge sits on the side of the arm given by `up` (base +z, off the
axis), where the surface estimate's cautious distance (its mean less `clearance_std` standard
deviations) equals the opening's clearance: farther out where the estimate is uncertain. The
distance along that ray is found by a few fixed-point steps from the prior's radius.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Distance = Callable[[np.ndarray], np.ndarray]
"""`distance(points_base_m (N, 3)) -> (N,)` cautious signed distance to the arm, m."""


@dataclass(frozen=True)
class SleevePath:
    """Where the held edge goes, base frame.

    Attributes:
        stations_m: (N, 3) axis points, distal first.
        tangents: (N, 3) unit axis directions (towards the shoulder).
        up: (N, 3) unit directions from the axis to the held edge.
        reach_m: (N,) axis to held edge along `up`, m (the arm's estimated radius plus the
            clearance).
        arc_m: (N,) arc length along the axis from the wrist (negative beyond the hand), m.
        arm_length_m: wrist to shoulder along the axis, m.
    """

    stations_m: np.ndarray
    tangents: np.ndarray
    up: np.ndarray
    reach_m: np.ndarray
    arc_m: np.ndarray
    arm_length_m: float

    def held_points(self, offset_m: float = 0.0) -> np.ndarray:
        """(N, 3) held-edge positions, moved `offset_m` farther from the arm, m."""
        return self.stations_m + (self.reach_m + offset_m)[:, None] * self.up

    def fraction(self, index: int) -> float:
        """Share of the arm's length, wrist to shoulder, passed at station `index`."""
        return float(np.clip(self.arc_m[index] / self.arm_length_m, 0.0, 1.0))

    def index_before(self, index: int, back_m: float) -> int:
        """The last station at least `back_m` of arc before station `index`."""
        earlier = np.flatnonzero(self.arc_m <= self.arc_m[index] - back_m)
        return int(earlier[-1]) if len(earlier) else 0


def _polyline_point(axis: np.ndarray, starts: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Points at arc lengths `s_m` on the polyline, straight on beyond both ends."""
    segments = np.diff(axis, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    k = np.clip(np.searchsorted(starts, s_m, side="right") - 1, 0, len(lengths) - 1)
    return axis[k] + (s_m - starts[k])[:, None] * (segments[k] / lengths[k][:, None])


def plan_sleeve_path(
    axis_m: np.ndarray,
    radii_m: np.ndarray,
    distance: Distance,
    clearance_m: float,
    beyond_hand_m: float = 0.06,
    past_shoulder_m: float = 0.0,
    spacing_m: float = 0.02,
    up_hint: tuple[float, float, float] = (0.0, 0.0, 1.0),
    iterations: int = 6,
    hand_clearance_m: float = 0.01,
    hand_region_m: float = 0.06,
) -> SleevePath:
    """The held edge's path (see the module docstring).

    Args:
        axis_m: (K, 3) the arm's axis, wrist first, shoulder last (base frame), m.
        radii_m: (K,) the prior's radius at each axis point, m.
        distance: the surface estimate's cautious signed distance.
        clearance_m: the opening's clearance from the arm, m.
        beyond_hand_m: the path starts this far beyond the wrist, m.
        past_shoulder_m: and ends this far past the shoulder's end (its radius past the
            axis's end), m.
        spacing_m: station spacing along the axis, m.
        up_hint: the side of the arm the edge is held on (made normal to the axis).
        hand_clearance_m: extra clearance over the hand, where an opening catches most: in
            full from the start to `hand_region_m` past the wrist, falling to none over as
            much again, m.
    """
    axis = np.asarray(axis_m, float)
    radii = np.asarray(radii_m, float)
    if axis.ndim != 2 or axis.shape[1] != 3 or len(axis) < 2 or radii.shape != (len(axis),):
        raise ValueError("the arm axis needs (K >= 2, 3) points and K radii")
    if not clearance_m > 0 or not spacing_m > 0:
        raise ValueError("clearance_m and spacing_m must be > 0")
    lengths = np.linalg.norm(np.diff(axis, axis=0), axis=1)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    arm_length = float(lengths.sum())
    # The axis ends at the centres of the arm's end caps: the path runs past the shoulder's.
    arc = np.arange(-beyond_hand_m, arm_length + radii[-1] + past_shoulder_m + 1e-9, spacing_m)
    stations = _polyline_point(axis, starts, arc)
    blend = 1.5 * spacing_m
    chords = _polyline_point(axis, starts, arc + blend) - _polyline_point(axis, starts, arc - blend)
    tangents = chords / np.linalg.norm(chords, axis=1, keepdims=True)
    up = np.asarray(up_hint, float) - (tangents @ np.asarray(up_hint, float))[:, None] * tangents
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    cum = np.concatenate([starts, [arm_length]])
    prior_radius = np.interp(np.clip(arc, 0.0, arm_length), cum, radii)
    # Beyond the hand the ray starts at the wrist's station: the hand is no thinner.
    on_arm = np.clip(arc, 0.0, arm_length)
    ray_stations = _polyline_point(axis, starts, on_arm)
    ray_up = up.copy()
    wanted = clearance_m + hand_clearance_m * np.clip(2.0 - arc / hand_region_m, 0.0, 1.0)
    reach = prior_radius + wanted
    for _ in range(iterations):
        gap = distance(ray_stations + reach[:, None] * ray_up) - wanted
        reach = np.clip(reach - gap, 0.5 * prior_radius, 2.0 * prior_radius + 3 * wanted)
    # Never closer than a neighbour needs: the opening cannot dip between two stations.
    padded = np.pad(reach, 1, mode="edge")
    reach = np.maximum.reduce([padded[:-2], padded[1:-1], padded[2:]])
    return SleevePath(stations, tangents, up, reach, arc, arm_length)
