"""The contact offset, calibrated on a head form of known shape and pose.

Contacts lie on whatever the fingers press: under hair, on the compressed hair, some
millimetres above the scalp. How much hair is left under a finger cannot be told from one
press (a press shows how far the hair gives, not how much of it remains), so the offset is
measured once per kind of hair on a head form whose surface is known, wearing that hair, and
given to the surface model as `contact_offset_m`. The same measurement on the bare form gives
the pipeline's own bias.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MAD_TO_STD = 1.4826
"""Median absolute deviation to standard deviation, for normally distributed values."""


@dataclass(frozen=True)
class ContactOffsetFit:
    """A calibrated contact offset.

    Attributes:
        offset_m: the median over probes of each probe's median signed distance from its
            contacts to the known surface (positive: outside), m.
        spread_m: robust standard deviation of the per-probe medians, m.
        per_probe_m: (P,) each probe's median signed distance, m.
        n_contacts: contacts used.
    """

    offset_m: float
    spread_m: float
    per_probe_m: np.ndarray
    n_contacts: int

    def as_dict(self) -> dict:
        return {
            "contact_offset_m": self.offset_m,
            "spread_m": self.spread_m,
            "per_probe_m": [float(v) for v in self.per_probe_m],
            "n_probes": len(self.per_probe_m),
            "n_contacts": self.n_contacts,
        }


def fit_contact_offset(
    points_base_m: np.ndarray,
    probe_index: np.ndarray,
    known_sdf: Callable[[np.ndarray], np.ndarray],
) -> ContactOffsetFit:
    """The offset of contacts from a known surface; each probe counts once.

    Args:
        points_base_m: (N, 3) contact points, base frame, m.
        probe_index: (N,) the probe each point came from.
        known_sdf: signed distance (m, negative inside) of the known surface at base points.

    Raises:
        ValueError: no contacts, or arrays that do not match.
    """
    points = np.asarray(points_base_m, dtype=np.float64).reshape(-1, 3)
    index = np.asarray(probe_index).reshape(-1)
    if len(points) == 0:
        raise ValueError("no contact points to calibrate on: did any probe touch the form?")
    if len(index) != len(points):
        raise ValueError(f"{len(points)} points but {len(index)} probe indices")
    distance = np.asarray(known_sdf(points), dtype=np.float64)
    per_probe = np.array([np.median(distance[index == k]) for k in np.unique(index)])
    offset = float(np.median(per_probe))
    spread = float(MAD_TO_STD * np.median(np.abs(per_probe - offset)))
    return ContactOffsetFit(offset, spread, per_probe, len(points))
