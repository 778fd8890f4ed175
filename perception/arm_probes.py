"""Probe stations along an arm: where to touch an arm under a gown, planned on its axis.

The arm's largest unknown is its bend: a probe sent where the forearm would be if the bend
were wrong touches nothing (and an empty press runs its whole depth at the slow press speed),
and one on the prior's rounded ends pins the prior's length, not the arm's. So the probes go
down onto the ridge of the arm (the top of its cross-section, under the gown) at stations
along the axis as registered so far, growing outward from the elbow: the forearm's first
station is close enough to the elbow to be touched whatever the bend, and each later one is
planned on the bend the earlier ones pinned. Stations are fractions of a segment's length
from the elbow (the forearm towards the wrist, the upper arm towards the shoulder).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

ARM_STATIONS: tuple[tuple[str, float], ...] = (
    ("forearm", 0.0),
    ("forearm", 0.2),
    ("upper", 0.3),
    ("forearm", 0.35),
    ("forearm", 0.5),
    ("forearm", 0.65),
    ("forearm", 0.8),
    ("forearm", 0.9),
    ("upper", 0.6),
    ("upper", 0.8),
    ("upper", 0.45),
    ("upper", 0.7),
)
"""(segment, fraction from the elbow) in the order they are probed: the elbow, the forearm
near it and the upper arm (three touches the prior is registered to), then out along the
forearm in steps short enough for the bend the earlier ones pinned, then out along the upper
arm. The farthest stay short of the segments' ends: the ridge pins the bend, not the
lengths, and a station at the prior's wrist on a forearm shorter than the prior's lies past
the arm (the sleeve's path starts far enough beyond the hand for the lengths' spread
instead)."""


STATION_REACH_M = 0.03
"""A station's target is the allowed candidate nearest its ridge point within this, m."""

Allowed = Callable[[np.ndarray, np.ndarray], bool]


def station_point(
    axis_m: np.ndarray, radii_m: np.ndarray, segment: str, fraction: float
) -> np.ndarray:
    """The ridge point (the top, base +z) of a station on an arm's axis, base frame, m.

    Args:
        axis_m: (3, 3) wrist, elbow, shoulder centres, base frame, m.
        radii_m: (3,) radii there, m.
        segment: 'forearm' (elbow towards wrist) or 'upper' (elbow towards shoulder).
        fraction: 0 at the elbow, 1 at the segment's far end.
    """
    if segment not in ("forearm", "upper"):
        raise ValueError(f"an arm station's segment is 'forearm' or 'upper', got {segment!r}")
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"an arm station's fraction is in [0, 1], got {fraction}")
    end = 0 if segment == "forearm" else 2
    centre = axis_m[1] + fraction * (axis_m[end] - axis_m[1])
    radius = radii_m[1] + fraction * (radii_m[end] - radii_m[1])
    return centre + np.array([0.0, 0.0, radius])


def choose_station(
    points_m: np.ndarray,
    normals: np.ndarray,
    in_region: np.ndarray,
    ridge_m: np.ndarray,
    allowed: Allowed,
    min_normal_z: float,
    reach_m: float = STATION_REACH_M,
) -> int | None:
    """Index of the candidate nearest the ridge point `ridge_m` (within `reach_m`, inside the
    region, its normal's z at least `min_normal_z`) that `allowed` accepts, or None."""
    distance = np.linalg.norm(np.asarray(points_m) - np.asarray(ridge_m), axis=1)
    mask = np.asarray(in_region, bool) & (np.asarray(normals)[:, 2] >= min_normal_z)
    mask &= distance <= reach_m
    for i in np.flatnonzero(mask)[np.argsort(distance[mask], kind="stable")]:
        if allowed(points_m[i], normals[i]):
            return int(i)
    return None
