"""Builds a run's rerun recording from its finished run folder (`moecare view RUN_DIR`).

Reads what the folder holds: `log.jsonl` (statuses, readings, probes, safety events),
`metrics.json` (probe targets), `probe_contacts.npz`, `surface.ply`, `tree.yaml` (the force
limit) and, when present, `trajectory.npz` (per control step: `t_s`, `phase` (its changes go
to `tree/events`), `T_base_tcp` (T, 4, 4),
`fingertips_base_m` (T, 2, 3), `force_wrist_n` and `force_deformation_n` (T, 3), and the
truth's `fingertips_true_base_m`, `force_true_n`). Entities whose data the folder lacks are
left out; the camera, markers, finger meshes and per-update surface estimates exist only in a
recording made while running.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from moecare_tasks.errors import InputError
from moecare_tasks.report import force_limit_of, read_log
from moecare_tasks.viz import scene as entities
from moecare_tasks.viz.scene import RerunScene, status_line

EVENT_TEXTS = {
    "rig_safety_stop": ("rig safety stop: {message}", "ERROR"),
    "guard_tripped": ("force guard tripped: {reason}", "WARN"),
    "safe_retract": ("safe retract: {outcome}", "WARN"),
    "skill_error": ("{skill}: {error}", "ERROR"),
}
"""Log events shown in `tree/events` besides the probes: text template and level."""


def _norms(vectors: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(vectors, float).reshape(len(vectors), -1), axis=1)


def _force_limit(folder: Path) -> float | None:
    from moecare_tasks.tree_language import load_tree

    if not (folder / "tree.yaml").is_file():
        return None
    try:
        return force_limit_of(load_tree(folder / "tree.yaml"))
    except InputError:
        return None


def _trajectory(scene: RerunScene, path: Path) -> bool:
    """Log trajectory.npz's arrays that are there; True if it gave the TCP poses."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    t_s = arrays.get("t_s")
    if t_s is None or len(t_s) == 0:
        return False
    if "fingertips_base_m" in arrays:
        scene.fingertips_series(entities.FINGERTIPS, t_s, arrays["fingertips_base_m"])
    if "fingertips_true_base_m" in arrays:
        scene.fingertips_series(entities.TRUTH_FINGERTIPS, t_s, arrays["fingertips_true_base_m"])
    for name, entity in (
        ("force_wrist_n", entities.FORCE_WRIST),
        ("force_deformation_n", entities.FORCE_DEFORMATION),
        ("force_true_n", entities.FORCE_TRUE),
    ):
        if name in arrays:
            values = _norms(arrays[name])
            keep = np.isfinite(values)
            scene.scalar_series(entity, t_s[keep], values[keep])
    if "phase" in arrays:
        phase = arrays["phase"]
        changes = np.flatnonzero(np.r_[True, phase[1:] != phase[:-1]])
        for i in changes:
            scene.text(entities.EVENTS, float(t_s[i]), f"phase: {phase[i]}")
    if "T_base_tcp" in arrays:
        scene.tcp_series(t_s, arrays["T_base_tcp"])
        return True
    return False


def record_folder(folder: str | Path, out: str | Path) -> Path:
    """Write the recording of the run in `folder` to `out` (.rrd); returns `out`.

    Raises:
        InputError: `folder` is not a run folder (no metrics.json or log.jsonl).
    """
    folder, out = Path(folder), Path(out)
    missing = [name for name in ("metrics.json", "log.jsonl") if not (folder / name).is_file()]
    if missing:
        raise InputError(
            f"{folder} is not a run folder: no {' or '.join(missing)}",
            hint="give the folder that `moecare run` wrote (it prints its path)",
        )
    metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    events = read_log(folder / "log.jsonl")
    scene = RerunScene(out, folder.name)
    scene.tcp_axes()
    has_poses = (folder / "trajectory.npz").is_file() and _trajectory(
        scene, folder / "trajectory.npz"
    )
    readings = [e for e in events if e.get("event") == "reading"]
    if readings:
        t_s = np.array([e["t_s"] for e in readings], float)
        if not has_poses:
            scene.tcp_series(t_s, np.array([e["tcp_m"] for e in readings], float))
        if not (folder / "trajectory.npz").is_file():
            forces = _norms(np.array([e["force_n"] for e in readings], float))
            scene.scalar_series(entities.FORCE_WRIST, t_s, forces)

    contacts = _probe_contacts(folder)
    targets = [p["target_m"] for p in metrics.get("probes", [])]
    end_s = float(metrics.get("sim_time_s", events[-1]["t_s"] if events else 0.0))
    n_begun = 0
    for event in events:
        kind, t = event.get("event"), float(event.get("t_s", 0.0))
        if kind == "status":
            text, level = status_line(event["node"], event["status"], event.get("feedback", ""))
            scene.text(entities.STATUS, t, text, level)
        elif kind == "probe_begin":
            n_begun += 1
            scene.targets(t, targets[:n_begun] if len(targets) >= n_begun else [event["target_m"]])
            scene.text(entities.EVENTS, t, f"probe {event['index']} begins")
        elif kind == "probe_end":
            ok = event.get("ok")
            outcome = "ok" if ok else f"failed: {event.get('reason', '')}"
            level = "INFO" if ok else "WARN"
            scene.text(entities.EVENTS, t, f"probe {event['index']} {outcome}", level)
            scene.tcp_path(t)
            if ok and contacts is not None:
                points, index = contacts
                shown = index <= event["index"]
                if shown.any():
                    scene.contacts(t, points[shown], index[shown])
        elif kind == "run_end":
            end_s = t
            scene.text(entities.EVENTS, t, f"run ended: {event.get('status', '')}")
        elif kind in EVENT_TEXTS:
            template, level = EVENT_TEXTS[kind]
            scene.text(entities.EVENTS, t, template.format_map(_Missing(event)), level)
    scene.tcp_path(end_s)
    if (folder / "surface.ply").is_file():
        import trimesh

        mesh = trimesh.load(folder / "surface.ply", process=False)
        scene.surface(entities.RECONSTRUCTION, end_s, mesh.vertices, mesh.faces)
    limit = _force_limit(folder)
    if limit is not None:
        scene.scalar(entities.FORCE_LIMIT, 0.0, limit)
        scene.scalar(entities.FORCE_LIMIT, end_s, limit)
    scene.close()
    return out


def _probe_contacts(folder: Path) -> tuple[np.ndarray, np.ndarray] | None:
    path = folder / "probe_contacts.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        return np.asarray(data["points_m"]).reshape(-1, 3), np.asarray(data["probe_index"], int)


class _Missing(dict):
    """A mapping for str.format_map that shows a missing field as '?'."""

    def __missing__(self, key: str) -> str:
        return "?"
