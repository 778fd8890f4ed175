"""`moecare bench dressing`: does the map under the gown make the sleeve's path?

For each seeded arm under a gown (the dressing config's subject with another seed) three
surface models plan the sleeve's path (perception.sleeve_path, as `plan_sleeve_path` does),
and the simulated sleeve (sim/sleeve.py) is pulled along each, open loop (no back-offs):

- `mapped`: the task prior registered to `n_probes` probes chosen by the surface model's own
  probe selection (the config's: the arm's ridge at stations along its registered axis,
  perception/arm_probes.py). The probes are geometric, to keep the bench to
  minutes: each probe presses from `standoff_m` out along the target's normal, at most
  `press_depth_m` past the target; where it meets the arm's outer surface, its contacts are the
  true skin within `patch_m` of that place, moved out by the compressed gown and given
  `contact_noise_m` of noise; a press that meets nothing is an empty press (free space);
  the whole perception chain on the simulated rig is what `moecare run dressing` measures;
- `prior`: the arm prior alone at the subject's nominal pose (no probes);
- `visible`: the prior registered to the gown's visible surface (its upward-facing part, as
  a depth camera above sees it, with `contact_noise_m` of noise), what a planner that sees
  the garment, not the body, has.

The arms: seeded parametric arms and sculpted arm meshes the project does not ship
(benches/arm_meshes), worn under the gown as a user's mesh is (rows `mesh-SEED`).

Rows: {arm, method, dressed_fraction, max_tension_n, catches, misses, max_force_n,
clearance_min_mm}; `misses` counts the hand passing beside the opening; `clearance_min_mm` is
the held edge's (the fingertips') least distance to the skin while the arm is in the opening.
"""

from __future__ import annotations

import functools
import itertools
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from moecare_tasks.benches.arm_meshes import write_sculpted_arm
from moecare_tasks.config import REPO_ROOT, AppConfig, load_config
from moecare_tasks.perception_setup import make_surface_service
from moecare_tasks.sim.sleeve import ArmAxis, Sleeve
from moecare_tasks.sim.subject_types import Subject
from moecare_tasks.sim.subjects import build_subject
from perception import poses
from perception.sleeve_path import plan_sleeve_path
from perception.surface_service import SurfaceService

METHODS = ("mapped", "prior", "visible")
DRESSED_FRACTION_GOAL = 0.95
"""Issue 17's goal: the opening passes this share of the arm, wrist to shoulder."""
FORCE_GOAL_N = 3.0
"""Issue 17's goal: the sleeve's force on the arm stays at or below this, N."""
DRESSING_CONFIG = REPO_ROOT / "configs" / "sim_dressing.yaml"


@dataclass(frozen=True)
class DressingBenchConfig:
    """Settings of the dressing bench.

    Attributes:
        seeds: the parametric arms (subject seeds).
        mesh_arms: the sculpted arm meshes (benches/arm_meshes), each (seed, elbow flexion
            rad), worn under the gown as a user's mesh is.
        n_probes: probes of the mapped arm (the issue's budget, as trees/dressing.yaml).
        clearance_m: the held edge's planned clearance, m.
        clearance_std: standard deviations of the estimate the path allows for.
        past_shoulder_m: the path ends this far past the estimated shoulder, m.
        beyond_hand_m: and starts this far beyond the estimated wrist, m (trees/subtrees/
            dress.yaml's).
        standoff_m: a probe starts this far out along the target's normal, m.
        press_depth_m: and presses on at most this far past the target, m.
        patch_m: a probe's contacts lie within this of where it touched the skin, m.
        contact_noise_m: noise of contacts and of the visible surface's points, m.
        visible_points: points of the gown's visible surface given to its model.
        step_m: the sleeve is stepped every this much of the path, m.
        speed_mps: the speed it is pulled at (for its friction), m/s.
    """

    seeds: tuple[int, ...] = (101, 102, 103)
    mesh_arms: tuple[tuple[int, float], ...] = ((201, 0.87), (202, 0.3))
    n_probes: int = 10
    clearance_m: float = 0.015
    clearance_std: float = 1.0
    past_shoulder_m: float = 0.03
    beyond_hand_m: float = 0.12
    standoff_m: float = 0.03
    press_depth_m: float = 0.04
    patch_m: float = 0.01
    contact_noise_m: float = 0.001
    visible_points: int = 400
    step_m: float = 0.005
    speed_mps: float = 0.03

    def __post_init__(self) -> None:
        if not (self.seeds or self.mesh_arms) or self.n_probes < 3:
            raise ValueError("the dressing bench needs arms and n_probes >= 3")


def _app_config(seed: int, mesh: Path | None = None) -> AppConfig:
    """The dressing config with the seeded arm, or the arm mesh `mesh` under the gown."""
    overrides = {"subject.seed": str(seed)}
    if mesh is not None:
        overrides.update({"subject.kind": "mesh", "subject.mesh": str(mesh)})
        overrides["subject.cover"] = "gown"
    return load_config(DRESSING_CONFIG, overrides)


def _press(subject: Subject, start_base_m: np.ndarray, direction: np.ndarray, reach_m: float):
    """Where a press from `start_base_m` along `direction` (unit, base frame) meets the arm's
    outer surface (skin plus the compressed gown) within `reach_m`, by sphere tracing; None
    if it touches nothing."""
    T_subject_base = poses.invert(subject.T_base_subject)
    start = poses.apply(T_subject_base, start_base_m[None])[0]
    step = T_subject_base[:3, :3] @ direction
    travelled = 0.0
    while float(subject.sdf((start + travelled * step)[None])[0][0]) < subject.layer_thickness_m:
        travelled -= 1e-3  # started inside: the fingers met the arm on their way out to it
    while travelled <= reach_m:
        gap = float(subject.sdf((start + travelled * step)[None])[0][0])
        gap -= subject.layer_thickness_m
        if gap < 2e-4:
            return start_base_m + travelled * direction
        travelled += max(gap, 1e-3)
    return None


def map_by_probes(
    service: SurfaceService, subject: Subject, config: DressingBenchConfig, seed: int
) -> None:
    """Condition `service` on geometric probes of the true arm (see the module docstring)."""
    rng = np.random.default_rng([seed, 17])
    skin = subject.ground_truth.surface_base()
    vertices, normals = np.asarray(skin.vertices), np.asarray(skin.vertex_normals)
    tree = cKDTree(vertices)
    here = np.array([0.45, 0.0, 0.4])
    for _ in range(config.n_probes):
        target = service.select_probe(here, lambda point, normal: True)
        if target is None:
            break
        start = target.point_base_m + config.standoff_m * target.normal_base
        reach = config.standoff_m + config.press_depth_m
        hit = _press(subject, start, -target.normal_base, reach)
        if hit is None:
            service.update_free_space(start, start - reach * target.normal_base)
        else:
            patch = tree.query_ball_point(hit, config.patch_m)
            if not patch:
                patch = [tree.query(hit)[1]]
            points = vertices[patch] + subject.layer_thickness_m * normals[patch]
            points = points + rng.normal(0.0, config.contact_noise_m, points.shape)
            service.update_surface(points, -target.normal_base)
        here = target.point_base_m


def map_visible_gown(
    service: SurfaceService, subject: Subject, config: DressingBenchConfig, seed: int
) -> None:
    """Condition `service` on the gown's upward-facing surface, in a few batches (the prior is
    registered from the third update on)."""
    gown = subject.visuals[-1].transformed(subject.T_base_subject)
    mesh = trimesh.Trimesh(gown.vertices_m, gown.faces, process=False)
    up = mesh.face_normals[:, 2] > 0.3
    rng = np.random.default_rng([seed, 18])
    centres = mesh.triangles_center[up]
    pick = rng.choice(len(centres), min(config.visible_points, len(centres)), replace=False)
    points = centres[pick] + rng.normal(0.0, config.contact_noise_m, (len(pick), 3))
    for batch in np.array_split(points, 4):
        service.update_surface(batch, np.array([0.0, 0.0, -1.0]))


def pull_along(subject: Subject, app: AppConfig, held_points: np.ndarray, config) -> dict:
    """Pull the simulated sleeve along the held points (base frame), open loop; its figures."""
    sleeve = Sleeve(
        app.sim.sleeve,
        subject.sdf,
        subject.layer_thickness_m,
        ArmAxis(subject.axis_m),
        subject.T_base_subject,
    )
    T_subject_base = poses.invert(subject.T_base_subject)
    dense = [held_points[0]]
    for a, b in itertools.pairwise(held_points):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / config.step_m)))
        dense.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    dt = config.step_m / config.speed_mps
    clearance = np.inf
    for point in dense:
        sleeve.step(True, point, dt)
        if sleeve.state.on_arm:
            local = poses.apply(T_subject_base, point[None])
            clearance = min(clearance, float(subject.sdf(local)[0][0]))
    return {
        "dressed_fraction": sleeve.dressed_fraction,
        "max_tension_n": sleeve.max_tension_n,
        "catches": sleeve.n_catches,
        "misses": sleeve.n_misses,
        "max_force_n": sleeve.max_force_n,
        "clearance_min_mm": 1e3 * clearance if np.isfinite(clearance) else None,
    }


def bench_arm(seed: int, config: DressingBenchConfig, mesh: Path | None = None) -> list[dict]:
    """The three methods' rows on one arm: the seeded parametric arm, or the arm mesh `mesh`
    (its gown's folds seeded)."""
    app = _app_config(seed, mesh)
    subject = build_subject(app.subject)
    rows = []
    for method in METHODS:
        service = make_surface_service(app)
        if method == "mapped":
            map_by_probes(service, subject, config, seed)
        elif method == "visible":
            map_visible_gown(service, subject, config, seed)
        axis, radii = service.arm_axis()
        distance = functools.partial(service.surface_clearance, n_std=config.clearance_std)
        path = plan_sleeve_path(
            axis,
            radii,
            distance,
            config.clearance_m,
            beyond_hand_m=config.beyond_hand_m,
            past_shoulder_m=config.past_shoulder_m,
        )
        figures = pull_along(subject, app, path.held_points(), config)
        elbow = getattr(service.canonical_prior, "elbow_rad", float("nan"))
        rows.append(
            {
                "arm": seed if mesh is None else f"mesh-{seed}",
                "method": method,
                **figures,
                "elbow_true_rad": subject.ground_truth.params["elbow_flexion_rad"],
                "elbow_estimate_rad": elbow,
            }
        )
    return rows


def run_dressing_bench(config: DressingBenchConfig, show=None) -> list[dict]:
    """Every arm's rows; `show(line)` is told of each."""
    arms = [(seed, None) for seed in config.seeds]
    with tempfile.TemporaryDirectory() as folder:
        for seed, elbow_rad in config.mesh_arms:
            arms.append((seed, write_sculpted_arm(Path(folder), seed, elbow_rad)[0]))
        rows = []
        for seed, mesh in arms:
            for row in bench_arm(seed, config, mesh):
                rows.append(row)
                if show:
                    show(format_row(row))
    return rows


def format_row(row: dict) -> str:
    clearance = row["clearance_min_mm"]
    return (
        f"arm {row['arm']!s:>8}  {row['method']:<8} dressed {row['dressed_fraction']:5.2f}  "
        f"tension {row['max_tension_n']:4.2f} N  force {row['max_force_n']:5.2f} N  "
        f"catches {row['catches']}  misses {row['misses']}  clearance "
        + ("  -  " if clearance is None else f"{clearance:5.1f} mm")
    )


def format_table(rows: list[dict]) -> str:
    lines = [format_row(row) for row in rows]
    for method in METHODS:
        mine = [r for r in rows if r["method"] == method]
        if mine:
            lines.append(
                f"{method:<8} mean dressed {np.mean([r['dressed_fraction'] for r in mine]):.2f}, "
                f"largest tension {max(r['max_tension_n'] for r in mine):.2f} N, "
                f"catches {sum(r['catches'] for r in mine)} on {len(mine)} arm(s)"
            )
    return "\n".join(lines)


def goals(rows: list[dict]) -> dict[str, bool]:
    """Issue 17's goals for the path on the mapped arm, every arm."""
    mapped = [r for r in rows if r["method"] == "mapped"]
    return {
        f"mapped: dressed_fraction >= {DRESSED_FRACTION_GOAL}": all(
            r["dressed_fraction"] >= DRESSED_FRACTION_GOAL for r in mapped
        ),
        "mapped: no catch": all(r["catches"] == 0 for r in mapped),
        f"mapped: sleeve force <= {FORCE_GOAL_N} N": all(
            r["max_force_n"] <= FORCE_GOAL_N for r in mapped
        ),
    }
