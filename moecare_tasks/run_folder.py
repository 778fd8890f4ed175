"""The run folder: metrics, contacts, surface, log, and the tree as run.

Every file is written atomically (temporary file, then rename), and the folder is flushed at
the end of every probe, so a run that fails or is interrupted keeps all it measured.

Layout:
    metrics.json    summary figures (tree, status, n_probes, n_probes_failed, max_force_n,
                    wall_time_s, sim_time_s, real_time_factor (rig time over wall time),
                    cpu_time_s and cpu_real_time_factor (the same over the run's CPU time,
                    its processes together: the factor one dedicated core would give,
                    steady on a loaded machine), wall_split_s (where the wall time went:
                    tree_ticks, rig_steps (the rig's own work in its control steps: on a
                    simulated rig the finger solves, or the wait for them beyond the
                    background work), background_work (skills' work run beside a step), other)
                    and wall_split_by_phase_s (the same per phase of the trajectory, less other)
                    with real_time_factor_by_phase (each phase's rig time over its wall time),
                    per-probe records, accuracy figures when known)
    log.jsonl       one JSON object a line: tick events (status changes) and readings
    contacts.ply    all contact points so far (base frame, m)
    probe_contacts.npz  the same per probe, as conditioned on, for replaying a run into
                    other surface models: `points_m` (N, 3) base frame, `probe_index` (N,)
                    1-based, and per successful probe `probes` (P,) and `approach` (P, 3),
                    the unit direction the fingers moved in
    surface.ply     the reconstructed surface (base frame, m), once reconstructed
    surface_error.png   on a simulated rig: the true surface coloured by the reconstruction error
    report.png      the report sheet (moecare_tasks.report), written when the run ends
    tree.yaml       the tree as run (subtrees inlined, parameters resolved)
    config.yaml     the config as run (every key, overrides applied; loads again as a config)
    tree.dot / tree.png   its picture (png when graphviz is installed)
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from moecare_tasks.errors import InputError
from moecare_tasks.progress import format_duration

RUN_FILES = (
    "metrics.json",
    "log.jsonl",
    "contacts.ply",
    "probe_contacts.npz",
    "surface.ply",
    "surface_error.png",
    "report.png",
    "tree.yaml",
    "config.yaml",
    "tree.dot",
    "tree.png",
)
"""The files a run writes into its folder."""


def check_run_folder(path: Path, overwrite: bool = False) -> None:
    """Refuse a run folder that cannot be one: a file, a path under a file, or (unless
    `overwrite`) a folder that holds an earlier run. Creates nothing.

    Raises:
        InputError: what is wrong and what to do.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(
            f"--out {path} is a file, not a folder", hint="give a new folder's path for the run"
        )
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(
                    f"--out {path}: {parent} is a file, so the folder cannot be made",
                    hint="give a path whose parent is a folder",
                )
            if not os.access(parent, os.W_OK | os.X_OK) and not path.exists():
                raise InputError(f"--out {path}: cannot create a folder in {parent}")
            break
    if path.is_dir() and not overwrite:
        earlier = [name for name in RUN_FILES if (path / name).exists()]
        if earlier:
            raise InputError(
                f"--out {path} already holds a run ({', '.join(earlier[:3])}"
                f"{', ...' if len(earlier) > 3 else ''})",
                hint="give another folder, or --overwrite to replace that run",
            )


def clear_run_folder(path: Path) -> None:
    """Remove an earlier run's files from `path` (the names in RUN_FILES, nothing else)."""
    for name in RUN_FILES:
        (Path(path) / name).unlink(missing_ok=True)


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write `data` to `path` so that readers see the old or the new file, never a part."""
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


class RunFolder:
    """Records one run; implements the skills' Recorder.

    Args:
        path: the folder (created).
        tree_name: the tree's name for metrics.json.
        clock: the rig clock (stamps log lines with rig time, s).
        n_probes_planned: the probe budget, for progress (None if unknown).
        progress: called with one line of progress text, or None for silence.
        cpu_clock: the run's CPU time so far, s (this process's, and any helper's the run
            adds in).
        wall_split: where the wall time went, given the run's wall time so far: metrics
            (`wall_split_s`, `wall_split_by_phase_s`, `real_time_factor_by_phase`), or None.
    """

    def __init__(
        self,
        path: Path,
        tree_name: str,
        clock: Callable[[], float],
        n_probes_planned: int | None = None,
        progress: Callable[[str], None] | None = None,
        cpu_clock: Callable[[], float] = time.process_time,
        wall_split: Callable[[float], dict[str, Any]] | None = None,
    ):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.clock = clock
        self.progress = progress
        self.n_probes_planned = n_probes_planned
        self.started_wall_s = time.monotonic()
        self.cpu_clock = cpu_clock
        self.started_cpu_s = cpu_clock()
        self.wall_split = wall_split
        self.metrics: dict[str, Any] = {
            "tree": tree_name,
            "status": "running",
            "n_probes": 0,
            "n_probes_failed": 0,
            "max_force_n": 0.0,
            "wall_time_s": 0.0,
            "sim_time_s": 0.0,
        }
        self.probes: list[dict[str, Any]] = []
        self.contacts: list[np.ndarray] = []
        self.contact_probes: list[int] = []
        self.reconstruction: Any = None
        self.log = open(self.path / "log.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self.flush()

    # -- the skills' Recorder interface ---------------------------------------------------
    def begin_probe(self, target: Any) -> int:
        index = len(self.probes) + 1
        self.probes.append(
            {
                "index": index,
                "target_m": _jsonable(target.point_base_m),
                "normal": _jsonable(target.normal_base),
                "score": float(target.score),
                "started_s": self.clock(),
                "ok": None,
                "max_force_n": 0.0,
            }
        )
        self.metrics["n_probes"] = index
        self.event("probe_begin", index=index, target_m=target.point_base_m)
        return index

    def end_probe(self, ok: bool, reason: str, contacts_base_m: Any) -> None:
        if not self.probes or self.probes[-1]["ok"] is not None:
            return
        probe = self.probes[-1]
        points = (
            np.zeros((0, 3))
            if contacts_base_m is None
            else np.asarray(contacts_base_m).reshape(-1, 3)
        )
        probe.update(ok=bool(ok), reason=reason, n_contacts=len(points), ended_s=self.clock())
        if ok:
            self.contacts.append(points)
            self.contact_probes.append(probe["index"])
        else:
            self.metrics["n_probes_failed"] += 1
        self.event("probe_end", index=probe["index"], ok=ok, reason=reason, n_contacts=len(points))
        if self.progress:
            total = f"/{self.n_probes_planned}" if self.n_probes_planned else ""
            outcome = f"ok, {len(points)} contacts" if ok else f"failed: {reason}"
            eta = ""
            if self.n_probes_planned and probe["index"] < self.n_probes_planned:
                per_probe_s = (time.monotonic() - self.started_wall_s) / probe["index"]
                left_s = per_probe_s * (self.n_probes_planned - probe["index"])
                eta = f", ETA {format_duration(left_s)}"
            self.progress(
                f"probe {probe['index']}{total} {outcome}; max force so far "
                f"{self.metrics['max_force_n']:.2f} N; rig {self.clock():.1f} s{eta}"
            )
        self.flush()

    def observe_force(self, force_n: float) -> None:
        """A contact force the rig measured (wrist sensor, or the fingers' deformation), N:
        the run's and the open probe's `max_force_n` keep the largest."""
        force_n = float(force_n)
        if not np.isfinite(force_n):
            return
        self.metrics["max_force_n"] = max(self.metrics["max_force_n"], force_n)
        if self.probes and self.probes[-1]["ok"] is None:
            probe = self.probes[-1]
            probe["max_force_n"] = max(probe.get("max_force_n", 0.0), force_n)

    def event(self, kind: str, **fields: Any) -> None:
        record = {"t_s": round(self.clock(), 6), "event": kind, **_jsonable(fields)}
        self.log.write(json.dumps(record) + "\n")

    def set_result(self, key: str, value: Any) -> None:
        if key == "reconstruction":
            self.reconstruction = value
            self.metrics["surface_watertight"] = bool(value.watertight)
            self.metrics.update({k: float(v) for k, v in value.metrics.items()})
        else:
            self.metrics[key] = _jsonable(value)

    def flush(self) -> None:
        self.metrics["wall_time_s"] = round(time.monotonic() - self.started_wall_s, 3)
        self.metrics["sim_time_s"] = round(self.clock(), 6)
        wall = self.metrics["wall_time_s"]
        # Rig time over wall time: 1.0 or more keeps up with a real rig.
        self.metrics["real_time_factor"] = (
            round(self.metrics["sim_time_s"] / wall, 3) if wall else 0.0
        )
        cpu = self.metrics["cpu_time_s"] = round(self.cpu_clock() - self.started_cpu_s, 3)
        self.metrics["cpu_real_time_factor"] = (
            round(self.metrics["sim_time_s"] / cpu, 3) if cpu else 0.0
        )
        if self.wall_split is not None:
            self.metrics.update(self.wall_split(wall))
        self.metrics["probes"] = self.probes
        write_atomic(self.path / "metrics.json", json.dumps(_jsonable(self.metrics), indent=2))
        if self.contacts:
            cloud = trimesh.PointCloud(np.vstack(self.contacts))
            write_atomic(self.path / "contacts.ply", cloud.export(file_type="ply"))
            self._write_probe_contacts()
        if self.reconstruction is not None:
            mesh = trimesh.Trimesh(
                self.reconstruction.vertices_base_m, self.reconstruction.faces, process=False
            )
            write_atomic(self.path / "surface.ply", mesh.export(file_type="ply"))
        self.log.flush()
        os.fsync(self.log.fileno())

    def _write_probe_contacts(self) -> None:
        by_index = {p["index"]: p for p in self.probes}
        approach = np.array([-np.asarray(by_index[i]["normal"]) for i in self.contact_probes])
        counts = [len(points) for points in self.contacts]
        buffer = io.BytesIO()
        np.savez(
            buffer,
            points_m=np.vstack(self.contacts),
            probe_index=np.repeat(self.contact_probes, counts),
            probes=np.asarray(self.contact_probes),
            approach=approach.reshape(-1, 3),
        )
        write_atomic(self.path / "probe_contacts.npz", buffer.getvalue())

    def failed_probes(self) -> int:
        return int(self.metrics["n_probes_failed"])

    def n_contact_probes(self) -> int:
        return sum(len(points) > 0 for points in self.contacts)

    # -- the runner's side ----------------------------------------------------------------
    def write_text(self, name: str, text: str | bytes) -> None:
        write_atomic(self.path / name, text)

    def finish(self, status: str, message: str = "") -> dict[str, Any]:
        """Close the open probe (if any) as failed, write the final metrics, close the log."""
        if self.probes and self.probes[-1]["ok"] is None:
            self.end_probe(False, message or f"run ended: {status}", None)
        self.metrics["status"] = status
        if message:
            self.metrics["message"] = message
        self.event("run_end", status=status, message=message)
        self.flush()
        self.log.close()
        return self.metrics
