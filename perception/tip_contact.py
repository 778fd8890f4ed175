"""A geometric contact estimator: the fitted finger surface furthest along the approach.

A press touches first where the fingers reach furthest along the direction they move (the probe
cycle presses along the MOE's +z axis, the fingers' length), so on a deflected finger the
contact lies where the fitted surface reaches furthest along the approach. This needs no
training; it cannot see contacts the approach does not lead with (a side brushing past).
"""

from __future__ import annotations

import numpy as np

from perception.service import PRESS_APPROACH_MOE, ContactEstimate


class TipContactEstimator:
    """Contact points of each deflected finger: its vertices within `band_m` of its furthest +z.

    Args:
        finger_of_vertex: (V,) finger index of each template vertex.
        min_deflection_m: a finger deflected less than this from its free shape is not touching.
        band_m: vertices this close (along the approach) to the finger's extreme count as
            contact, m.
    """

    def __init__(
        self, finger_of_vertex: np.ndarray, min_deflection_m: float = 0.001, band_m: float = 0.0015
    ):
        self.finger_of_vertex = np.asarray(finger_of_vertex)
        self.min_deflection_m = min_deflection_m
        self.band_m = band_m

    def mask(
        self,
        vertices_moe_m: np.ndarray,
        free_moe_m: np.ndarray,
        approach_moe: np.ndarray | None = None,
        min_deflection_m: float | None = None,
    ) -> np.ndarray:
        """(V,) bool, the contact vertices of a fitted shape pressed along `approach_moe` (the
        direction the fingers moved, MOE frame; default +z); `min_deflection_m` overrides the
        estimator's (0: every finger counts)."""
        least = self.min_deflection_m if min_deflection_m is None else min_deflection_m
        approach = np.asarray(PRESS_APPROACH_MOE if approach_moe is None else approach_moe)
        reach = vertices_moe_m @ (approach / np.linalg.norm(approach))
        displacement = np.linalg.norm(vertices_moe_m - free_moe_m, axis=1)
        mask = np.zeros(len(vertices_moe_m), dtype=bool)
        for finger in np.unique(self.finger_of_vertex):
            mine = self.finger_of_vertex == finger
            if displacement[mine].max() >= least:
                mask |= mine & (reach >= reach[mine].max() - self.band_m)
        return mask

    def __call__(
        self,
        vertices_moe_m: np.ndarray,
        free_moe_m: np.ndarray,
        approach_moe: np.ndarray | None = None,
    ) -> ContactEstimate:
        """Contact points (MOE frame, the vertices of `mask`); no force estimate."""
        mask = self.mask(vertices_moe_m, free_moe_m, approach_moe)
        return ContactEstimate(np.asarray(vertices_moe_m)[mask], None)
