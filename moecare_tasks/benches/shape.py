"""`moecare bench shape`: the paper's Table I (shape estimation) in simulation.

The simulated MOE is pressed against a flat plate from the side (the plate touches finger 1's
outer side) and from the back (the face the wrist camera cannot see), as the paper pressed it
against an acrylic sheet. Every frame is rendered by the simulated wrist camera (noise on); the
markers come from the keypoint stage and the tracker, not from the ground truth, and drive the
smoothed ARAP estimator (ours) and open3d's Smoothed ARAP on the same handles. The error is the
unidirectional Chamfer distance from the ground-truth surface on the side the wrist camera cannot
see (area samples hidden from the camera) to the estimated mesh, over the frames in contact.
The plate is clear (not rendered); a row with hair locks over the fingers tests occlusion.
Times are the median per frame of the process's CPU time (all its threads), so they read as
time on one core and are not inflated by other load on the machine; `ms_per_frame_max` is our
worst frame (it includes a new factorisation when the set of visible markers changes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from moecare_tasks.benches.goals import GOALS, PAPER_TABLE_I_MM
from moecare_tasks.benches.pressing import MarkerCamera, fingers_mesh
from moecare_tasks.benches.varied import bench_moe, goal_rows, variation_plan, varied_label
from moecare_tasks.moe.moe_model import ContactSpec
from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.progress import progress_bar
from moecare_tasks.sim.camera import HairStrands, SceneMesh
from moecare_tasks.sim.settings import CameraConfig, VariationConfig
from moecare_tasks.sim.shapes import Plane
from perception.arap import ArapShapeEstimator
from perception.metrics import distances_to, sample_mesh
from perception.open3d_pool import o3d

DEFAULT_ROWS = (("side", 7, False), ("side", 4, False), ("back", 7, False), ("back", 4, False))
HAIR_ROW = ("back", 4, True)
ALL_ROWS = (*DEFAULT_ROWS, HAIR_ROW)
HAIR_RGB = (0.22, 0.14, 0.09)


@dataclass(frozen=True)
class ShapeBenchConfig:
    """Settings of the shape bench.

    Attributes:
        frames: pressing frames per row (after one contact-free frame).
        press_depth_m: plate travel past first touch at the last frame, m.
        plate_angle_deg: angle between the plate and the finger axis, deg (the tip touches
            first; 90 would be a plate across the tips).
        smoothness: lambda of the smoothed ARAP energy (ours and open3d's smoothed_alpha).
        iterations: our iterations per frame (warm-started).
        open3d_iterations: open3d's max_iter per frame (it starts from the free shape).
        anchor_base: hold the finger-base vertices (clamped to the wrist) at the free shape.
        eval_samples: area samples of the ground-truth surface per frame.
        hidden_tolerance_m: a sample is hidden when the camera ray hits the surface this much
            before reaching it, m.
        seed: noise seed.
    """

    frames: int = 24
    press_depth_m: float = 0.012
    plate_angle_deg: float = 30.0
    smoothness: float = 0.01
    iterations: int = 8
    open3d_iterations: int = 50
    anchor_base: bool = True
    eval_samples: int = 20000
    hidden_tolerance_m: float = 2e-4
    seed: int = 0


def _plate_pose(normal: np.ndarray, point_m: np.ndarray) -> np.ndarray:
    """Pose of a Plane SDF whose free side (outside the plate) is along `normal`."""
    z = normal / np.linalg.norm(normal)
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, point_m
    return T


def _plate(condition: str, params: MoeParams, angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Plate normal (towards the fingers) and the tip point it first touches, MOE frame."""
    f = params.finger
    if condition == "back":  # behind the fingers (+y), pushing the tips towards the camera
        normal = np.array([0.0, -np.cos(angle_rad), -np.sin(angle_rad)])
        touch = np.array([0.0, 0.5 * f.width_m, f.length_m])
    elif condition == "side":  # beside finger 1 (+x), pushing it towards finger 0
        normal = np.array([-np.cos(angle_rad), 0.0, -np.sin(angle_rad)])
        touch = np.array([0.5 * params.finger_spacing_m + 0.5 * f.width_m, 0.0, f.length_m])
    else:
        raise ValueError(f"condition must be 'side' or 'back', got {condition!r}")
    return normal, touch


def _hair(params: MoeParams) -> HairStrands:
    """Hair locks and strands across the camera side of both fingers (MOE frame)."""
    f = params.finger
    y = -0.5 * f.width_m - 0.0015
    s = 0.5 * params.finger_spacing_m + f.width_m
    t = np.linspace(0.0, 1.0, 24)[:, None]
    lines = []
    for z0, z1 in ((0.03, 0.045), (0.05, 0.06), (0.065, 0.052), (0.04, 0.025)):
        lines.append(np.hstack([-s + 2 * s * t, np.full_like(t, y), z0 + (z1 - z0) * t]))
    return HairStrands(np.array(lines), 0.0012, np.tile(HAIR_RGB, (len(lines), 1)))


def _hidden_samples(
    surface_m: np.ndarray, faces: np.ndarray, eye_m: np.ndarray, config: ShapeBenchConfig
) -> np.ndarray:
    """Area samples of a surface that the camera at `eye_m` cannot see (MOE frame)."""
    points = sample_mesh(surface_m, faces, config.eval_samples, config.seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(surface_m.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    direction = points - eye_m
    distance = np.linalg.norm(direction, axis=1)
    rays = np.hstack([np.broadcast_to(eye_m, points.shape), direction / distance[:, None]])
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return points[hit < distance - config.hidden_tolerance_m]


def _open3d_fit(
    free_m: np.ndarray,
    faces: np.ndarray,
    ids: np.ndarray,
    targets_m: np.ndarray,
    config: ShapeBenchConfig,
) -> np.ndarray:
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(free_m), o3d.utility.Vector3iVector(faces)
    )
    out = mesh.deform_as_rigid_as_possible(
        o3d.utility.IntVector(ids.tolist()),
        o3d.utility.Vector3dVector(targets_m),
        max_iter=config.open3d_iterations,
        energy=o3d.geometry.DeformAsRigidAsPossibleEnergy.Smoothed,
        smoothed_alpha=config.smoothness,
    )
    return np.asarray(out.vertices)


def run_row(
    condition: str,
    markers_per_finger: int,
    hair: bool,
    config: ShapeBenchConfig = ShapeBenchConfig(),
    camera: CameraConfig | None = None,
    variation: VariationConfig = VariationConfig(),
    calibrated: bool = False,
) -> dict:
    """Press, render, detect, track and fit one row; returns its figures (units in names).

    `camera` defaults to the simulated D405 (CameraConfig()). With `variation` on, the
    simulated MOE differs from the template that perception fits; with `calibrated`, the
    template is first calibrated on that MOE's free fingers (`benches.varied`).
    """
    camera = camera or CameraConfig()
    params = MoeParams(finger=replace(FingerParams(), n_markers=markers_per_finger))
    moe = bench_moe(params, camera, variation, calibrated, config.seed)
    model = moe.truth
    faces = model.surface_faces
    tendons = np.zeros(4)
    free = moe.template_free(tendons)
    ids = moe.template.marker_vertex_ids
    rest = moe.template_rest()
    anchors = np.flatnonzero(rest[:, 2] < 1e-6) if config.anchor_base else None
    estimator = ArapShapeEstimator(
        rest,
        faces,
        ids,
        anchor_vertex_ids=anchors,
        smoothness=config.smoothness,
        iterations=config.iterations,
    )
    view = MarkerCamera(moe.camera, free[ids], moe.T_moe_cam, moe.T_moe_cam_true)
    T_moe_cam = moe.T_moe_cam_true
    marker_rest = moe.markers.at(model.rest_surface_m)
    normal, touch = _plate(condition, model.params, np.deg2rad(config.plate_angle_deg))
    strands = _hair(model.params) if hair else None
    rng = np.random.default_rng(config.seed)
    steps = np.arange(1, config.frames + 1) / config.frames
    travel = np.concatenate([[-0.002], config.press_depth_m * steps])  # first frame: no contact
    warm = None
    ours_s, theirs_s, keypoints_s, errors, visible, deflection = [], [], [], [], [], []
    marker_errors: list[float] = []
    label = f"shape bench, {condition}, {markers_per_finger} markers{', hair' if hair else ''}"
    bar = progress_bar(len(travel), label, "frame")
    for depth in travel:
        bar.update(1)
        plate = Plane(pose=_plate_pose(normal, touch + depth * normal))
        truth = model.solve(moe.tendon_true(tendons), ContactSpec(plate), warm=warm)
        warm = truth.state
        fingers = fingers_mesh(model, truth.surface_m, marker_rest)
        scene: list[SceneMesh] = [fingers]
        if strands is not None:
            scene.append(strands.draped_over(fingers).mesh())
        markers = view.see(scene, rng)
        keypoints_s.append(markers.keypoint_seconds)
        seen = markers.visible
        markers_moe = markers.positions_moe_m
        true_markers = moe.markers.at(truth.surface_m)
        marker_errors.extend(np.linalg.norm(markers_moe[seen] - true_markers[seen], axis=1))
        start = time.process_time()
        ours = estimator.fit(markers_moe, rest_vertices_m=free)
        ours_s.append(time.process_time() - start)
        targets = (
            markers_moe[seen] if anchors is None else np.vstack([markers_moe[seen], free[anchors]])
        )
        o3d_ids = np.concatenate([ids[seen], [] if anchors is None else anchors]).astype(int)
        start = time.process_time()
        theirs = _open3d_fit(free, faces, o3d_ids, targets, config)
        theirs_s.append(time.process_time() - start)
        visible.append(seen.mean())
        if not truth.contact_label.any():
            continue
        deflection.append(np.linalg.norm(truth.surface_m - free, axis=1).max())
        hidden = _hidden_samples(truth.surface_m, faces, T_moe_cam[:3, 3], config)
        errors.append([distances_to(hidden, (shape, faces)) for shape in (ours, theirs, free)])
    bar.close()
    if not errors:
        raise RuntimeError(f"the {condition} plate never touched the fingers: nothing measured")
    per_frame = np.array([[d.mean() for d in e] for e in errors]) * 1e3  # (frames, 3) mm
    per_frame_max = np.array([[d.max() for d in e] for e in errors]) * 1e3
    paper = PAPER_TABLE_I_MM.get((condition, markers_per_finger), (float("nan"),) * 2)
    return {
        "condition": condition,
        "markers_per_finger": markers_per_finger,
        "hair": hair,
        "variation": variation.seed,
        "factor": variation.factor,
        "calibrated": calibrated,
        **(
            {}
            if moe.calibration is None
            else {"calibration_residual_mm": moe.calibration.residual_mm}
        ),
        "frames_in_contact": len(errors),
        "surface_vertices": len(free),
        "markers_visible_fraction": float(np.mean(visible)),
        "max_deflection_mm": 1e3 * float(np.max(deflection)),
        "marker_error_mm": 1e3 * float(np.mean(marker_errors)),
        "marker_error_max_mm": 1e3 * float(np.max(marker_errors)),
        "avg_cd_mm": float(per_frame[:, 0].mean()),
        "max_cd_mm": float(per_frame_max[:, 0].max()),
        "avg_cd_mm_open3d": float(per_frame[:, 1].mean()),
        "max_cd_mm_open3d": float(per_frame_max[:, 1].max()),
        "avg_cd_mm_free_shape": float(per_frame[:, 2].mean()),
        "ms_per_frame": 1e3 * float(np.median(ours_s)),
        "ms_per_frame_max": 1e3 * float(np.max(ours_s)),
        "ms_per_frame_open3d": 1e3 * float(np.median(theirs_s)),
        "ms_per_frame_keypoints": 1e3 * float(np.median(keypoints_s)),
        "paper_avg_cd_mm": paper[0],
        "paper_max_cd_mm": paper[1],
    }


FACTOR_ROWS = (("side", 4, False), ("back", 4, False))
"""The rows each variation factor is measured on alone (the goal's four markers per finger)."""


def variation_rows(
    seed: int, factor: str | None = None
) -> list[tuple[tuple[str, int, bool], VariationConfig, bool]]:
    """The bench's rows on a MOE varied with `seed` (`varied.variation_plan`): every row for
    each set, except that a factor alone without `factor` is measured on FACTOR_ROWS."""
    rows = []
    for variation, calibrated in variation_plan(seed, factor):
        alone = factor is None and variation.factor is not None
        rows += [(row, variation, calibrated) for row in (FACTOR_ROWS if alone else ALL_ROWS)]
    return rows


def run_shape_bench(
    rows: tuple[tuple[str, int, bool], ...] = (*DEFAULT_ROWS, HAIR_ROW),
    config: ShapeBenchConfig = ShapeBenchConfig(),
    camera: CameraConfig | None = None,
) -> list[dict]:
    """All rows of the bench: (condition 'side'|'back', markers per finger, hair) each."""
    return [run_row(c, k, h, config, camera) for c, k, h in rows]


def format_table(rows: list[dict]) -> str:
    """The rows as a text table beside the paper's figures."""
    head = (
        f"{'contact':8s}{'markers':>8s}{'hair':>6s}{'varied':>13s}{'cal':>4s}"
        f"{'avg CD':>9s}{'max CD':>9s}"
        f"{'paper':>13s}{'o3d avg':>9s}{'o3d max':>9s}{'free avg':>9s}"
        f"{'ms ours':>9s}{'ms o3d':>9s}{'seen':>6s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        paper = f"{r['paper_avg_cd_mm']:.2f}/{r['paper_max_cd_mm']:.2f}"
        lines.append(
            f"{r['condition']:8s}{r['markers_per_finger']:8d}{'yes' if r['hair'] else 'no':>6s}"
            f"{varied_label(r):>13s}{'yes' if r.get('calibrated') else 'no':>4s}"
            f"{r['avg_cd_mm']:9.2f}{r['max_cd_mm']:9.2f}{paper:>13s}"
            f"{r['avg_cd_mm_open3d']:9.2f}{r['max_cd_mm_open3d']:9.2f}"
            f"{r['avg_cd_mm_free_shape']:9.2f}{r['ms_per_frame']:9.2f}"
            f"{r['ms_per_frame_open3d']:9.2f}{r['markers_visible_fraction']:6.2f}"
        )
    lines.append(
        "CD: unidirectional Chamfer distance, mm, from the ground truth hidden from the wrist "
        "camera to the estimate (paper: Table I); 'free': the contact-free shape as estimate. "
        "varied: the variation seed/factor of the simulated MOE ('all': every factor); cal: "
        "perception fits a template calibrated on it."
    )
    return "\n".join(lines)


def goals(rows: list[dict]) -> dict[str, bool]:
    """The shape goals (`goals.GOALS['shape.*']`), each met or not on every row: the average
    CD with four markers per finger (hair rows included; on a varied MOE, its calibrated rows
    with every factor), the time per frame, the speed-up
    over open3d, and accuracy at least open3d's."""
    four = [r for r in goal_rows(rows) if r["markers_per_finger"] == 4]
    cd, ms, speedup = (
        GOALS[f"shape.{k}"] for k in ("avg_cd_4_markers", "ms_per_frame", "speedup_vs_open3d")
    )
    return {
        "avg_cd_4_markers_le_1mm": bool(four) and all(cd.met(r["avg_cd_mm"]) for r in four),
        "ms_per_frame_le_10": all(ms.met(r["ms_per_frame"]) for r in rows),
        "speedup_ge_5x_vs_open3d": all(
            speedup.met(r["ms_per_frame_open3d"] / r["ms_per_frame"]) for r in rows
        ),
        "accuracy_ge_open3d": all(r["avg_cd_mm"] <= r["avg_cd_mm_open3d"] for r in rows),
    }
