"""Ways of the arm for the motion skills: legs, the ways to a stand-off (through the home
height or straight across), the ways back off the subject, and what a skill checks of a way
before it takes one (its time, the fingers' clearance, whether the arm can take it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from skills.poses import (
    finger_axis_points,
    poses_along,
    position_error_m,
    transit_pose,
    translated_along_tool_z,
)

ARRIVAL_TOLERANCE_M = 5e-4
"""A motion has arrived where the TCP is within this of its goal, m."""
# A level back-off is offered where the tool axis has at least this horizontal part (of 1).
LEVEL_BACK_OFF_MIN = 0.3
OFF_NORMAL_DEG = (30.0, 60.0, 75.0)
"""Tilts from the surface's normal of the last ways off the subject, degrees."""


@dataclass(frozen=True)
class Leg:
    """One move of a motion skill: a straight line to `pose`, or a joint-space transit, at
    `speed_mps` (the skill's speed when None)."""

    pose: np.ndarray
    joint: bool = False
    speed_mps: float | None = None


def slowed_near_surface(
    T_start: np.ndarray,
    legs: list[Leg],
    clearance: Callable[[np.ndarray], np.ndarray],
    fingers: Callable[[np.ndarray], np.ndarray],
    near_m: float,
    near_speed_mps: float,
    spacing_m: float = 0.005,
) -> list[Leg]:
    """The legs with every straight stretch where the fingers come within `near_m` of the
    surface (by `clearance(points) -> (N,) m`) split off and taken at `near_speed_mps`.

    Args:
        T_start: the TCP pose the first leg starts from.
        fingers: `fingers(T_base_tcp) -> (n, 3)` points on the fingers for a TCP pose.
    """
    out: list[Leg] = []
    previous = T_start
    for leg in legs:
        start, previous = previous, leg.pose
        length = position_error_m(start, leg.pose)
        if leg.joint or length < spacing_m:
            out.append(leg)
            continue
        poses = poses_along(start, leg.pose, spacing_m)
        points = np.concatenate([fingers(T) for T in poses])
        near = clearance(points).reshape(len(poses), -1).min(axis=1) < near_m
        # A stretch is near if either of its ends is; consecutive stretches alike are one leg.
        stretch_near = near[:-1] | near[1:]
        ends = [*np.flatnonzero(stretch_near[1:] != stretch_near[:-1]) + 1, len(stretch_near)]
        for end, is_near in zip(ends, stretch_near[np.array(ends) - 1], strict=True):
            speed = leg.speed_mps
            if is_near:
                speed = near_speed_mps if speed is None else min(near_speed_mps, speed)
            pose = leg.pose if end == len(stretch_near) else poses[end]
            out.append(Leg(pose, speed_mps=speed))
    return out


def lifted_to(T_base_tcp: np.ndarray, height_m: float) -> Leg | None:
    """A straight rise (orientation kept) to `height_m`, or None if already that high."""
    if T_base_tcp[2, 3] >= height_m - ARRIVAL_TOLERANCE_M:
        return None
    return Leg(transit_pose(T_base_tcp, height_m))


def transit_legs(
    here: np.ndarray,
    standoff: np.ndarray,
    home: np.ndarray,
    via_home: bool,
    approach_m: float = 0.0,
    straight_across: bool = False,
) -> list[Leg]:
    """The way to a stand-off pose at the home height (taken to be clear of the subject):
    straight up from `here`, a joint move (through `home` when `via_home`; a straight line
    with `straight_across`) to above the stand-off, straight down to it; with `approach_m`,
    down to that far back along the approach from the stand-off, then straight along the
    approach to it (so that beside a subject the fingers come at it head-on, not down along
    its side)."""
    height = float(home[2, 3])
    lift = lifted_to(here, height)
    back = translated_along_tool_z(standoff, -approach_m) if approach_m > 0 else standoff
    above = transit_pose(back, height)
    legs = [Leg(home, joint=True)] if via_home else []
    legs.append(Leg(above, joint=not straight_across or via_home))
    if above[2, 3] > back[2, 3]:
        legs.append(Leg(back))
    if approach_m > 0:
        legs.append(Leg(standoff))
    if lift is not None:
        legs.insert(0, lift)
    return legs


def hop_legs(here: np.ndarray, standoff: np.ndarray, approach_m: float) -> list[list[Leg]]:
    """Ways straight across to a stand-off without rising to the home height, shortest
    first: straight to `approach_m` back along the approach from the stand-off and along the
    approach to it; then the same after backing off `approach_m` up the tool axis from
    `here` (the way the fingers left the last probe)."""
    if approach_m <= 0:
        return [[Leg(standoff)]]
    last = [Leg(translated_along_tool_z(standoff, -approach_m)), Leg(standoff)]
    return [last, [Leg(translated_along_tool_z(here, -approach_m)), *last]]


def _level_tool_axis(T_base_tcp: np.ndarray) -> np.ndarray | None:
    """The unit horizontal part of the tool z axis, None where it is under
    `LEVEL_BACK_OFF_MIN` (the tool points nearly straight up or down)."""
    level = T_base_tcp[:3, 2] * [1.0, 1.0, 0.0]
    norm = float(np.linalg.norm(level))
    return level / norm if norm > LEVEL_BACK_OFF_MIN else None


def backed_off(
    here: np.ndarray, distance_m: float, away: np.ndarray | None = None
) -> list[np.ndarray]:
    """Poses to back off to from `here`, orientation kept: `distance_m` and half as far (near
    the base the arm may not reach as far back) up the tool axis, along the unit direction
    `away` where given, and level, against the tool axis's horizontal part (up the axis goes
    down where the fingers point up, under the back of a head, and may leave the workspace);
    none for a `distance_m` of 0."""
    if distance_m <= 0:
        return []
    level = _level_tool_axis(here)
    directions = [-here[:3, 2]] + ([] if away is None else [np.asarray(away, float)])
    directions += [] if level is None else [-level]
    poses = []
    for d in (distance_m, 0.5 * distance_m):
        for direction in directions:
            T = here.copy()
            T[:3, 3] += d * direction
            poses.append(T)
    return poses


def ways_off(context: Any, here: np.ndarray, distance_m: float) -> list[np.ndarray]:
    """Poses off the subject from `here`: `backed_off`, the surface estimate's outward
    normal at the fingertips among its directions (the way straight off the surface where
    the tool axis no longer points into it, along a stroke's lane); then `distance_m` along
    directions `OFF_NORMAL_DEG` off that normal all round it, the most rising first (beside
    the base, where every way straight off is out of reach, the fingertips still leave the
    surface at least a quarter as fast as they move, and the travel after goes up to the
    home height)."""
    tip = finger_axis_points(here, context.T_tcp_moe, context.finger_length_m)[-1:]
    normal = context.perception.project_to_surface(tip)[1][0]
    poses = backed_off(here, distance_m, normal)
    if distance_m <= 0:
        return poses
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    for tilt in np.radians(OFF_NORMAL_DEG):
        turns = np.radians(np.arange(0.0, 360.0, 45.0))
        ring = [np.cos(tilt) * normal + np.sin(tilt) * (np.cos(a) * u + np.sin(a) * v)
                for a in turns]  # fmt: skip
        for direction in sorted(ring, key=lambda d: -d[2]):
            T = here.copy()
            T[:3, 3] += distance_m * direction
            poses.append(T)
    return poses


def duration_s(T_start: np.ndarray, legs: list[Leg], speed_mps: float, accel_mps2: float) -> float:
    """The legs' time as straight lines between their ends, each from rest to rest at its
    speed (`speed_mps` where the leg names none) and `accel_mps2`, s."""
    total, previous = 0.0, T_start
    for leg in legs:
        length = position_error_m(previous, leg.pose)
        speed = speed_mps if leg.speed_mps is None else leg.speed_mps
        if length < speed**2 / accel_mps2:  # never at full speed: accelerate, then brake
            total += 2.0 * np.sqrt(length / accel_mps2)
        else:
            total += length / speed + speed / accel_mps2
        previous = leg.pose
    return total


def least_clearance_m(
    T_start: np.ndarray,
    legs: list[Leg],
    clearance: Callable[[np.ndarray], np.ndarray],
    fingers: Callable[[np.ndarray], np.ndarray],
    spacing_m: float = 0.01,
) -> float:
    """The fingers' least clearance (by `clearance(points) -> (N,) m`) along straight legs."""
    least, previous = np.inf, T_start
    for leg in legs:
        poses = poses_along(previous, leg.pose, spacing_m)
        least = min(least, float(clearance(np.concatenate([fingers(T) for T in poses])).min()))
        previous = leg.pose
    return least


def across_clearance_m(
    here: np.ndarray,
    legs: list[Leg],
    clearance: Callable[[np.ndarray], np.ndarray],
    fingers: Callable[[np.ndarray], np.ndarray],
) -> float:
    """The fingers' least clearance on a way's legs across, m (inf if it has none).

    Legs that keep the orientation and run along the tool axis or straight up or down are
    left out: they are a back-off, an approach, a lift or a descent, which every way to a
    stand-off takes and whose nearness the slow zone and the force guard answer for.
    """
    ends = [here, *(leg.pose for leg in legs)]
    across = [
        (a, leg) for a, leg in zip(ends, legs, strict=False) if not _rise_or_back_off(a, leg.pose)
    ]
    return min(
        (least_clearance_m(a, [leg], clearance, fingers) for a, leg in across), default=np.inf
    )


def _rise_or_back_off(start: np.ndarray, goal: np.ndarray) -> bool:
    """Whether a straight line keeps the orientation and runs along the tool z or base z axis,
    or level along the tool z axis's horizontal part (a level back-off)."""
    step = goal[:3, 3] - start[:3, 3]
    length = float(np.linalg.norm(step))
    if not np.allclose(start[:3, :3], goal[:3, :3], atol=1e-6):
        return False
    level = _level_tool_axis(start)
    axes = [start[:3, 2], np.eye(3)[2]] + ([] if level is None else [level])
    along = (abs(step @ axis) >= length * (1 - 1e-6) for axis in axes)
    return length < 1e-9 or any(along)


def followable(arm: Any, way: list[Leg], then: list[Leg]) -> int:
    """How many of the `then` legs the arm accepts after the `way` (which it accepts): the
    longest run from the first that it can take (binary search)."""
    lo, hi = 0, len(then)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if can_take(arm, way + then[:mid]) else (lo, mid - 1)
    return lo


def can_take(arm: Any, legs: list[Leg]) -> bool:
    """Whether the arm accepts the legs from where it is (the rig's arm also keeps every
    leg's end inside its workspace box)."""
    if not legs:
        return True
    moves = [(leg.pose, leg.joint) for leg in legs]
    return bool(arm.can_reach(moves[-1][0], joint=moves[-1][1], via=moves[:-1]))
