"""`moecare bench pipeline`: the per-frame perception chain at the camera rate, on one core.

Pressing frames are recorded once from the simulator: MOE presses a seeded head under a 5 mm wig
(hair layer, loose strands over the fingers) along its finger axis, as the probe cycle does,
at random tendon states, and every frame is rendered by the simulated wrist camera (noise on)
at 424x240 and at the D405's 848x480. Each recorded press is then replayed through the
perception pipeline the rig uses (`perception.pipeline.MoeCarePipeline`), frame by frame:

- keypoints: red marker detection (`MoeCarePipeline.detect`),
- identities: marker tracking (`MoeCarePipeline.identify`),
- arap: the smoothed-rotation ARAP fit of both fingers,
- contact: the contact network, its contact points and its force.

Two paths run on the same frames in the same process: `reference`, the plain chain the fast
path must agree with (whole-frame detection, the edge-wise EdgeConv), and `fast`, the default
(detection inside rectangles around the tracker's expected markers, EdgeConv pooling before
its batch norm). ARAP is the same in both. Stage times are the process's CPU time per call with
torch, OpenCV and OpenMP held to one thread, so they read as time on one core and hardly move
with other load on the machine; `total` is the sum of the stages per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from moecare_tasks.benches.contact import ContactBenchConfig, subject_config
from moecare_tasks.benches.goals import GOALS
from moecare_tasks.benches.pressing import (
    fingers_mesh,
    first_touch,
    moved_along,
    press_pose,
    solve_against,
)
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.perception_setup import finger_template
from moecare_tasks.sim.camera import render
from moecare_tasks.sim.settings import CameraConfig
from moecare_tasks.sim.subjects import build_subject
from perception import poses
from perception.contact_model import ContactEstimator, ContactModelConfig
from perception.dgcnn import EdgeConv
from perception.keypoints import KeypointConfig
from perception.pipeline import MoeCarePipeline

STAGES = ("keypoints", "identities", "arap", "contact")
PATHS = ("reference", "fast")


@dataclass(frozen=True)
class PipelineBenchConfig:
    """Settings of the pipeline bench.

    Attributes:
        presses: recorded presses.
        frames: frames per press: one just clear of the hair, then evenly deeper.
        press_depth_m: travel past first touch at the last frame, m.
        max_tendon_m: tendon displacements are uniform in [-max, max] per servo, m.
        resolutions: (width, height) of the recorded frames, px.
        repeats: replays of every press per path (more samples for the percentiles).
        head_seed: seed of the head.
        seed: presses and camera noise.
    """

    presses: int = 4
    frames: int = 10
    press_depth_m: float = 0.008
    max_tendon_m: float = 0.003
    resolutions: tuple[tuple[int, int], ...] = ((424, 240), (848, 480))
    repeats: int = 2
    head_seed: int = 7001
    seed: int = 0
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self) -> None:
        if self.presses < 1 or self.frames < 2 or self.repeats < 1:
            raise ValueError("need presses >= 1, frames >= 2 and repeats >= 1")
        if not self.resolutions or min(min(r) for r in self.resolutions) < 16:
            raise ValueError("resolutions must be (width, height) pairs of at least 16 px")


@dataclass
class RecordedPress:
    """One press as the camera saw it, with what the pipeline is told beside the frames.

    Attributes:
        tendon_m: (4,) tendon displacements, m.
        free_m: (V, 3) the free finger surface for that tendon state, MOE frame, m.
        frames: per (width, height), the press's (colour, depth) frames.
        truth_m: per frame, the true finger surface, MOE frame, m.
    """

    tendon_m: np.ndarray
    free_m: np.ndarray
    frames: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]]
    truth_m: list[np.ndarray]


def cameras(config: PipelineBenchConfig) -> dict[tuple[int, int], CameraConfig]:
    """The camera at each of the bench's resolutions."""
    return {(w, h): config.camera.resized(w, h) for w, h in config.resolutions}


def record_presses(config: PipelineBenchConfig, model: MoeModel) -> list[RecordedPress]:
    """Press the wig head `config.presses` times along the finger axis and render each frame
    at every resolution."""
    bench = ContactBenchConfig(head_seed=config.head_seed)
    subject = build_subject(subject_config("wig", bench))
    scene = [m.transformed(subject.T_base_subject) for m in subject.visuals]
    strands = subject.strands.transformed(subject.T_base_subject)
    views = cameras(config)
    rng = np.random.default_rng(config.seed)
    gt = subject.ground_truth
    region = np.flatnonzero(gt.region_mask)
    R_bs, t_bs = subject.T_base_subject[:3, :3], subject.T_base_subject[:3, 3]
    presses = []
    while len(presses) < config.presses:
        vertex = int(rng.choice(region))
        target = R_bs @ gt.surface.vertices[vertex] + t_bs
        normal = R_bs @ gt.surface.vertex_normals[vertex]
        tendon = rng.uniform(-config.max_tendon_m, config.max_tendon_m, 4)
        free = model.solve(tendon)
        tip = free.surface_m[int(np.argmax(free.surface_m[:, 2]))]
        T0 = press_pose(
            -normal, rng.uniform(0.0, 2.0 * np.pi), np.zeros(3)
        )  # fingers along -normal
        T0[:3, 3] = target + 0.03 * normal - T0[:3, :3] @ tip
        try:
            touch = first_touch(subject, T0, -normal, free.surface_m)
        except RuntimeError:
            continue
        travels = touch + np.concatenate(
            [[-0.002], np.linspace(0.0, config.press_depth_m, config.frames)[1:]]
        )
        frames: dict[tuple[int, int], list] = {size: [] for size in views}
        truths, warm = [], None
        for s in travels:
            T_base_moe = moved_along(T0, -normal, s)
            truth = solve_against(model, tendon, subject, T_base_moe, warm)
            warm = truth.state
            fingers = fingers_mesh(model, truth.surface_m).transformed(T_base_moe)
            meshes = [fingers, *scene, strands.draped_over(fingers).mesh()]
            for size, camera in views.items():
                frames[size].append(render(camera, T_base_moe @ camera.T_moe_cam(), meshes, rng))
            truths.append(truth.surface_m)
        presses.append(RecordedPress(tendon, free.surface_m, frames, truths))
    return presses


def make_pipeline(
    model: MoeModel, camera: CameraConfig, contact: ContactEstimator, path: str
) -> MoeCarePipeline:
    """The rig's perception pipeline for one path (`replay` gives it each press's free
    shape; the bench never touches its surface model)."""
    rest = model.rest_surface_m
    template = finger_template(model, camera.T_moe_cam())
    keypoints = KeypointConfig() if path == "fast" else KeypointConfig(roi_margin_m=0.0)
    return MoeCarePipeline(
        template, lambda *_: rest, contact.estimate_contact, surface=None, keypoints=keypoints
    )


@dataclass
class FrameResult:
    """What one frame gave on one path, and what each stage cost (CPU s)."""

    visible: np.ndarray
    markers_cam_m: np.ndarray
    fitted_m: np.ndarray
    contact_points_m: np.ndarray
    force_n: np.ndarray
    seconds: dict[str, float]


def replay(
    press: RecordedPress,
    size: tuple[int, int],
    camera: CameraConfig,
    pipeline: MoeCarePipeline,
    path: str,
) -> list[FrameResult]:
    """Run one recorded press through `pipeline` on `path`, timing every stage."""
    EdgeConv.pool_first = path == "fast"
    pipeline.free_shape = lambda tendon_m, gravity_moe_m_s2: press.free_m
    K = camera.K()
    T_moe_cam = camera.T_moe_cam()
    gravity = np.zeros(3)
    pipeline.reset_tracking(press.tendon_m, gravity)
    results = []
    for color, depth in press.frames[size]:
        seconds: dict[str, float] = {}
        timed = _Timer(seconds)
        detections = timed("keypoints", pipeline.detect, color, depth, K)
        markers = timed("identities", pipeline.identify, detections)
        markers_moe = poses.apply(T_moe_cam, markers.positions_cam_m)
        markers_moe[~markers.visible] = np.nan
        shape = timed("arap", pipeline.estimate_shape, markers_moe, press.tendon_m, gravity)
        estimate = timed("contact", pipeline.estimate_contact, shape)
        results.append(
            FrameResult(
                markers.visible.copy(),
                markers.positions_cam_m.copy(),
                shape.vertices_moe_m,
                np.asarray(estimate.points_moe_m),
                np.asarray(estimate.force_moe_n),
                seconds,
            )
        )
    return results


class _Timer:
    """`timer(stage, fn, *args)`: fn(*args), its CPU seconds kept under `stage`."""

    def __init__(self, seconds: dict[str, float]) -> None:
        self.seconds = seconds

    def __call__(self, stage: str, fn: Callable, *args):
        start = time.process_time()
        out = fn(*args)
        self.seconds[stage] = time.process_time() - start
        return out


def limit_threads() -> None:
    """One thread for torch and OpenCV (OpenMP, which open3d's clustering uses, reads
    OMP_NUM_THREADS when it loads: the CLI sets it before importing this module)."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def run_pipeline_bench(
    config: PipelineBenchConfig = PipelineBenchConfig(),
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict], dict]:
    """Record the presses, replay them on both paths; the rows and how the paths agree.

    Returns:
        rows: per resolution, path and stage (STAGES, then 'total'): {resolution, path, stage,
            ms_median, ms_p95, frames}; the fast path's rows also give `speedup` (reference
            median over fast median).
        agreement: per resolution, the largest differences between the paths over all frames:
            marker visibility (count of differing flags), marker and shape (m), contact point
            sets (count of frames that differ), force (N).
    """
    limit_threads()
    model = MoeModel(MoeParams())
    start = time.monotonic()
    presses = record_presses(config, model)
    if progress:
        progress(f"recorded {len(presses)} presses in {time.monotonic() - start:.0f} s")
    contact = ContactEstimator(ContactModelConfig(device="cpu", threads=1))
    rows, agreement = [], {}
    try:
        for size, camera in cameras(config).items():
            label = f"{size[0]}x{size[1]}"
            results: dict[str, list[list[FrameResult]]] = {p: [] for p in PATHS}
            pipelines = {p: make_pipeline(model, camera, contact, p) for p in PATHS}
            for _ in range(config.repeats):
                for press in presses:
                    for path in PATHS:  # interleaved, so both see the same machine load
                        results[path].append(replay(press, size, camera, pipelines[path], path))
            medians = {}
            for path in PATHS:
                frames = [f for run in results[path] for f in run]
                per_stage = {s: np.array([f.seconds[s] for f in frames]) * 1e3 for s in STAGES}
                per_stage["total"] = sum(per_stage[s] for s in STAGES)
                for stage, ms in per_stage.items():
                    row = {
                        "resolution": label,
                        "path": path,
                        "stage": stage,
                        "ms_median": float(np.median(ms)),
                        "ms_p95": float(np.percentile(ms, 95)),
                        "frames": len(ms),
                    }
                    medians[path, stage] = row["ms_median"]
                    if path == "fast":
                        row["speedup"] = medians["reference", stage] / max(row["ms_median"], 1e-9)
                    rows.append(row)
            agreement[label] = compare(results["reference"], results["fast"])
            if progress:
                progress(
                    f"{label}: total {medians['reference', 'total']:.1f} ms (reference), "
                    f"{medians['fast', 'total']:.1f} ms (fast)"
                )
    finally:
        EdgeConv.pool_first = True
    return rows, agreement


def compare(reference: list[list[FrameResult]], fast: list[list[FrameResult]]) -> dict:
    """The largest differences between two paths' results on the same frames."""
    pairs = [
        (a, b) for ra, rb in zip(reference, fast, strict=True) for a, b in zip(ra, rb, strict=True)
    ]
    marker = [
        np.nanmax(np.abs(a.markers_cam_m - b.markers_cam_m), initial=0.0)
        for a, b in pairs
        if np.array_equal(a.visible, b.visible)
    ]
    return {
        "frames": len(pairs),
        "visibility_flags_differing": int(sum((a.visible != b.visible).sum() for a, b in pairs)),
        "marker_max_diff_m": float(max(marker, default=0.0)),
        "shape_max_diff_m": float(max(np.abs(a.fitted_m - b.fitted_m).max() for a, b in pairs)),
        "frames_with_other_contacts": int(
            sum(
                a.contact_points_m.shape != b.contact_points_m.shape
                or not np.allclose(a.contact_points_m, b.contact_points_m, atol=1e-6)
                for a, b in pairs
            )
        ),
        "force_max_diff_n": float(max(np.abs(a.force_n - b.force_n).max() for a, b in pairs)),
    }


def format_table(rows: list[dict]) -> str:
    """The rows as a text table, both paths side by side."""
    head = f"{'resolution':>10s} {'stage':>10s} {'reference ms':>17s} {'fast ms':>15s} speed-up"
    lines = [head, f"{'':>10s} {'':>10s} {'median':>8s} {'p95':>8s} {'median':>7s} {'p95':>7s}"]
    lines.append("-" * len(head))
    index = {(r["resolution"], r["path"], r["stage"]): r for r in rows}
    for r in rows:
        if r["path"] != "fast":
            continue
        ref = index[r["resolution"], "reference", r["stage"]]
        lines.append(
            f"{r['resolution']:>10s} {r['stage']:>10s} {ref['ms_median']:8.2f} "
            f"{ref['ms_p95']:8.2f} {r['ms_median']:7.2f} {r['ms_p95']:7.2f} {r['speedup']:7.2f}x"
        )
    lines.append(
        "CPU ms per frame on one thread (torch, OpenCV, OpenMP); total: sum of the stages."
    )
    return "\n".join(lines)


def goals(rows: list[dict], agreement: dict) -> dict[str, bool]:
    """The pipeline goals (`goals.GOALS['pipeline.*']`): the fast path's total at 848x480,
    median and 95th percentile, and the paths agree (same visible markers and contact points,
    shapes and forces within the agreement bounds)."""
    total = {r["resolution"]: r for r in rows if r["path"] == "fast" and r["stage"] == "total"}.get(
        "848x480"
    )
    median, p95, shape, force = (
        GOALS[f"pipeline.{k}"]
        for k in ("median_848x480", "p95_848x480", "shape_agreement", "force_agreement")
    )
    return {
        f"848x480 total median {median.bound}": (
            total is not None and median.met(total["ms_median"])
        ),
        f"848x480 total p95 {p95.bound}": total is not None and p95.met(total["ms_p95"]),
        "fast path agrees with the reference": all(
            a["visibility_flags_differing"] == 0
            and a["frames_with_other_contacts"] == 0
            and shape.met(a["shape_max_diff_m"])
            and force.met(a["force_max_diff_n"])
            for a in agreement.values()
        ),
    }
