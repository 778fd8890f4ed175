"""Named parts of a task's subject, for limiting probes to a region ("three on the forehead").

A region is a predicate on points in the subject frame (head: x to the nose, y to the left
ear, z up; arm: elbow at the origin, shoulder along -x, forearm in the x-y plane), defined
against the task prior so that it follows the prior as it is registered to the contacts:

- head regions by the direction from the middle of the prior's bounds (scale-free, so they
  fit any head, and a sphere standing in for one);
- arm regions by where a point projects on the prior's axis (shoulder, elbow, wrist);
- a `SphereRegion`: the points within a radius of a centre, both in the subject frame, m.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the priors load open3d, which the CLI's light commands must not
    from perception.priors import SdfPrior


@dataclass(frozen=True)
class SphereRegion:
    """The subject-frame points within `radius_m` of `center_m`, m."""

    center_m: tuple[float, float, float]
    radius_m: float

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"a region sphere needs a radius > 0 m, got {self.radius_m}")


ProbeRegion = str | SphereRegion

HEAD_REGIONS: dict[str, tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "crown": ("the top of the head", lambda d: d[:, 2] >= 0.8),
    "forehead": (
        "the front, above the brow",
        lambda d: (d[:, 0] >= 0.5) & (d[:, 2] >= 0.25) & (np.abs(d[:, 1]) <= 0.5),
    ),
    "temples": (
        "both sides in front of and above the ears",
        lambda d: (np.abs(d[:, 1]) >= 0.6) & (d[:, 0] >= -0.1) & (d[:, 2] >= 0.0),
    ),
    "back": ("the back of the head, above the nape", lambda d: (d[:, 0] <= -0.6) & (d[:, 2] >= 0)),
    "nape": ("the back of the head, low", lambda d: (d[:, 0] <= -0.5) & (d[:, 2] < 0.0)),
}
"""Head regions: (description, predicate on unit directions from the head's middle)."""

ARM_REGIONS: dict[str, tuple[str, str, float, float]] = {
    "arm": ("shoulder to wrist, without the prior's rounded ends", "span", 0.0, 1.0),
    "shoulder": ("the upper arm's shoulder end", "upper", 0.0, 0.15),
    "upper_arm": ("between shoulder and elbow", "upper", 0.15, 0.85),
    "elbow": ("around the elbow", "elbow", 0.0, 0.0),
    "forearm": ("between elbow and wrist", "forearm", 0.15, 0.8),
    "wrist": ("the forearm's wrist end", "forearm", 0.8, 1.0),
}
"""Arm regions: (description, axis segment, from, to as fractions of its length from the
shoulder on the upper arm and from the elbow on the forearm). The 'span' is the whole arm
less the caps past the shoulder and the wrist, which a person does not have (the shoulder
goes on into the trunk, the wrist into the hand): a probe there touches nothing or pins the
prior's length, not the arm's."""

ELBOW_M = 0.05
"""Points projecting within this distance of the elbow along the axis form the elbow, m."""

REGION_NAMES = (*HEAD_REGIONS, *ARM_REGIONS)


def describe_regions() -> str:
    """'crown (the top of the head), ...' for catalogues and errors."""
    docs = {name: doc for name, (doc, *_) in {**HEAD_REGIONS, **ARM_REGIONS}.items()}
    return ", ".join(f"{name} ({doc})" for name, doc in docs.items())


def region_mask(region: ProbeRegion, points_subject_m: np.ndarray, prior: SdfPrior) -> np.ndarray:
    """(N,) bool: which subject-frame points lie in `region` of the task prior `prior`.

    Raises:
        ValueError: an unknown name, or an arm region on a prior without an arm's axis.
    """
    points = np.asarray(points_subject_m, dtype=np.float64).reshape(-1, 3)
    if isinstance(region, SphereRegion):
        distance = np.linalg.norm(points - np.asarray(region.center_m), axis=1)
        return distance <= region.radius_m
    if region in HEAD_REGIONS:
        lo, hi = prior.bounds_m()
        offset = points - 0.5 * (np.asarray(lo) + np.asarray(hi))
        norm = np.linalg.norm(offset, axis=1, keepdims=True)
        directions = offset / np.maximum(norm, 1e-12)
        return np.asarray(HEAD_REGIONS[region][1](directions), dtype=bool)
    if region in ARM_REGIONS:
        axis = getattr(prior, "axis_m", None)
        if axis is None or len(axis) != 3:
            raise ValueError(
                f"region '{region}' is a part of an arm; this task's prior has no arm axis"
            )
        return _arm_mask(region, points, np.asarray(axis))
    raise ValueError(f"unknown region '{region}'; valid: {', '.join(REGION_NAMES)}")


def _arm_mask(region: str, points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    shoulder, elbow, wrist = axis
    _, segment, start, end = ARM_REGIONS[region]
    t_upper, d_upper = _project(points, shoulder, elbow)
    t_fore, d_fore = _project(points, elbow, wrist)
    on_upper = d_upper <= d_fore
    if segment == "span":
        past_shoulder = _along(points, shoulder, elbow) < 0.0
        past_wrist = _along(points, elbow, wrist) > 1.0
        return np.where(on_upper, ~past_shoulder, ~past_wrist)
    if segment == "elbow":
        along_upper = (1.0 - t_upper) * np.linalg.norm(elbow - shoulder)
        along_fore = t_fore * np.linalg.norm(wrist - elbow)
        return np.where(on_upper, along_upper, along_fore) <= ELBOW_M
    t, mine = (t_upper, on_upper) if segment == "upper" else (t_fore, ~on_upper)
    return mine & (t >= start) & (t <= end)


def _along(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Where each point projects on the line a→b: 0 at a, 1 at b, unclamped."""
    ab = b - a
    return (points - a) @ ab / (ab @ ab)


def _project(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t in [0, 1] along a→b, distance to the segment) of each point."""
    t = np.clip(_along(points, a, b), 0.0, 1.0)
    return t, np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1)
