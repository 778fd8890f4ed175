"""Tangles in the simulated hair that catch a finger combing through it.

A head's hair holds a few tangles (knots of strands), drawn from the subject's seed on the hair
region, denser towards the nape. Each has a centre on the bald scalp, a radius along the
scalp, a top (its height above the scalp, within the hair layer), a stiffness and a strength.

- A fingertip deeper in the hair than a free tangle's top, within its radius, catches it; the
  tangle is anchored where the tip was then.
- While held, the tangle pulls the tip back towards the anchor along the scalp (the anchor's
  offset less its part along the scalp normal at the tip), by its stiffness times how far the
  tip has been dragged: a resisting tangential force that grows with the drag.
- It gives way when that pull exceeds its strength: the knot is combed out, for good (the
  pull drops to zero that step). A tip lifted above its top slips free and leaves it as it
  was (it can catch again).

The pull acts on the fingertip and so on the wrist sensor (the equal and opposite pull on the
scalp is what `max_pull_n` records). Not modelled: the pull does not bend the simulated
fingers (the deformation estimate does not see it), a tangle does not move or grow, one tangle
holds one fingertip at a time, and the pull does not depend on how hard the finger presses.
The hair's friction on the fingers is apart from this (`subject.friction_coefficient`, in the
finger solve).
"""

from __future__ import annotations

import numpy as np

from moecare_tasks.sim.settings import HairTangleConfig


class HairTangles:
    """The tangles of one head and which fingertips they hold (subject frame, m, N).

    Args:
        centre_m: (T, 3) centres on the bald scalp.
        normal: (T, 3) the scalp's outward unit normals there.
        radius_m, top_m, stiffness_n_per_m, strength_n: (T,) each tangle's radius along the
            scalp, top above it, pull per metre of drag and the pull it gives way at.

    Attributes:
        combed: (T,) bool, tangles that gave way (combed out).
        n_catches: catches so far; n_combed: tangles combed out so far.
        max_pull_n: the largest pull of any tangle so far, N.
    """

    def __init__(
        self,
        centre_m: np.ndarray,
        normal: np.ndarray,
        radius_m: np.ndarray,
        top_m: np.ndarray,
        stiffness_n_per_m: np.ndarray,
        strength_n: np.ndarray,
    ):
        self.centre_m = np.asarray(centre_m, float).reshape(-1, 3)
        self.normal = np.asarray(normal, float).reshape(-1, 3)
        self.radius_m = np.asarray(radius_m, float)
        self.top_m = np.asarray(top_m, float)
        self.stiffness = np.asarray(stiffness_n_per_m, float)
        self.strength_n = np.asarray(strength_n, float)
        self.combed = np.zeros(len(self.centre_m), bool)
        self.held: dict[int, tuple[int, np.ndarray]] = {}  # tip -> (tangle, anchor)
        self.n_catches = 0
        self.max_pull_n = 0.0

    @property
    def n_combed(self) -> int:
        return int(self.combed.sum())

    def step(self, tips_m: np.ndarray, height_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Advance the catches to the fingertips at `tips_m` (K, 3), `height_m` (K,) above the
        bald scalp, whose outward normal there is `normal` (K, 3); the tangles' pull on each
        tip, (K, 3) N."""
        tips_m = np.asarray(tips_m, float).reshape(-1, 3)
        forces = np.zeros_like(tips_m)
        for k, tip in enumerate(tips_m):
            if k in self.held:
                forces[k] = self._pull(k, tip, float(height_m[k]), normal[k])
            else:
                self._catch(k, tip, float(height_m[k]))
        return forces

    def _pull(self, k: int, tip: np.ndarray, height_m: float, normal: np.ndarray) -> np.ndarray:
        j, anchor = self.held[k]
        if height_m >= self.top_m[j]:  # lifted out over it
            del self.held[k]
            return np.zeros(3)
        drag = tip - anchor
        drag -= (drag @ normal) * normal
        pull = -self.stiffness[j] * drag
        magnitude = float(np.linalg.norm(pull))
        if magnitude > self.strength_n[j]:  # it gives way: combed out
            self.combed[j] = True
            del self.held[k]
            return np.zeros(3)
        self.max_pull_n = max(self.max_pull_n, magnitude)
        return pull

    def _catch(self, k: int, tip: np.ndarray, height_m: float) -> None:
        busy = [j for j, _ in self.held.values()]
        offset = tip - self.centre_m
        along = offset - np.einsum("ti,ti->t", offset, self.normal)[:, None] * self.normal
        distance = np.linalg.norm(along, axis=1)
        free = (~self.combed) & (height_m < self.top_m) & (distance <= self.radius_m)
        free[busy] = False
        if free.any():
            j = int(np.flatnonzero(free)[np.argmin(distance[free])])
            self.held[k] = (j, tip.copy())
            self.n_catches += 1


def draw_tangles(
    config: HairTangleConfig,
    vertices_m: np.ndarray,
    normals: np.ndarray,
    hair_thickness_m: float,
    seed: int,
) -> HairTangles | None:
    """A head's tangles on its hair region's bald vertices `vertices_m` (K, 3, subject frame,
    z up) with their outward `normals`, drawn from `seed`; None without tangles or hair."""
    if config.n_tangles == 0 or hair_thickness_m <= 0 or len(vertices_m) == 0:
        return None
    rng = np.random.default_rng([seed, 16])
    z = vertices_m[:, 2]
    weight = np.exp(-(z - z.min()) / config.nape_decay_m)
    n = config.n_tangles
    ids = rng.choice(len(vertices_m), size=n, replace=len(vertices_m) < n, p=weight / weight.sum())
    unit = normals[ids] / np.linalg.norm(normals[ids], axis=1, keepdims=True)
    return HairTangles(
        vertices_m[ids],
        unit,
        np.full(n, config.radius_m),
        hair_thickness_m * rng.uniform(*config.height_frac, n),
        rng.uniform(*config.stiffness_n_per_m, n),
        rng.uniform(*config.strength_n, n),
    )
