"""The haircare bench: comb strokes on seeded simulated heads, and what the map is worth.

Per head (the default config's head drawn with another seed, under 5 mm of hair), three rows,
each a run on the simulated rig through the whole perception chain, the strokes planned by
`plan_strokes` on a different surface:

- mapped: the haircare tree: `--probes` probes, then the strokes on the mapped estimate;
- prior: no probes: the strokes on the task prior at its nominal placement alone;
- hair: no probes: the strokes on the visible hair surface (the true hair's outer surface,
  what a planner from the hair's appearance would follow; the bench reads it from the truth).

The rows give the run's stroke figures and their truth (see README: haircare care motions):
contact and force as the robot measured them, and the true contact, force, fingertips' distance
to the bald scalp and covered area. `--strokes` bounds the strokes per run (the coverage grows
with it: the full session is the tree's default, 30).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from moecare_tasks.benches.goals import GOALS
from moecare_tasks.config import REPO_ROOT

VARIANTS = ("mapped", "prior", "hair")
FIGURES = (
    "n_strokes",
    "stroke_contact_fraction",
    "stroke_force_in_band_fraction",
    "stroke_max_force_n",
    "stroke_true_contact_fraction",
    "stroke_true_force_in_band_fraction",
    "stroke_true_max_force_n",
    "stroke_scalp_distance_mm",
    "stroke_scalp_within_3mm_fraction",
    "scalp_coverage_fraction",
    "scalp_coverage_true_fraction",
)
COMB_PARAMETERS = (
    "force_limit_n",
    "standoff_m",
    "travel_speed_mps",
    "stroke_force_n",
    "stroke_speed_mps",
    "lane_spacing_m",
    "max_strokes",
    "comb_updates_map",
)
"""The haircare tree's parameters the comb-only rows take over, so that every row combs alike."""
COMB_ONLY = """\
# The haircare bench's comb without a map: the strokes planned on the surface model as it is.
tree: comb_only
parameters:
{parameters}
subtrees:
  stroke_cycle: {stroke_cycle}
root:
  sequence:
    children:
      - skill: move_home
      - skill: set_fingers
        with: {{displacement_m: [0.0, 0.0, 0.0, 0.0]}}
      - skill: plan_strokes
        with: {{spacing_m: $lane_spacing_m, standoff_m: $standoff_m}}
      - succeed:
          child:
            repeat:
              times: $max_strokes
              child:
                sequence:
                  children:
                    - skill: lanes_left
                    - succeed:
                        child:
                          subtree: stroke_cycle
                          with:
                            force_limit_n: $force_limit_n
                            force_n: $stroke_force_n
                            speed_mps: $stroke_speed_mps
                            standoff_m: $standoff_m
                            travel_speed_mps: $travel_speed_mps
                            condition_surface: $comb_updates_map
      - skill: save_results
"""


@dataclass(frozen=True)
class HaircareBenchConfig:
    """What the bench runs.

    Attributes:
        heads: seeded heads, seeds `first_seed`, `first_seed + 1`, ...
        first_seed: the first head's seed.
        n_probes: probes of the mapped rows.
        max_strokes: strokes per run.
        variants: rows per head, from VARIANTS.
    """

    heads: int = 2
    first_seed: int = 101
    n_probes: int = 6
    max_strokes: int = 2
    variants: tuple[str, ...] = VARIANTS

    def __post_init__(self) -> None:
        if self.heads < 1 or self.n_probes < 1 or self.max_strokes < 1:
            raise ValueError("--heads, --probes and --strokes must be at least 1")
        unknown = set(self.variants) - set(VARIANTS)
        if unknown:
            raise ValueError(f"unknown variants {sorted(unknown)}; valid: {', '.join(VARIANTS)}")


class HairSurfaceView:
    """A perception service whose surface estimate, for planning, is the visible hair: the
    true bald surface pushed out by the hair's thickness (evaluation code only). Everything
    else is the wrapped service's."""

    def __init__(self, service: Any, ground_truth: Any, thickness_m: float):
        self._service = service
        bald = ground_truth.surface_base()
        normals = np.asarray(bald.vertex_normals)
        self._hair = trimesh.Trimesh(
            np.asarray(bald.vertices) + thickness_m * normals, bald.faces, process=False
        )
        from moecare_tasks.evaluation import regions

        _, task = regions(ground_truth)
        vertices = np.asarray(self._hair.vertices)
        inside = task(np.asarray(bald.vertices))
        self._region = (vertices[inside], normals[inside])
        self._scene: Any = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._service, name)

    def task_surface(self) -> tuple[np.ndarray, np.ndarray]:
        return self._region[0].copy(), self._region[1].copy()

    def project_to_surface(self, points_base_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # open3d's closest points: trimesh's need rtree, which is not a dependency.
        from perception.open3d_pool import o3d

        if self._scene is None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(
                o3d.core.Tensor(np.asarray(self._hair.vertices, np.float32)),
                o3d.core.Tensor(np.asarray(self._hair.faces, np.uint32)),
            )
        points = np.asarray(points_base_m, np.float32).reshape(-1, 3)
        closest = self._scene.compute_closest_points(o3d.core.Tensor(points), nthreads=1)
        faces = closest["primitive_ids"].numpy().astype(np.int64)
        normals = np.asarray(self._hair.face_normals)[faces]
        return closest["points"].numpy().astype(np.float64), normals


def haircare_parameters() -> str:
    """The comb's parameters as the haircare tree sets them, as YAML lines."""
    from moecare_tasks.tree_loader import load_tree

    defaults = load_tree(REPO_ROOT / "trees" / "haircare.yaml").parameters
    return "\n".join(f"  {name}: {defaults[name]!r}" for name in COMB_PARAMETERS)


def run_haircare_bench(
    config: HaircareBenchConfig, out: Path, progress: Callable[[str], None] | None = None
) -> list[dict[str, Any]]:
    """Run every row (head x variant) into `out`; the rows, in order."""
    from moecare_tasks.runner import Session

    out.mkdir(parents=True, exist_ok=True)
    comb_only = out / "comb_only.yaml"
    stroke_cycle = REPO_ROOT / "trees" / "subtrees" / "stroke_cycle.yaml"
    comb_only.write_text(
        COMB_ONLY.format(stroke_cycle=stroke_cycle, parameters=haircare_parameters()),
        encoding="utf-8",
    )
    rows = []
    for seed in range(config.first_seed, config.first_seed + config.heads):
        for variant in config.variants:
            tree = "haircare" if variant == "mapped" else str(comb_only)
            assignments = [
                f"subject.seed={seed}",
                f"max_strokes={config.max_strokes}",
                "run.progress=false",
            ]
            if variant == "mapped":
                assignments.append(f"n_probes={config.n_probes}")
            started = time.monotonic()
            session = Session(
                tree, None, assignments, out / f"head{seed}-{variant}", None, (), True
            )
            if variant == "hair":
                thickness = session.config.subject.hair_thickness_m
                perception = session.context.perception
                session.context.perception = HairSurfaceView(
                    perception, session.rig.ground_truth, thickness
                )
            outcome = session.run()
            metrics = outcome.metrics
            row = {"head_seed": seed, "variant": variant, "status": outcome.status}
            row.update({key: metrics.get(key) for key in FIGURES})
            row["n_probes"] = metrics.get("n_probes", 0)
            # Lanes neither combed nor dropped (a lane refused part-way may be combed again, or
            # its rest dropped, under the same index: count lanes, not strokes).
            done = {stroke["index"] for stroke in metrics.get("strokes") or []}
            done |= {lane["index"] for lane in metrics.get("strokes_dropped") or []}
            row["strokes_left"] = (metrics.get("strokes_planned") or 0) - len(done)
            row["rig_time_s"] = metrics.get("sim_time_s")
            row["wall_s"] = round(time.monotonic() - started, 1)
            rows.append(row)
            if progress:
                progress(f"head {seed} {variant}: {outcome.status}, {row['wall_s']} s wall")
    return rows


def goals(rows: list[dict[str, Any]]) -> dict[str, bool]:
    """The haircare goals (`goals.GOALS['haircare.*']`) for the strokes on the map, every head
    (the coverage and the session's length only where the run combed every lane it kept);
    none without mapped rows (the goals are the map's)."""
    mapped = [r for r in rows if r["variant"] == "mapped"]
    if not mapped:
        return {}
    whole = [r for r in mapped if r.get("strokes_left") == 0]
    checks = (
        ("contact", "stroke_true_contact_fraction", mapped),
        ("force_in_band", "stroke_true_force_in_band_fraction", mapped),
        ("max_force", "stroke_true_max_force_n", mapped),
        ("scalp_within_3mm", "stroke_scalp_within_3mm_fraction", mapped),
        ("coverage", "scalp_coverage_true_fraction", whole),
        ("session", "rig_time_s", whole),
    )
    out = {}
    for name, key, judged in checks:
        goal = GOALS[f"haircare.{name}"]
        out[f"{goal.what}: {goal.bound}"] = bool(judged) and all(
            r.get(key) is not None and goal.met(r[key]) for r in judged
        )
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a plain-text table (fractions in %, forces in N, distances in mm)."""
    columns = [
        ("head", "head_seed", "{}"),
        ("surface", "variant", "{}"),
        ("strokes", "n_strokes", "{}"),
        ("contact %", "stroke_contact_fraction", "{:.0%}"),
        ("in band %", "stroke_force_in_band_fraction", "{:.0%}"),
        ("max N", "stroke_max_force_n", "{:.2f}"),
        ("true contact %", "stroke_true_contact_fraction", "{:.0%}"),
        ("true in band %", "stroke_true_force_in_band_fraction", "{:.0%}"),
        ("true max N", "stroke_true_max_force_n", "{:.2f}"),
        ("scalp mm", "stroke_scalp_distance_mm", "{:.1f}"),
        ("<=3 mm %", "stroke_scalp_within_3mm_fraction", "{:.0%}"),
        ("covered %", "scalp_coverage_true_fraction", "{:.0%}"),
        ("rig s", "rig_time_s", "{:.0f}"),
    ]
    lines = ["  ".join(title for title, _, _ in columns)]
    for row in rows:
        cells = []
        for title, key, fmt in columns:
            value = row.get(key)
            cell = "-" if value is None else fmt.format(value)
            cells.append(cell.rjust(len(title)))
        lines.append("  ".join(cells))
    return "\n".join(lines)
