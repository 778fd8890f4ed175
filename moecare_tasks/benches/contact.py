"""`moecare bench contact`: the paper's Table II (contact estimation) in simulation.

Rows: a bald head, the same head under a 5 mm wig (hair layer, loose strands, locks caught
around the fingers) and an arm under a gown; subjects are seeded with seeds the training set
does not draw (the dataset draws its objects from its own 62-bit seeds). Each contact condition
aims a random point of the subject's task region: MOE, at a random tendon state, approaches along
the surface's inward normal with its finger axis tilted from it at random and turned at random
about it, from just clear of the surface (first touch found by bisection on the subject's SDF) to
a random depth, in steps, stopping early when the true net force would pass the force limit.
Every frame is solved by the finger model, rendered by the simulated wrist camera (noise on,
hair and gown in the scene), and goes through the whole chain: keypoints, marker tracking, ARAP
(warm-started along the press, the free shape of the tendon state as rest shape), then the
contact estimators on the last frame, each told the direction MOE moved (in its own frame), as
the probe cycle knows it: ours (the DGCNN), the baseline (KNN, after Zöller et al.; its point the
predicted segment's surface vertex furthest along that direction) and, as a
geometric reference, the fitted surface furthest along that direction (`TipContactEstimator`).
The predicted points are registered in the base frame and
pooled over a row's conditions; the figures are the average and maximum unidirectional Chamfer
distance from them to the ground-truth bald surface (mm), as the paper reports, beside per-vertex
precision, recall and IoU against the simulator's labels (pooled counts; for the baseline, the
predicted segment's vertices), the force error of ours (N) and the CPU time per shape.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.benches.goals import GOALS, PAPER_TABLE_II_MM
from moecare_tasks.benches.pressing import (
    MarkerCamera,
    fingers_mesh,
    first_touch,
    moved_along,
    press_pose,
    solve_against,
)
from moecare_tasks.benches.varied import BenchMoe, bench_moe, goal_rows, varied_label
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.progress import progress_bar
from moecare_tasks.sim.camera import SceneMesh
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig, VariationConfig
from moecare_tasks.sim.subject_types import Subject
from moecare_tasks.sim.subjects import build_subject, caught_hair_locks
from perception import poses
from perception.arap import ArapShapeEstimator
from perception.contact_model import DEFAULT_CHECKPOINT, ContactEstimator, ContactModelConfig
from perception.knn_baseline import KnnContactBaseline, segment_point
from perception.metrics import distances_to, mask_scores
from perception.tip_contact import TipContactEstimator

SUBJECTS = ("bald", "wig", "arm")
METHODS = ("ours", "baseline", "extreme")


@dataclass(frozen=True)
class ContactBenchConfig:
    """Settings of the contact bench.

    Attributes:
        conditions: contact conditions per row, in SUBJECTS order (bald, wig, arm).
        head_seed: seed of the head (the bald and wig rows use the same head).
        arm_seed: seed of the arm.
        wig_thickness_m: the wig's hair layer, m.
        max_tendon_m: tendon displacements are uniform in [-max, max] per servo, m.
        tilt_rad: largest angle between the finger axis and the surface's inward normal.
        press_depth_m: range of the deepest travel past first touch, m.
        press_step_m: travel between frames, m.
        start_clearance_m: the first (contact-free) frame is this far before first touch, m.
        force_limit_n: the press stops before a frame whose true net force exceeds this, N.
        checkpoint: contact DGCNN checkpoint; empty: the shipped one.
        baseline: fitted KNN baseline (npz); empty: the one beside the checkpoint.
        smoothness: ARAP smoothness (as the shape stage).
        arap_iterations: ARAP iterations per frame.
        seed: conditions and camera noise.
        camera: the wrist camera model.
        variation: how the simulated MOE differs from the template perception fits (off by
            default).
        calibrated: perception fits a template calibrated on the (varied) MOE's free fingers.
    """

    conditions: tuple[int, int, int] = (30, 30, 15)
    head_seed: int = 7001
    arm_seed: int = 7002
    wig_thickness_m: float = 0.005
    max_tendon_m: float = 0.003
    tilt_rad: float = 0.6
    press_depth_m: tuple[float, float] = (0.004, 0.012)
    press_step_m: float = 0.002
    start_clearance_m: float = 0.002
    force_limit_n: float = 3.0
    checkpoint: str = ""
    baseline: str = ""
    smoothness: float = 0.01
    arap_iterations: int = 8
    seed: int = 0
    camera: CameraConfig = field(default_factory=CameraConfig)
    variation: VariationConfig = field(default_factory=VariationConfig)
    calibrated: bool = False

    def __post_init__(self) -> None:
        if len(self.conditions) != len(SUBJECTS) or min(self.conditions) < 0:
            raise ValueError(
                f"conditions needs {len(SUBJECTS)} counts >= 0 ({', '.join(SUBJECTS)})"
            )
        if self.press_step_m <= 0 or self.press_depth_m[0] <= 0:
            raise ValueError("press_step_m and press_depth_m must be > 0")


def subject_config(name: str, config: ContactBenchConfig) -> SubjectConfig:
    """The subject of a bench row: 'bald', 'wig' (the same head) or 'arm'."""
    if name == "bald":
        return SubjectConfig(kind="head", seed=config.head_seed, hair_thickness_m=0.0)
    if name == "wig":
        return SubjectConfig(
            kind="head", seed=config.head_seed, hair_thickness_m=config.wig_thickness_m
        )
    if name == "arm":
        return SubjectConfig(kind="arm", seed=config.arm_seed, cover="gown")
    raise ValueError(f"unknown bench subject {name!r}; valid: {', '.join(SUBJECTS)}")


@dataclass
class _Chain:
    """The perception chain of the bench: the MOE (as simulated and as perceived), ARAP and
    the estimators."""

    moe: BenchMoe
    estimator: ArapShapeEstimator
    ours: ContactEstimator
    baseline: KnnContactBaseline
    extreme: TipContactEstimator
    camera: CameraConfig


def _condition(
    chain: _Chain,
    subject: Subject,
    hair: SubjectConfig,
    config: ContactBenchConfig,
    rng: np.random.Generator,
    scene: list[SceneMesh],
    strands,
) -> dict | None:
    """Press one condition through the chain; its predictions and truth, or None when the
    press never labelled a contact."""
    moe = chain.moe
    model, cam = moe.truth, chain.camera
    gt = subject.ground_truth
    region = np.flatnonzero(gt.region_mask)
    vertex = int(rng.choice(region))
    R_bs = subject.T_base_subject[:3, :3]
    target = R_bs @ gt.surface.vertices[vertex] + subject.T_base_subject[:3, 3]
    normal = R_bs @ gt.surface.vertex_normals[vertex]
    tilt_axis = np.cross(normal, rng.normal(size=3))
    tilt_axis /= np.linalg.norm(tilt_axis)
    axis = Rotation.from_rotvec(rng.uniform(0.0, config.tilt_rad) * tilt_axis).apply(-normal)
    u = rng.uniform(-config.max_tendon_m, config.max_tendon_m, 4)  # as the servos read it
    free = model.solve(moe.tendon_true(u))
    perceived_free = moe.template_free(u)
    tip = free.surface_m[int(rng.choice(np.flatnonzero(free.surface_m[:, 2] > 0.06)))]
    T0 = press_pose(axis, rng.uniform(0.0, 2.0 * np.pi), np.zeros(3))
    T0[:3, 3] = target + 0.03 * normal - T0[:3, :3] @ tip
    direction = -normal
    touch = first_touch(subject, T0, direction, free.surface_m)
    deepest = rng.uniform(*config.press_depth_m)
    n_steps = int(np.ceil(deepest / config.press_step_m))
    travels = touch + np.concatenate(
        [[-config.start_clearance_m], deepest * np.arange(1, n_steps + 1) / n_steps]
    )
    view = MarkerCamera(
        cam, perceived_free[moe.template.marker_vertex_ids], moe.T_moe_cam, moe.T_moe_cam_true
    )
    marker_rest = moe.markers.at(model.rest_surface_m)
    chain.estimator.reset(perceived_free)
    warm, last, fitted, visible, caught = None, None, None, [], None
    for j, s in enumerate(travels):
        T_base_moe = moved_along(T0, direction, s)
        truth = solve_against(model, moe.tendon_true(u), subject, T_base_moe, warm)
        if last is not None and np.linalg.norm(truth.net_force_n) > config.force_limit_n:
            break  # the force guard would stop the press here
        warm, last = truth.state, (truth, T_base_moe)
        fingers_moe = fingers_mesh(model, truth.surface_m, marker_rest)
        fingers = fingers_moe.transformed(T_base_moe)
        meshes = [fingers, *scene]
        if strands is not None:
            meshes.append(strands.draped_over(fingers).mesh())
            if (
                caught is None
                and truth.surface_distance_m.min() < subject.layer_thickness_m + 0.002
            ):
                caught = caught_hair_locks(rng, hair, model.params)
            if caught is not None:
                meshes.append(caught.draped_over(fingers_moe).transformed(T_base_moe).mesh())
        markers = view.see(meshes, rng, T_base_moe)
        visible.append(markers.visible.mean())
        fitted = chain.estimator.fit(
            markers.positions_moe_m,
            rest_vertices_m=perceived_free,
            iterations=3 * config.arap_iterations if j == 0 else config.arap_iterations,
        )
    truth, T_base_moe = last
    if not truth.contact_label.any():
        return None
    approach_moe = T_base_moe[:3, :3].T @ direction
    start = time.process_time()
    probabilities, force = chain.ours.estimate(fitted, perceived_free, approach_moe)
    seconds = time.process_time() - start
    ours = chain.ours.contact_points(fitted, probabilities)
    features = chain.baseline.features(fitted, perceived_free)
    segment = int(chain.baseline.predict(features)[0])
    segment_mask = chain.baseline.vertex_classes == segment
    base_point = segment_point(fitted, segment_mask, approach_moe)
    extreme = chain.extreme.mask(fitted, perceived_free, approach_moe)
    if not extreme.any():  # no finger deflected past the estimator's threshold: both extremes
        extreme = chain.extreme.mask(fitted, perceived_free, approach_moe, min_deflection_m=0.0)

    def to_base(points: np.ndarray) -> np.ndarray:
        return poses.apply(T_base_moe, points)

    return {
        "ours_points": to_base(ours),
        "ours_mask": chain.ours.contact_mask(probabilities),
        "baseline_points": to_base(base_point[None]),
        "baseline_mask": segment_mask,
        "extreme_points": to_base(fitted[extreme]),
        "extreme_mask": extreme,
        "label": truth.contact_label,
        "true_points": to_base(truth.surface_m[truth.contact_label]),
        "force_error_n": float(np.linalg.norm(force - truth.net_force_n)),
        "force_n": float(np.linalg.norm(truth.net_force_n)),
        "seconds": seconds,
        "visible": float(np.mean(visible)),
    }


def _scores(masks: list[np.ndarray], labels: list[np.ndarray]) -> dict[str, float]:
    return mask_scores(np.concatenate(masks), np.concatenate(labels))


def run_row(name: str, n_conditions: int, chain: _Chain, config: ContactBenchConfig) -> list[dict]:
    """One subject's conditions; the two rows (ours, baseline) of its figures."""
    hair = subject_config(name, config)
    subject = build_subject(hair)
    scene = [m.transformed(subject.T_base_subject) for m in subject.visuals]
    strands = (
        None if subject.strands is None else subject.strands.transformed(subject.T_base_subject)
    )
    rng = np.random.default_rng([config.seed, SUBJECTS.index(name)])
    surface = subject.ground_truth.surface_base()
    truth_mesh = (np.asarray(surface.vertices), np.asarray(surface.faces))
    results = []
    skipped = 0
    bar = progress_bar(n_conditions, f"contact bench, {name}", "press")
    while len(results) < n_conditions:
        result = _condition(chain, subject, hair, config, rng, scene, strands)
        if result is None:
            skipped += 1
            bar.set_postfix_str(f"{skipped} without contact")
            if skipped > 3 * n_conditions + 10:
                raise RuntimeError(f"{name}: too many presses without contact")
            continue
        results.append(result)
        bar.update(1)
    bar.close()
    true_d = distances_to(np.concatenate([r["true_points"] for r in results]), truth_mesh)
    rows = []
    for method in METHODS:
        points = [r[f"{method}_points"] for r in results]
        pooled = np.concatenate(points) if points else np.empty((0, 3))
        d = distances_to(pooled, truth_mesh) * 1e3 if len(pooled) else np.array([np.nan])
        paper = PAPER_TABLE_II_MM.get((name, method), (None, None))
        row = {
            "subject": name,
            "method": method,
            "variation": config.variation.seed,
            "factor": config.variation.factor,
            "calibrated": config.calibrated,
            "conditions": len(results),
            "presses_without_contact": skipped,
            "points": len(pooled),
            "conditions_without_points": int(sum(len(p) == 0 for p in points)),
            "avg_cd_mm": float(np.mean(d)),
            "max_cd_mm": float(np.max(d)),
            "paper_avg_cd_mm": paper[0],
            "paper_max_cd_mm": paper[1],
            **_scores([r[f"{method}_mask"] for r in results], [r["label"] for r in results]),
            "true_contact_avg_cd_mm": 1e3 * float(true_d.mean()),
            "markers_visible_fraction": float(np.mean([r["visible"] for r in results])),
        }
        if method == "ours":
            errors = np.array([r["force_error_n"] for r in results])
            row["force_error_mean_n"] = float(errors.mean())
            row["force_error_p95_n"] = float(np.percentile(errors, 95))
            row["true_force_mean_n"] = float(np.mean([r["force_n"] for r in results]))
            row["ms_per_shape"] = 1e3 * float(np.median([r["seconds"] for r in results]))
        rows.append(row)
    return rows


def run_contact_bench(config: ContactBenchConfig = ContactBenchConfig()) -> list[dict]:
    """All rows: for each subject with conditions, one per method (METHODS order)."""
    moe = bench_moe(MoeParams(), config.camera, config.variation, config.calibrated, config.seed)
    model = moe.template
    rest = moe.template_rest()
    anchors = np.flatnonzero(rest[:, 2] < 1e-6)
    estimator = ArapShapeEstimator(
        rest,
        model.surface_faces,
        model.marker_vertex_ids,
        anchor_vertex_ids=anchors,
        smoothness=config.smoothness,
        iterations=config.arap_iterations,
    )
    checkpoint = Path(config.checkpoint) if config.checkpoint else DEFAULT_CHECKPOINT
    ours = ContactEstimator(ContactModelConfig(checkpoint=str(checkpoint), device="cpu", threads=1))
    if ours.n_vertices != len(model.rest_surface_m):
        raise ValueError(
            f"{checkpoint} was trained on {ours.n_vertices} vertices; the model has "
            f"{len(model.rest_surface_m)}: retrain it on a dataset of this finger mesh"
        )
    baseline_path = (
        Path(config.baseline)
        if config.baseline
        else checkpoint.with_name(f"{checkpoint.stem}_knn.npz")
    )
    if not baseline_path.is_file():
        raise ValueError(f"no KNN baseline at {baseline_path}; `moecare train contact` writes one")
    knn = KnnContactBaseline.load(baseline_path)
    extreme = TipContactEstimator(model.finger_of_vertex)
    chain = _Chain(moe, estimator, ours, knn, extreme, moe.camera)
    rows = []
    for name, n in zip(SUBJECTS, config.conditions, strict=True):
        if n:
            rows.extend(run_row(name, n, chain, config))
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a text table beside the paper's figures."""
    head = (
        f"{'subject':8s}{'method':>10s}{'varied':>13s}{'cal':>4s}{'n':>4s}{'avg CD':>9s}"
        f"{'max CD':>9s}{'paper':>13s}"
        f"{'P':>6s}{'R':>6s}{'IoU':>6s}{'F err':>7s}{'F p95':>7s}{'ms':>7s}{'seen':>6s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        paper = (
            f"{r['paper_avg_cd_mm']:.2f}/{r['paper_max_cd_mm']:.2f}"
            if r["paper_avg_cd_mm"] is not None
            else "—"
        )
        force = (
            f"{r['force_error_mean_n']:7.2f}{r['force_error_p95_n']:7.2f}{r['ms_per_shape']:7.1f}"
            if "force_error_mean_n" in r
            else f"{'':7s}{'':7s}{'':7s}"
        )
        lines.append(
            f"{r['subject']:8s}{r['method']:>10s}{varied_label(r):>13s}"
            f"{'yes' if r.get('calibrated') else 'no':>4s}{r['conditions']:4d}{r['avg_cd_mm']:9.2f}"
            f"{r['max_cd_mm']:9.2f}{paper:>13s}{r['precision']:6.2f}{r['recall']:6.2f}"
            f"{r['iou']:6.2f}{force}{r['markers_visible_fraction']:6.2f}"
        )
    lines.append(
        "CD: unidirectional Chamfer distance, mm, from the predicted contact points (base frame, "
        "pooled over the conditions) to the bald ground-truth surface (paper: Table II). "
        "P/R/IoU: per-vertex against the simulator's labels. F err: net force error, N. "
        "ms: CPU per shape. varied: the variation seed/factor of the simulated MOE ('all': "
        "every factor); cal: perception fits a template calibrated on it."
    )
    return "\n".join(lines)


def goals(rows: list[dict]) -> dict[str, bool]:
    """The contact goals (`goals.GOALS['contact.*']`), each met or not: ours' average CD
    against the paper's on every row, below our baseline's on every row, and the network's
    time per shape; on a varied MOE, on its calibrated rows with every factor."""
    rows = goal_rows(rows)
    ours = {r["subject"]: r for r in rows if r["method"] == "ours"}
    base = {r["subject"]: r for r in rows if r["method"] == "baseline"}
    share, ms = GOALS["contact.avg_cd_vs_paper"], GOALS["contact.ms_per_shape"]
    return {
        "avg_cd_30pct_below_paper": bool(ours)
        and all(share.met(r["avg_cd_mm"] / r["paper_avg_cd_mm"]) for r in ours.values()),
        "avg_cd_below_baseline": bool(ours)
        and all(ours[s]["avg_cd_mm"] < base[s]["avg_cd_mm"] for s in ours if s in base),
        "ms_per_shape_le_50": bool(ours) and all(ms.met(r["ms_per_shape"]) for r in ours.values()),
    }
