"""A geometric contact estimator: the fitted finger surface furthest along the approach.

The probe cycle presses along the MOE's +z axis (the fingers' length), so on a deflected finger
the contact lies where the fitted surface reaches furthest along +z. This needs no training and
serves until a learned estimator is installed; it cannot see contacts on the fingers' sides.
"""

from __future__ import annotations

import numpy as np

from perception.service import ContactEstimate


class TipContactEstimator:
    """Contact points of each deflected finger: its vertices within `band_m` of its furthest +z.

    Args:
        finger_of_vertex: (V,) finger index of each template vertex.
        min_deflection_m: a finger deflected less than this from its free shape is not touching.
        band_m: vertices this close (along z) to the finger's extreme count as contact, m.
    """

    def __init__(
        self, finger_of_vertex: np.ndarray, min_deflection_m: float = 0.001, band_m: float = 0.0015
    ):
        self.finger_of_vertex = np.asarray(finger_of_vertex)
        self.min_deflection_m = min_deflection_m
        self.band_m = band_m

    def __call__(self, vertices_moe_m: np.ndarray, free_moe_m: np.ndarray) -> ContactEstimate:
        displacement = np.linalg.norm(vertices_moe_m - free_moe_m, axis=1)
        points = []
        for finger in np.unique(self.finger_of_vertex):
            mine = self.finger_of_vertex == finger
            if displacement[mine].max() < self.min_deflection_m:
                continue
            z = vertices_moe_m[mine, 2]
            points.append(vertices_moe_m[mine][z >= z.max() - self.band_m])
        return ContactEstimate(np.vstack(points) if points else np.zeros((0, 3)), None)
