"""Accuracy of a simulated run against the simulator's ground truth (evaluation only).

Only this module and the benches read `rig.ground_truth`; perception never does.

Regions, on the bald ground-truth surface:
- whole: the head above the neck (above the lowest point of the scalp region, the nape
  hairline) or the whole arm;
- task (`scalp` in the figures' names): the task region itself (the scalp, the covered arm).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from perception import poses
from perception.metrics import chamfer_mm, distances_to


def _to_subject(ground_truth, points_base_m: np.ndarray) -> np.ndarray:
    return poses.apply(poses.invert(ground_truth.T_base_subject), points_base_m)


def regions(ground_truth):
    """(whole, task) predicates on base-frame points, as described in the module docstring."""
    vertices = ground_truth.surface.vertices
    mask = ground_truth.region_mask
    tree = cKDTree(vertices)
    neck_z = float(vertices[mask, 2].min()) if ground_truth.kind != "arm" else -np.inf

    def whole(points_base_m: np.ndarray) -> np.ndarray:
        return _to_subject(ground_truth, points_base_m)[:, 2] >= neck_z

    def task(points_base_m: np.ndarray) -> np.ndarray:
        return mask[tree.query(_to_subject(ground_truth, points_base_m))[1]]

    return whole, task


def evaluate(ground_truth, reconstruction, contacts_base_m: np.ndarray) -> dict[str, float]:
    """Chamfer figures of the reconstruction (both directions, mm) and of the contacts.

    Returns keys `chamfer_mean_mm`, `chamfer_max_mm` (whole), `chamfer_scalp_mean_mm`,
    `chamfer_scalp_max_mm` (task region), `contact_to_surface_mean_mm`/`_max_mm`.
    """
    truth = ground_truth.surface_base()
    truth_shape = (np.asarray(truth.vertices), np.asarray(truth.faces))
    whole, task = regions(ground_truth)
    figures: dict[str, float] = {}
    if reconstruction is not None and len(reconstruction.faces):
        estimate = (reconstruction.vertices_base_m, reconstruction.faces)
        for name, region in (("", whole), ("_scalp", task)):
            result = chamfer_mm(estimate, truth_shape, region)
            figures[f"chamfer{name}_mean_mm"] = result["mean_mm"]
            figures[f"chamfer{name}_max_mm"] = result["max_mm"]
            figures[f"chamfer{name}_to_truth_mean_mm"] = result["to_truth_mean_mm"]
            figures[f"chamfer{name}_from_truth_mean_mm"] = result["from_truth_mean_mm"]
    if len(contacts_base_m):
        d = 1e3 * distances_to(np.asarray(contacts_base_m, float), truth_shape)
        figures["contact_to_surface_mean_mm"] = float(d.mean())
        figures["contact_to_surface_max_mm"] = float(d.max())
    return figures


def sleeve_figures(sleeve) -> dict[str, float]:
    """The sleeve's truth over a run (the simulated rig's `sleeve`), {} if it was never held:
    `dressed_fraction_true` (share of the arm, wrist to shoulder, the opening passed),
    `sleeve_max_tension_true_n`, `sleeve_max_force_true_n` (its largest force on the arm),
    `n_catches_true`, `n_misses_true` (the hand passed beside the opening) and
    `path_clearance_min_mm` (the fingers' least distance to the skin while the arm was in
    the opening)."""
    if sleeve is None or sleeve.held_steps == 0:
        return {}
    figures = {
        "dressed_fraction_true": sleeve.dressed_fraction,
        "sleeve_max_tension_true_n": sleeve.max_tension_n,
        "sleeve_max_force_true_n": sleeve.max_force_n,
        "n_catches_true": float(sleeve.n_catches),
        "n_misses_true": float(sleeve.n_misses),
    }
    if np.isfinite(sleeve.min_finger_clearance_m):
        figures["path_clearance_min_mm"] = 1e3 * sleeve.min_finger_clearance_m
    return figures


def tangle_figures(tangles) -> dict[str, float]:
    """The hair's tangles over a run (the simulated rig's `tangles`), {} without them:
    `n_catches_true` (fingertips caught), `n_tangles_combed_true` (tangles that gave way) and
    `hair_max_pull_true_n` (the largest pull of a tangle, on the fingers and on the scalp)."""
    if tangles is None:
        return {}
    return {
        "n_catches_true": float(tangles.n_catches),
        "n_tangles_combed_true": float(tangles.n_combed),
        "hair_max_pull_true_n": tangles.max_pull_n,
    }


def error_picture(ground_truth, reconstruction, path: Path, max_error_mm: float = 10.0) -> None:
    """A PNG of the ground-truth surface coloured by its distance to the reconstruction (mm),
    seen from above and from the side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = ground_truth.surface_base()
    whole, _ = regions(ground_truth)
    vertices, faces = np.asarray(truth.vertices), np.asarray(truth.faces)
    error_mm = 1e3 * distances_to(vertices, (reconstruction.vertices_base_m, reconstruction.faces))
    keep = whole(vertices)[faces].all(axis=1)
    face_error = error_mm[faces[keep]].mean(axis=1)
    colours = plt.cm.viridis(np.clip(face_error / max_error_mm, 0.0, 1.0))
    figure = plt.figure(figsize=(10, 5))
    for index, (elevation, azimuth, title) in enumerate(((90, -90, "above"), (10, -60, "side"))):
        axes = figure.add_subplot(1, 2, index + 1, projection="3d")
        surface = axes.plot_trisurf(
            vertices[:, 0], vertices[:, 1], faces[keep], vertices[:, 2], linewidth=0, shade=False
        )
        surface.set_facecolor(colours)
        axes.view_init(elevation, azimuth)
        axes.set_title(f"error from {title}")
        axes.set_box_aspect(np.ptp(vertices, axis=0))
        axes.set_axis_off()
    mappable = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, max_error_mm))
    figure.colorbar(mappable, ax=figure.axes, label="distance to reconstruction (mm)", shrink=0.7)
    figure.savefig(path, dpi=90)
    plt.close(figure)


SCALP_NEAR_M = 0.003
"""Fingertips within this of the bald scalp count as through the hair, m."""


def evaluate_strokes(
    ground_truth, strokes: list[dict], force_n: float, finger_width_m: float = 0.02
) -> dict[str, float]:
    """The comb strokes against the truth, from the true contacts of the control steps while
    each stroke slid (`slide_s` of its record).

    Returns keys `stroke_true_force_in_band_fraction` (the true force's normal part within
    ±50% of `force_n`, over the steps in true contact; the whole force where its normal part
    is not recorded), `stroke_true_max_force_n` (the whole force: normal, friction and the
    tangles' pull), `stroke_true_max_drag_n` (its tangential part: friction and tangles),
    `stroke_true_contact_fraction`
    (steps of the sliding in true contact), `stroke_scalp_distance_mm` (mean over those steps
    of the fingers' nearest contact point to the bald scalp), `stroke_scalp_within_3mm_fraction`
    and `scalp_coverage_true_fraction` (task-region vertices within `finger_width_m` of a true
    contact point while stroking); empty without strokes that slid.
    """
    windows = [r["slide_s"] for r in strokes if len(r.get("slide_s", [])) == 2]
    if not windows:
        return {}
    records = [c for c in ground_truth.contacts if any(t0 <= c.stamp_s <= t1 for t0, t1 in windows)]
    n_steps = sum(r["n_steps"] for r in strokes if len(r.get("slide_s", [])) == 2)
    figures = {"stroke_true_contact_fraction": len(records) / max(n_steps, 1)}
    if not records:
        return figures
    total = np.array([c.force_n for c in records])
    normal = np.array(
        [c.force_n if c.normal_force_n is None else c.normal_force_n for c in records]
    )
    pressed = np.linalg.norm(normal, axis=1)
    figures["stroke_true_force_in_band_fraction"] = float(
        np.mean(np.abs(pressed - force_n) <= 0.5 * force_n)
    )
    figures["stroke_true_max_force_n"] = float(np.linalg.norm(total, axis=1).max())
    figures["stroke_true_max_drag_n"] = float(np.linalg.norm(total - normal, axis=1).max())
    truth = ground_truth.surface_base()
    shape = (np.asarray(truth.vertices), np.asarray(truth.faces))
    points = np.vstack([c.points_base_m for c in records])
    step = np.repeat(np.arange(len(records)), [len(c.points_base_m) for c in records])
    distance = distances_to(points, shape)
    nearest = np.full(len(records), np.inf)
    np.minimum.at(nearest, step, distance)
    figures["stroke_scalp_distance_mm"] = float(1e3 * nearest.mean())
    figures["stroke_scalp_within_3mm_fraction"] = float(np.mean(nearest <= SCALP_NEAR_M))
    region = ground_truth.region_points_base_m()
    covered = cKDTree(points).query(region)[0] <= finger_width_m
    figures["scalp_coverage_true_fraction"] = float(covered.mean())
    return figures
