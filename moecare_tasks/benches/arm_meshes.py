"""Arm meshes the project does not ship, for the dressing bench and tests: a sculpted arm
unlike the simulator's tapered capsules and unlike the perception's arm prior.

Its cross-sections are ellipses (the forearm flatter than it is thick near the wrist, the
upper arm wider across than deep), the upper arm swells at the biceps and the elbow has an
olecranon bump behind it; its lengths and girths are drawn from their own ranges. It is built
as an implicit field and meshed by marching cubes into a closed mesh in the documented arm
frame (elbow at the origin, shoulder along -x, forearm in the x-y plane at the flexion angle
towards +y, z up, metres), as a user would give it: `subject.kind: mesh`, `subject.cover:
gown`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from skimage.measure import marching_cubes

SCULPTED_RANGES = {
    "upper_length_m": (0.26, 0.36),
    "forearm_length_m": (0.22, 0.29),
    "shoulder_half_width_m": (0.046, 0.062),
    "biceps_bulge_m": (0.004, 0.010),
    "elbow_half_width_m": (0.034, 0.046),
    "wrist_half_width_m": (0.026, 0.034),
    "wrist_flatness": (0.65, 0.8),
}
"""Ranges (m, or a ratio of thickness to width) the sculpted arms are drawn from."""


def sculpted_arm_params(seed: int, elbow_rad: float) -> dict[str, float]:
    """A sculpted arm's dimensions, seeded, bent at `elbow_rad` (rad)."""
    rng = np.random.default_rng([seed, 1717])
    params = {name: float(rng.uniform(*span)) for name, span in SCULPTED_RANGES.items()}
    params["elbow_flexion_rad"] = float(elbow_rad)
    return params


def _segment_field(
    points: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    half_width_m,
    flatness,
) -> np.ndarray:
    """Approximate signed distance to a swept ellipse from `start` to `end` (rounded ends):
    `half_width_m(t)` across (in the x-y plane), `flatness(t)` times it vertically, t in
    0..1 along the segment."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    tangent = axis / length
    across = np.cross([0.0, 0.0, 1.0], tangent)
    rel = points - start
    t = np.clip(rel @ tangent / length, 0.0, 1.0)
    offset = rel - (t * length)[:, None] * tangent
    a = half_width_m(t)
    b = flatness(t) * a
    u, v = offset @ across, offset[:, 2]
    along = rel @ tangent - t * length  # beyond the ends
    k = np.sqrt((u / a) ** 2 + (v / b) ** 2 + (along / b) ** 2)
    return (k - 1.0) * b


def sculpted_arm_mesh(params: dict[str, float], spacing_m: float = 0.004) -> trimesh.Trimesh:
    """The sculpted arm as a closed mesh in the arm frame (see the module docstring)."""
    p = params
    angle = p["elbow_flexion_rad"]
    shoulder = np.array([-p["upper_length_m"], 0.0, 0.0])
    elbow = np.zeros(3)
    wrist = p["forearm_length_m"] * np.array([np.cos(angle), np.sin(angle), 0.0])
    sh, el, wr = p["shoulder_half_width_m"], p["elbow_half_width_m"], p["wrist_half_width_m"]
    bulge = p["biceps_bulge_m"]

    def upper_width(t):  # t from the shoulder (0) to the elbow (1); the biceps at 0.55
        return sh + (el - sh) * t + bulge * np.exp(-(((t - 0.55) / 0.2) ** 2))

    def upper_flatness(t):
        return 0.85 + 0.1 * t

    def fore_width(t):  # t from the elbow (0) to the wrist (1); the forearm's muscle near 0.25
        return el + (wr - el) * t + 0.006 * np.exp(-(((t - 0.25) / 0.2) ** 2))

    def fore_flatness(t):
        return 0.95 + (p["wrist_flatness"] - 0.95) * t

    def field(points):
        upper = _segment_field(points, shoulder, elbow, upper_width, upper_flatness)
        fore = _segment_field(points, elbow, wrist, fore_width, fore_flatness)
        behind = -np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0])  # the olecranon
        bump = np.linalg.norm(points - (0.7 * el) * behind, axis=1) - 0.45 * el
        return np.minimum.reduce([upper, fore, bump])

    margin = sh + bulge + 4 * spacing_m
    lo = np.minimum.reduce([shoulder, elbow, wrist]) - margin
    hi = np.maximum.reduce([shoulder, elbow, wrist]) + margin
    axes = [np.arange(lo[i], hi[i] + spacing_m, spacing_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    values = field(grid.reshape(-1, 3)).reshape(grid.shape[:3])
    verts, faces, _, _ = marching_cubes(values, level=0.0, spacing=(spacing_m,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def write_sculpted_arm(folder: Path, seed: int, elbow_rad: float) -> tuple[Path, dict]:
    """The sculpted arm of `seed` bent at `elbow_rad` as `folder/arm-SEED.ply`; its path and
    dimensions."""
    params = sculpted_arm_params(seed, elbow_rad)
    path = Path(folder) / f"arm-{seed}.ply"
    sculpted_arm_mesh(params).export(path)
    return path, params
