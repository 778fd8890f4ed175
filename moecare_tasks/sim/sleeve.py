"""The opening of a gown sleeve, its edge held between MOE's fingers, pulled along an arm.

The opening is an elastic closed curve of rest circumference `rest_circumference_m`. Held at
one point of its edge, it hangs below that point, collapsed under its weight but for a
little width the fabric keeps. The arm enters it when the held edge passes the arm's distal
end from beyond with the hand under the opening: its centre below the held point and at
most `entry_tolerance_m` to the side of it (in the plane across the arm); a hand farther to
the side passes beside the opening and misses it (counted), and a sleeve held anywhere else
hangs beside the arm, pulling on nothing. Once the arm is in, the opening lies in the
plane normal to the arm's axis at the held edge's place along the axis and wraps the arm's
outer surface (skin plus the compressed gown) and the held point together: its length is
the perimeter of their convex hull in that plane. Longer than its rest circumference it
stretches and pulls with a tension linear in the strain; shorter, it hangs slack. Its two
strands leave the held point towards the arm, so the held point is pulled by the tension
along both; sliding, it drags along the axis against the motion with Coulomb friction over
the angle it wraps (the capstan's normal force, linearised).

It catches when the path drives it into the arm: the held edge comes closer than
`edge_clearance_m` to the arm's outer surface, or the hull needs more than `max_strain` of
stretch (the hand or arm does not fit through the opening where it is held). A caught opening
stops sliding; pulling on past the place it caught adds a stiff snag force; it is freed when
the held edge is drawn back by `release_m` and is clear again.

While held, the garment hanging from the edge weighs `weight_n` on the fingers (the wrist
sensor feels it; it is not a force on the arm); once the arm is in the opening, the fabric
sliding over it drags back along the axis with `friction_coefficient` times that weight too,
slack or not, so a sleeve on the arm always pulls back a little and one that missed the hand
does not. The edge is held while the fingers are
closed on it; it slips out of them when the opening pulls on it harder than `hold_force_n`,
and stays out until they open again; with `handed_over` false there is nothing between them.

What it does not model: cloth dynamics, folds, the sleeve's length behind the opening (its
weight is one constant force at the held edge, wherever the opening is), its appearance (the
camera does not see it), contact of the fabric with the fingers other than at the held
point, or how the edge got between the fingers (it is handed over as they close). Letting
go ends the pull: the progress made is kept, the opening's state is not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from moecare_tasks.sim.settings import SleeveConfig


@dataclass(frozen=True)
class SleeveState:
    """The opening at one step (the truth; evaluation only).

    Attributes:
        held: the fingers hold the edge.
        slipped: the edge slipped out of the closed fingers (or was never between them).
        on_arm: the arm has entered the opening.
        progress_m: where the opening is along the arm's axis from its distal end, m.
        loop_m: the length the opening needs around the arm and the held point, m.
        tension_n: tension in the opening, N.
        caught: the opening is caught.
        edge_clearance_m: held point to the arm's outer surface, m.
        force_base_n: (3,) force of the sleeve on the held point (base frame), N.
    """

    held: bool
    slipped: bool
    on_arm: bool
    progress_m: float
    loop_m: float
    tension_n: float
    caught: bool
    edge_clearance_m: float
    force_base_n: np.ndarray


class ArmAxis:
    """A polyline axis from the arm's distal end to its shoulder, with arc length.

    Args:
        points_m: (K, 3) axis points, K >= 2, distal (wrist or hand) first, subject frame.
    """

    def __init__(self, points_m: np.ndarray):
        points = np.asarray(points_m, float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"an arm axis needs (K >= 2, 3) points, got {points.shape}")
        self.points = points
        segments = np.diff(points, axis=0)
        self.lengths = np.linalg.norm(segments, axis=1)
        if np.any(self.lengths < 1e-6):
            raise ValueError("arm axis points must be distinct")
        self.directions = segments / self.lengths[:, None]
        self.starts = np.concatenate([[0.0], np.cumsum(self.lengths)[:-1]])
        self.length_m = float(self.lengths.sum())

    def project(self, point_m: np.ndarray) -> float:
        """Arc length (m) of the point's nearest point on the axis, which runs on straight
        beyond both ends (negative beyond the distal end)."""
        rel = point_m - self.points[:-1]
        t = np.einsum("kj,kj->k", rel, self.directions)
        t[1:] = np.maximum(t[1:], 0.0)
        t[:-1] = np.minimum(t[:-1], self.lengths[:-1])
        nearest = self.points[:-1] + t[:, None] * self.directions
        k = int(np.argmin(np.linalg.norm(point_m - nearest, axis=1)))
        return float(self.starts[k] + t[k])

    def point(self, s_m: float) -> np.ndarray:
        """The axis point at arc length `s_m` (straight on beyond both ends), m."""
        k = int(
            np.clip(np.searchsorted(self.starts, s_m, side="right") - 1, 0, len(self.starts) - 1)
        )
        return self.points[k] + (s_m - self.starts[k]) * self.directions[k]

    def at(self, s_m: float, blend_m: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
        """The axis point at arc length `s_m` and the tangent there, the chord over
        +-`blend_m` (so it turns smoothly at the joints)."""
        chord = self.point(s_m + blend_m) - self.point(s_m - blend_m)
        return self.point(s_m), chord / np.linalg.norm(chord)


class Sleeve:
    """The sleeve's opening on one arm (see the module docstring).

    Args:
        config: its settings.
        sdf: the arm's skin, `sdf(points (N, 3)) -> (d (N,), n (N, 3))` in the subject frame.
        layer_m: the compressed gown over the skin, m.
        axis: the arm's axis in the subject frame, distal end first.
        T_base_subject: the subject frame in the base frame.

    Attributes:
        state: the latest SleeveState (None before the first step).
        max_progress_m: the farthest the opening has been along the axis while held, m.
        max_tension_n: the largest tension while held, N.
        max_force_n: the largest force of the sleeve on the arm while held, N.
        n_catches: how many times it caught.
        n_misses: how many times the hand passed beside the opening.
        held_steps: steps with the edge held.
        min_finger_clearance_m: the fingers' least distance to the arm's skin while the edge
            was held and the arm in the opening (the rig reports it), m; inf if never.
    """

    def __init__(self, config: SleeveConfig, sdf, layer_m: float, axis: ArmAxis, T_base_subject):
        self.config, self.sdf, self.layer_m, self.axis = config, sdf, layer_m, axis
        self.T_base_subject = np.asarray(T_base_subject, float)
        angles = np.linspace(0.0, 2 * np.pi, config.n_rays, endpoint=False)
        self._angles = np.column_stack([np.cos(angles), np.sin(angles)])
        self.state: SleeveState | None = None
        self.max_progress_m = -np.inf
        self.max_tension_n = 0.0
        self.max_force_n = 0.0
        self.n_catches = 0
        self.held_steps = 0
        self.min_finger_clearance_m = np.inf
        self._caught_at_m: float | None = None
        self._last_s_m: float | None = None
        self._entry_m = -self._radius_near(0.0)
        self._entered = False
        self.n_misses = 0
        self._slipped = not config.handed_over

    @property
    def dressed_fraction(self) -> float:
        """Share of the arm's length, distal end to shoulder, the opening has passed."""
        if not np.isfinite(self.max_progress_m):
            return 0.0
        return float(np.clip(self.max_progress_m / self.axis.length_m, 0.0, 1.0))

    def _radius_near(self, s_m: float) -> float:
        point, _ = self.axis.at(s_m)
        return float(max(-self.sdf(point[None])[0][0], 0.0))

    def section(self, s_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The arm's outer cross-section at arc length `s_m`: (centre (3,), in-plane basis
        (2, 3), boundary points (n_rays, 2) in that basis, m); None where the axis point is
        outside the arm (beyond its ends)."""
        centre, tangent = self.axis.at(s_m)
        depth = -float(self.sdf(centre[None])[0][0]) + self.layer_m
        if depth <= 0:
            return None
        u = np.cross(tangent, [0.0, 0.0, 1.0])
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(tangent, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        basis = np.stack([u, np.cross(tangent, u)])
        directions = self._angles @ basis
        rho = np.full(len(directions), depth)
        for _ in range(8):  # march each ray to the outer surface (distance changes at most 1:1)
            d = self.sdf(centre + rho[:, None] * directions)[0] - self.layer_m
            rho = np.maximum(rho - d, 1e-4)
        return centre, basis, rho[:, None] * self._angles

    def step(self, held: bool, held_point_base_m: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance one step with the edge `held` at `held_point_base_m`; returns the sleeve's
        force on the held point (base frame, N)."""
        R, t = self.T_base_subject[:3, :3], self.T_base_subject[:3, 3]
        point = R.T @ (np.asarray(held_point_base_m, float) - t)
        clearance = float(self.sdf(point[None])[0][0]) - self.layer_m
        s = self.axis.project(point)
        if held and self._slipped:  # closed on nothing
            self.state = SleeveState(False, True, False, s, 0.0, 0.0, False, clearance, np.zeros(3))
            return np.zeros(3)
        if not held:
            self._caught_at_m, self._last_s_m, self._entered = None, None, False
            self._slipped = not self.config.handed_over
            self.state = SleeveState(
                False, False, False, s, 0.0, 0.0, False, clearance, np.zeros(3)
            )
            return np.zeros(3)
        self.held_steps += 1
        cfg = self.config
        if self._caught_at_m is not None and s < self._caught_at_m - cfg.release_m:
            self._caught_at_m = None
        place = s if self._caught_at_m is None else self._caught_at_m
        if not self._entered:  # the arm enters the opening past its distal end only
            last = self._last_s_m
            passing = last is not None and last < self._entry_m <= s
            self._entered = passing and self._hand_under(point)
            self.n_misses += int(passing and not self._entered)
        elif place < self._entry_m:
            self._entered = False
        on_arm = self._entered
        section = self.section(max(place, 0.0)) if on_arm else None
        force_subject, tension, loop = np.zeros(3), 0.0, 0.0
        if section is not None:
            centre, basis, boundary = section
            held_2d = basis @ (point - centre)
            loop, neighbours, wrap = _hull_around(boundary, held_2d)
            strain = loop / cfg.rest_circumference_m - 1.0
            if self._caught_at_m is None and (
                strain > cfg.max_strain or clearance < cfg.edge_clearance_m
            ):
                self._caught_at_m, place = s, s
                self.n_catches += 1
            tension = cfg.stiffness_n * max(strain, 0.0)
            strands = neighbours - held_2d
            strands /= np.linalg.norm(strands, axis=1, keepdims=True)
            force_subject = tension * (strands.sum(axis=0) @ basis)
            _, tangent = self.axis.at(max(place, 0.0))
            if self._caught_at_m is not None:
                force_subject -= cfg.snag_stiffness_n_per_m * max(s - place, 0.0) * tangent
            elif self._last_s_m is not None and dt_s > 0:
                speed = (s - self._last_s_m) / dt_s
                if abs(speed) > 1e-4:
                    drag = cfg.friction_coefficient * (tension * wrap + cfg.weight_n)
                    force_subject -= np.sign(speed) * drag * tangent
        force_base = self.T_base_subject[:3, :3] @ force_subject
        if float(np.linalg.norm(force_base)) > cfg.hold_force_n:  # torn out of the fingers
            self._slipped, self._caught_at_m, self._entered = True, None, False
            self.state = SleeveState(False, True, False, s, 0.0, 0.0, False, clearance, np.zeros(3))
            return np.zeros(3)
        self._last_s_m = s
        if on_arm:
            self.max_progress_m = max(self.max_progress_m, place)
        self.max_tension_n = max(self.max_tension_n, tension)
        self.max_force_n = max(self.max_force_n, float(np.linalg.norm(force_base)))
        self.state = SleeveState(
            True, False, section is not None, place, loop, tension,
            self._caught_at_m is not None, clearance, force_base,
        )  # fmt: skip
        return force_base + np.array([0.0, 0.0, -cfg.weight_n])

    def _hand_under(self, point: np.ndarray, into_m: float = 0.03) -> bool:
        """The hand (the arm's section `into_m` from its distal end) is under the opening
        hanging from the held `point` (subject frame): its centre below the point and within
        `entry_tolerance_m` of it across (see the module docstring)."""
        section = self.section(into_m)
        if section is None:
            return False
        centre, basis, _ = section
        offset = basis @ (centre - point)
        down = basis @ (self.T_base_subject[:3, :3].T @ np.array([0.0, 0.0, -1.0]))
        if np.linalg.norm(down) < 1e-6:  # the arm points straight down: the opening is open
            return bool(np.linalg.norm(offset) <= self.config.entry_tolerance_m)
        down /= np.linalg.norm(down)
        across = abs(offset[0] * down[1] - offset[1] * down[0])
        return bool(offset @ down > 0 and across <= self.config.entry_tolerance_m)

    def observe_finger_clearance(self, clearance_m: float) -> None:
        """The fingers' least distance to the skin this step (from the rig's finger solve)."""
        if self.state is not None and self.state.held and self.state.on_arm:
            self.min_finger_clearance_m = min(self.min_finger_clearance_m, clearance_m)


def _hull_around(boundary: np.ndarray, held: np.ndarray) -> tuple[float, np.ndarray, float]:
    """The convex hull of a cross-section (N, 2) and the held point (2,): its perimeter (m),
    the held point's two neighbours on it (2, 2) and the angle the opening wraps the section
    (rad, 2 pi when the held point is inside the hull)."""
    points = np.vstack([boundary, held[None]])
    hull = ConvexHull(points)
    order = hull.vertices  # counter-clockwise
    ring = points[order]
    perimeter = float(np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1).sum())
    held_index = len(points) - 1
    where = np.flatnonzero(order == held_index)
    if len(where) == 0:  # the held point lies within the section's hull
        nearest = np.argsort(np.linalg.norm(boundary - held, axis=1))[:2]
        return perimeter, boundary[nearest], 2 * np.pi
    k = int(where[0])
    neighbours = np.stack([ring[(k - 1) % len(ring)], ring[(k + 1) % len(ring)]])
    a, b = neighbours - held
    cosine = np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0)
    # The strands meet at the held point at angle alpha; the opening wraps pi + alpha.
    return perimeter, neighbours, float(np.pi + np.arccos(cosine))
