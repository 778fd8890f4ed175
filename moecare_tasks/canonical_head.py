"""The canonical head: the fsaverage adult scalp (from MNE) in the head subject frame and
where hair grows on it.

Both the haircare prior (perception, wired in moecare_tasks.perception_setup) and the
simulated heads (random deformations of it, moecare_tasks.sim.subjects) start from it, so it
sits below both: it imports nothing of the simulator, and a real rig loads it without the
simulator.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

CACHE_DIR = Path(os.environ.get("MOECARE_CACHE", Path.home() / ".cache" / "moecare"))
"""Where the scalp's arrays are cached on disk (MOECARE_CACHE, default ~/.cache/moecare)."""


def _fsaverage_head_path() -> Path:
    import mne  # imported lazily: it takes a moment

    return Path(mne.__file__).parent / "data" / "fsaverage" / "fsaverage-head.fif"


@functools.lru_cache(maxsize=1)
def canonical_head_arrays() -> tuple[np.ndarray, np.ndarray]:
    """Vertices (m) and faces of the fsaverage scalp, cached in memory and on disk."""
    cache = CACHE_DIR / "fsaverage_head.npz"
    if cache.exists():
        with np.load(cache) as data:
            return data["vertices_m"], data["faces"]
    import mne

    surface = mne.read_bem_surfaces(str(_fsaverage_head_path()), verbose=False)[0]
    vertices, faces = surface["rr"].astype(np.float64), surface["tris"].astype(np.int64)
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, vertices_m=vertices, faces=faces)
    tmp.replace(cache)
    return vertices, faces


R_SUBJECT_FSAVERAGE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""Rotation from fsaverage's frame (x to the right ear, y to the nose) to the head subject
frame (x to the nose, y to the left ear, z up)."""


def canonical_head_subject_frame() -> tuple[np.ndarray, np.ndarray]:
    """The canonical scalp's vertices (m) and faces in the head subject frame (the haircare
    prior; simulated heads are random deformations of it)."""
    vertices, faces = canonical_head_arrays()
    return vertices @ R_SUBJECT_FSAVERAGE.T, faces


def head_hair_weight(vertices_m: np.ndarray) -> np.ndarray:
    """Where hair grows on the canonical head, 0..1 per vertex (head subject frame, m).

    Above a hairline at the nape behind, at ear level at the sides and at the forehead in
    front, blended over 1.5 cm.
    """
    forward, z = vertices_m[:, 0], vertices_m[:, 2]
    hairline_z = np.interp(
        forward, [-0.2, -0.07, -0.01, 0.05, 0.1], [-0.075, -0.06, 0.0, 0.045, 0.065]
    )
    return np.clip((z - hairline_z) / 0.015, 0.0, 1.0)
