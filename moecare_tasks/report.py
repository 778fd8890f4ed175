"""The report sheet of a run (`report.png`): what a run found, on one page.

Panels: the reconstruction coloured by its error against the ground truth (simulated rig only)
and by its uncertainty (the surface model's standard deviation of the signed distance, any
rig), each seen from above and from the side, with the probe targets and the contacts; the
force over rig time with the tree's limit; the metrics table.

`ReportSheet` is the runner's observer that writes it when a run ends; `load_report_data`
reads what it needs from a run folder, and `draw_report` draws it (matplotlib, Agg).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from moecare_tasks.runner import Session

COLOUR_RANGE_MM = 10.0
"""Error and standard deviation are coloured from 0 to this, mm."""
MAX_POINTS = 6000
"""At most this many surface vertices are drawn per view."""


@dataclass
class ReportData:
    """What the sheet shows (base frame, SI units).

    Attributes:
        vertices_m, faces: the reconstruction ((V, 3), (F, 3)), or None if there is none.
        std_m: (V,) standard deviation of the signed distance at each vertex, or None.
        error_m: (V,) distance of each vertex to the true surface (simulated rig; NaN where
            not scored, drawn grey), or None.
        contacts_m: (N, 3) contact points conditioned on.
        targets_m: (P, 3) probe targets; `target_ok` (P,) whether each probe succeeded.
        force_t_s, force_n: the force the guard saw over rig time (the larger of the wrist
            sensor's and the fingers' deformation's), s and N.
        force_limit_n: the tree's force limit, or None.
        metrics: metrics.json.
    """

    vertices_m: np.ndarray | None
    faces: np.ndarray | None
    contacts_m: np.ndarray
    targets_m: np.ndarray
    target_ok: np.ndarray
    force_t_s: np.ndarray
    force_n: np.ndarray
    metrics: dict[str, Any]
    force_limit_n: float | None = None
    std_m: np.ndarray | None = None
    error_m: np.ndarray | None = None


def force_limit_of(spec: Any) -> float | None:
    """The smallest `force_limit_n` of the tree's force guards (`check_force`), N."""
    from moecare_tasks.tree_language import iter_skills

    limits = [
        float(node.params["force_limit_n"])
        for node in iter_skills(spec)
        if node.skill == "check_force" and "force_limit_n" in node.params
    ]
    return min(limits) if limits else None


def read_log(path: Path) -> list[dict[str, Any]]:
    """The events of a run's log.jsonl (a torn last line is skipped)."""
    events = []
    if not path.is_file():
        return events
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            try:
                events.append(json.loads(line))
            except ValueError:
                continue
    return events


def load_report_data(folder: Path, events: list[dict[str, Any]] | None = None) -> ReportData:
    """What the sheet needs from a run folder (std and error are left to the caller)."""
    import trimesh

    folder = Path(folder)
    metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    vertices = faces = None
    if (folder / "surface.ply").is_file():
        mesh = trimesh.load(folder / "surface.ply", process=False)
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    contacts = np.zeros((0, 3))
    if (folder / "probe_contacts.npz").is_file():
        with np.load(folder / "probe_contacts.npz") as data:
            contacts = np.asarray(data["points_m"]).reshape(-1, 3)
    probes = metrics.get("probes", [])
    targets = np.array([p["target_m"] for p in probes], float).reshape(-1, 3)
    ok = np.array([bool(p.get("ok")) for p in probes], bool)
    events = read_log(folder / "log.jsonl") if events is None else events
    forces = np.array(
        [(e["t_s"], e["force_n"]) for e in events if e.get("event") == "force"], float
    ).reshape(-1, 2)
    limit = None
    if (folder / "tree.yaml").is_file():
        from moecare_tasks.errors import InputError
        from moecare_tasks.tree_language import load_tree

        try:
            limit = force_limit_of(load_tree(folder / "tree.yaml"))
        except InputError:
            limit = None
    return ReportData(
        vertices, faces, contacts, targets, ok, forces[:, 0], forces[:, 1], metrics, limit
    )


def surface_std_m(perception: Any, vertices_m: np.ndarray) -> np.ndarray:
    """Standard deviation of the signed distance at base points, m, through the perception
    service's `surface_clearance` (signed distance less n_std standard deviations)."""
    points = np.asarray(vertices_m, float).reshape(-1, 3)
    mean = perception.surface_clearance(points, 0.0)
    return np.maximum(mean - perception.surface_clearance(points, 1.0), 0.0)


def error_to_truth_m(ground_truth: Any, vertices_m: np.ndarray) -> np.ndarray:
    """Distance of base points to the true (bald) surface, m (simulated rig only); NaN
    outside the region the accuracy figures cover (below the neck)."""
    from moecare_tasks.evaluation import regions
    from perception.metrics import distances_to

    points = np.asarray(vertices_m, float).reshape(-1, 3)
    truth = ground_truth.surface_base()
    error = distances_to(points, (np.asarray(truth.vertices), np.asarray(truth.faces)))
    whole, _ = regions(ground_truth)
    return np.where(whole(points), error, np.nan)


def _broken_at_gaps(t_s: np.ndarray, values: np.ndarray, gap_s: float = 0.5):
    """The series with NaN inserted where samples are more than `gap_s` apart (the guard
    runs only while approaching and pressing), so the plot does not bridge the gaps."""
    breaks = np.flatnonzero(np.diff(t_s) > gap_s) + 1
    return np.insert(t_s, breaks, np.nan), np.insert(values.astype(float), breaks, np.nan)


def _metric_rows(metrics: dict[str, Any]) -> list[tuple[str, str]]:
    rows = []
    for key, value in metrics.items():
        if isinstance(value, bool | str):
            rows.append((key, str(value)))
        elif isinstance(value, int | float):
            rows.append((key, f"{value:.4g}"))
    return rows


def _surface_panel(figure, spec, data: ReportData, values_m, title, elevation, azimuth) -> None:
    import matplotlib.pyplot as plt

    axes = figure.add_subplot(spec, projection="3d")
    shown = [data.contacts_m, data.targets_m]
    if data.vertices_m is not None and values_m is not None and len(data.vertices_m):
        step = max(1, len(data.vertices_m) // MAX_POINTS)
        points, values = data.vertices_m[::step], values_m[::step]
        known = np.isfinite(values)
        axes.scatter(*points[~known].T, c="lightgrey", s=2, linewidths=0)
        axes.scatter(
            *points[known].T,
            c=np.clip(1e3 * values[known], 0.0, COLOUR_RANGE_MM),
            cmap="viridis",
            vmin=0.0,
            vmax=COLOUR_RANGE_MM,
            s=2,
            linewidths=0,
        )
        shown.append(points)
    if len(data.contacts_m):
        axes.scatter(*data.contacts_m.T, c="k", s=6, label="contacts")
    if len(data.targets_m):
        ok = data.target_ok
        axes.scatter(*data.targets_m[ok].T, c="tab:red", marker="x", s=20, label="probes")
        if (~ok).any():
            axes.scatter(
                *data.targets_m[~ok].T, c="tab:orange", marker="x", s=20, label="failed probes"
            )
    everything = np.vstack([np.asarray(s).reshape(-1, 3) for s in shown])
    if len(everything):
        axes.set_box_aspect(np.maximum(np.ptp(everything, axis=0), 1e-3))
    axes.view_init(elevation, azimuth)
    axes.set_title(title, fontsize=9)
    axes.set_axis_off()
    if values_m is not None:
        mappable = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, COLOUR_RANGE_MM))
        figure.colorbar(mappable, ax=axes, shrink=0.6, label="mm")


def draw_report(data: ReportData, path: Path) -> None:
    """Draw the sheet (see the module docstring) to a PNG at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    colourings = []
    if data.error_m is not None:
        colourings.append((data.error_m, "error to the true surface"))
    colourings.append((data.std_m, "uncertainty (std of the signed distance)"))
    rows = len(colourings)
    figure = plt.figure(figsize=(15, 4.2 * rows + 3.2))
    grid = GridSpec(rows + 1, 3, figure=figure, width_ratios=(1, 1, 0.9))
    for row, (values, what) in enumerate(colourings):
        if data.vertices_m is None:
            what = "probes and contacts (no reconstruction)"
        views = ((90, -90, "above"), (10, -60, "side"))
        for column, (elevation, azimuth, side) in enumerate(views):
            _surface_panel(
                figure, grid[row, column], data, values, f"{what}, from {side}", elevation, azimuth
            )
    axes = figure.add_subplot(grid[rows, 0:2])
    if len(data.force_t_s):
        axes.plot(*_broken_at_gaps(data.force_t_s, data.force_n), lw=0.8, label="force (guard)")
    if data.force_limit_n is not None:
        axes.axhline(data.force_limit_n, color="tab:red", ls="--", lw=1, label="limit")
    axes.set_xlabel("rig time (s)")
    axes.set_ylabel("force (N)")
    axes.set_title("force over time", fontsize=9)
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc="upper right", fontsize=8)
    axes.grid(alpha=0.3)
    table_axes = figure.add_subplot(grid[:, 2])
    table_axes.set_axis_off()
    cells = _metric_rows(data.metrics)
    if cells:
        table = table_axes.table(
            cellText=cells,
            colLabels=("metric", "value"),
            colWidths=(0.75, 0.25),
            loc="upper center",
        )
        table.auto_set_font_size(False)
        table.set_fontsize(7)
        table.scale(1.0, 1.1)
    metrics = data.metrics
    figure.suptitle(
        f"{metrics.get('tree', '?')}: {metrics.get('status', '?')}, "
        f"{metrics.get('n_probes', 0)} probes ({metrics.get('n_probes_failed', 0)} failed)"
    )
    figure.savefig(path, dpi=80)
    plt.close(figure)


class ReportSheet:
    """Runner observer: writes `report.png` into the run folder when the run ends."""

    def started(self, session: Session) -> None:
        return None

    def ticked(self, session: Session) -> None:
        return None

    def finished(self, session: Session) -> None:
        folder = session.folder.path
        try:
            data = load_report_data(folder)
            data.force_limit_n = force_limit_of(session.spec)
            if data.vertices_m is not None and len(data.vertices_m):
                data.std_m = surface_std_m(session.context.perception, data.vertices_m)
                ground_truth = getattr(session.rig, "ground_truth", None)
                if ground_truth is not None:
                    data.error_m = error_to_truth_m(ground_truth, data.vertices_m)
            draw_report(data, folder / "report.png")
        except (ValueError, RuntimeError, OSError) as exc:
            print(f"report.png not written: {exc}", file=sys.stderr)
