"""The contact dataset: presses of random objects against the MOE, solved by `MoeModel`.

Each press (`press_sampler.PressSampler`) pushes a random object into the fingers in steps, one
warm-started solve and one sample a step: the finger's press trajectory seen from the MOE frame.

Layout of ``out_dir``: ``shard_00000.npz`` ... (``np.savez_compressed``) and ``manifest.json``.
Shard i holds samples [i * shard_size, min(n, (i + 1) * shard_size)) and is drawn from its own
seed ``SeedSequence([seed, i])``, so shards are independent, reproducible and resumable (a shard
already on disk with the same fingerprint is kept), and the same whichever executor makes them
(inline, a local process pool, or Ray tasks: `moecare_tasks.sim.executors`). Arrays in a shard
(S samples, P presses, V fine vertices of both fingers, M markers of both fingers; positions in
the MOE frame, m; float32 unless noted):

- ``surface_m`` (S, V, 3): deformed fine-surface vertices.
- ``contact_label`` (S, V) bool: vertex within label tolerance of the object (or its layer).
- ``surface_distance_m`` (S, V): signed distance of each vertex to the rigid object surface.
- ``contact_force_n`` (S, V, 3), ``net_force_n`` (S, 3), ``net_torque_nm`` (S, 3): force of the
  object at each vertex, its sum and torque about the MOE origin (N, N m).
- ``marker_m`` (S, M, 3): marker positions.
- ``tendon_displacement_m`` (S, 4): [f0 x-pair, f0 y-pair, f1 x-pair, f1 y-pair].
- ``object_kind`` (S,) int8: index into ``object_kinds`` (strings).
- ``object_params`` (S, 8): size parameters per kind (m, zero-padded): sphere [r];
  ellipsoid [rx, ry, rz]; capsule [r, half_length]; box [hx, hy, hz]; head [scale x, y, z];
  arm [upper length, shoulder r, elbow r, forearm length, wrist r, elbow flexion (rad)].
- ``object_seed`` (S,) int64: regenerates the object (heads: ``subjects.random_head`` with
  ``HeadShapeConfig()`` and ``default_rng(object_seed)``; others as in
  ``press_sampler._draw_object``).
- ``T_moe_object`` (S, 4, 4): object pose in the MOE frame (head frame / arm frame for those).
- ``layer_thickness_m`` (S,): compliant layer (hair, gown) over the object.
- ``friction_coefficient`` (S,): the fingers' friction on the object in that press.
- ``press_direction`` (S, 3) unit, ``press_depth_m`` (S,): object motion from first touch.
- ``press_finger`` (S,) int8, ``press_vertex`` (S,) int32: the finger and vertex aimed at.
- ``press_index`` (S,) int32: row of ``free_surface_m`` (P, V, 3), the free shape of the
  same tendon state.
- ``iterations`` (S,) int32, ``residual_n`` (S,), ``max_penetration_m`` (S,): solve figures.
- ``faces`` (F, 3), ``rest_surface_m`` (V, 3), ``marker_vertex_ids`` (M,), ``finger_of_vertex``
  (V,): the mesh; ``rejected_json``: the shard's rejection counts; ``fingerprint``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.executors import InlineExecutor, ProgressMeter, make_executor
from moecare_tasks.sim.press_sampler import OBJECT_KINDS, REJECTION_REASONS, Press, PressSampler

GRID_STEP_M = 0.001
"""The dataset's free-shape grid step (MoeParams.free_grid_step_m), m: random tendon states
fill most of the grid in every worker, and a coarser grid costs a quarter of the grid solves
for a free solve that starts a little further off (it ends within the solver's tolerance)."""


@dataclass(frozen=True)
class DatasetParams:
    """How presses are drawn.

    Attributes:
        model: the MOE model (its free-shape grid at GRID_STEP_M).
        max_tendon_m: tendon displacements are uniform in [-max, max] per servo, m.
        press_step_m: depth increment between the samples of a press, m.
        press_depth_m: range of the deepest depth of a press, m.
        press_cone_rad: half angle of the cone of press directions around the inward normal.
        tip_fraction: share of presses aimed at the tip region (the last width of the finger).
        min_aim_height_m: presses aim at vertices at least this far above the base, m.
        object_weights: relative frequency of each kind in OBJECT_KINDS (heads and arms need
            moecare_tasks.sim.subjects).
        sphere_radius_m, ellipsoid_radius_m, capsule_radius_m, capsule_half_length_m,
        box_half_extent_m: size ranges, m.
        layered_fraction: share of heads and arms given a compliant layer (hair, gown).
        hair_thickness_m, gown_thickness_m: ranges of those layers, m.
        wrist_half_extents_m, wrist_centre_m: the wrist/camera body as a box below the base
            plane (MOE frame); an object reaching into it is rejected.
        friction_coefficient: range of the fingers' friction coefficient on the object, drawn
            per press from the object's seed (so the stream of presses is the same for any
            range); friction is lagged and acts from a press's second step on.
        require_contact: reject samples with no labelled vertex.
        max_penetration_m: reject samples deeper inside the rigid object than this, m.
    """

    model: MoeParams = field(default_factory=lambda: MoeParams(free_grid_step_m=GRID_STEP_M))
    max_tendon_m: float = 0.005
    press_step_m: float = 0.0015
    press_depth_m: tuple[float, float] = (0.002, 0.014)
    press_cone_rad: float = 0.6
    tip_fraction: float = 0.3
    min_aim_height_m: float = 0.02
    object_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 0.5, 0.5)
    sphere_radius_m: tuple[float, float] = (0.01, 0.08)
    ellipsoid_radius_m: tuple[float, float] = (0.01, 0.08)
    capsule_radius_m: tuple[float, float] = (0.008, 0.04)
    capsule_half_length_m: tuple[float, float] = (0.01, 0.08)
    box_half_extent_m: tuple[float, float] = (0.005, 0.06)
    layered_fraction: float = 0.5
    hair_thickness_m: tuple[float, float] = (0.002, 0.006)
    gown_thickness_m: tuple[float, float] = (0.001, 0.003)
    wrist_half_extents_m: tuple[float, float, float] = (0.04, 0.035, 0.02)
    wrist_centre_m: tuple[float, float, float] = (0.0, 0.0, -0.02)
    friction_coefficient: tuple[float, float] = (0.0, 0.0)
    require_contact: bool = True
    max_penetration_m: float = 0.0005

    def __post_init__(self) -> None:
        if len(self.object_weights) != len(OBJECT_KINDS) or min(self.object_weights) < 0:
            raise ValueError(
                f"object_weights needs {len(OBJECT_KINDS)} values >= 0 for "
                f"{', '.join(OBJECT_KINDS)}"
            )
        if not 0.0 <= self.friction_coefficient[0] <= self.friction_coefficient[1]:
            raise ValueError(
                "friction_coefficient must be a range (low, high) with 0 <= low <= high"
            )
        if self.press_step_m <= 0 or self.max_tendon_m < 0 or self.press_depth_m[0] <= 0:
            raise ValueError("press_step_m and press_depth_m must be > 0, max_tendon_m >= 0")


@dataclass
class DatasetReport:
    """What `generate_dataset` did; ``rejected`` counts rejected samples per reason."""

    out_dir: Path
    n_samples: int
    n_shards: int
    shards_written: int
    shards_kept: int
    rejected: dict[str, int]
    seconds: float
    manifest: Path

    @property
    def samples_per_s(self) -> float:
        written = self.n_samples * self.shards_written / max(self.n_shards, 1)
        return written / self.seconds if self.seconds > 0 else 0.0

    def __str__(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in self.rejected.items()) or "none"
        return (
            f"{self.n_samples} samples in {self.n_shards} shards at {self.out_dir} "
            f"({self.shards_written} written, {self.shards_kept} kept from before) in "
            f"{self.seconds:.1f} s; rejected: {reasons}; manifest {self.manifest}"
        )


def _fingerprint(params: DatasetParams, seed: int, shard_size: int) -> str:
    text = json.dumps([dataclasses.asdict(params), seed, shard_size], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _shard_arrays(model: MoeModel, presses: list[Press], count: int) -> dict[str, np.ndarray]:
    rows, frees = [], []
    for press in presses:
        if press.samples:
            frees.append(press.free.surface_m)
        for result, info in press.samples:
            rows.append((result, info, len(frees) - 1))
    rows = rows[:count]
    f32 = np.float32

    def stack(get, dtype=f32):
        return np.asarray([get(r, i, k) for r, i, k in rows], dtype=dtype)

    return dict(
        surface_m=stack(lambda r, i, k: r.surface_m),
        contact_label=stack(lambda r, i, k: r.contact_label, bool),
        surface_distance_m=stack(lambda r, i, k: np.minimum(r.surface_distance_m, 1e3)),
        contact_force_n=stack(lambda r, i, k: r.contact_force_n),
        net_force_n=stack(lambda r, i, k: r.net_force_n),
        net_torque_nm=stack(lambda r, i, k: r.net_torque_nm),
        marker_m=stack(lambda r, i, k: r.marker_m),
        tendon_displacement_m=stack(lambda r, i, k: r.state.tendon_displacement_m),
        object_kind=stack(lambda r, i, k: i["kind"], np.int8),
        object_kinds=np.asarray(OBJECT_KINDS),
        object_params=stack(lambda r, i, k: i["params"]),
        object_seed=stack(lambda r, i, k: i["seed"], np.int64),
        T_moe_object=stack(lambda r, i, k: i["T"]),
        layer_thickness_m=stack(lambda r, i, k: i["layer"]),
        friction_coefficient=stack(lambda r, i, k: i["friction"]),
        press_direction=stack(lambda r, i, k: i["direction"]),
        press_depth_m=stack(lambda r, i, k: i["depth"]),
        press_finger=stack(lambda r, i, k: i["finger"], np.int8),
        press_vertex=stack(lambda r, i, k: i["vertex"], np.int32),
        press_index=stack(lambda r, i, k: k, np.int32),
        free_surface_m=np.asarray(frees, dtype=f32).reshape(-1, *model.rest_surface_m.shape),
        iterations=stack(lambda r, i, k: r.iterations, np.int32),
        residual_n=stack(lambda r, i, k: r.residual_n),
        max_penetration_m=stack(lambda r, i, k: r.max_penetration_m),
        faces=model.surface_faces.astype(np.int32),
        rest_surface_m=model.rest_surface_m.astype(f32),
        marker_vertex_ids=model.marker_vertex_ids.astype(np.int32),
        finger_of_vertex=model.finger_of_vertex.astype(np.int8),
    )


def shard_path(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / f"shard_{index:05d}.npz"


def _read_shard_meta(path: Path) -> tuple[str, int, dict[str, int]] | None:
    """(fingerprint, samples, rejections) of a finished shard, None if unreadable."""
    try:
        with np.load(path) as data:
            return (
                str(data["fingerprint"]),
                len(data["press_index"]),
                json.loads(str(data["rejected_json"])),
            )
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None


_MODEL: dict[str, MoeModel] = {}


def _model(params: MoeParams) -> MoeModel:
    """This process's model for `params`, built once (shard jobs clear its caches)."""
    key = json.dumps(dataclasses.asdict(params), sort_keys=True, default=str)
    if key not in _MODEL:
        _MODEL.clear()
        _MODEL[key] = MoeModel(params)
    return _MODEL[key]


@dataclass(frozen=True)
class ShardTask:
    """One shard to make: everything a worker needs, so any executor gives the same shard."""

    out_dir: Path
    index: int
    count: int
    seed: int
    fingerprint: str
    params: DatasetParams


def make_shard(task: ShardTask, tick: Callable[[int], None]) -> tuple[int, int, dict[str, int]]:
    """Generate and atomically write one shard; returns (index, samples, rejections).
    `tick(n)` is told of every 20 samples or so made."""
    model = _model(task.params.model)
    sampler = PressSampler(model, task.params)
    model.clear_cache()
    rng = np.random.default_rng(np.random.SeedSequence([task.seed, task.index]))
    presses, have, rejected, reported = [], 0, Counter(), 0
    max_presses = 50 * task.count + 100
    for press in sampler.stream(rng):
        presses.append(press)
        have += len(press.samples)
        rejected.update(press.rejected)
        if have >= task.count:
            break
        if have - reported >= 20:
            tick(have - reported)
            reported = have
        if len(presses) > max_presses:
            raise RuntimeError(
                f"shard {task.index}: too many rejections {dict(rejected)}; check "
                "DatasetParams (object sizes, press depths, wrist box)"
            )
    arrays = _shard_arrays(model, presses, task.count)
    arrays["rejected_json"] = np.asarray(json.dumps(dict(rejected)))
    arrays["fingerprint"] = np.asarray(task.fingerprint)
    path = shard_path(task.out_dir, task.index)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)
    tick(task.count - reported)
    return task.index, task.count, dict(rejected)


@dataclass(frozen=True)
class GridPart:
    """Some of the free-shape grid's indices to solve, for `_share_free_grid`."""

    params: MoeParams
    indices: tuple[tuple[int, int], ...]


def solve_grid_part(part: GridPart, tick: Callable[[int], None]) -> dict:
    """The free-shape grid's entries at the part's indices (`MoeModel.solve_free_grid`)."""
    return _model(part.params).solve_free_grid(part.indices)


def _share_free_grid(executor, params: DatasetParams, workers: int) -> None:
    """Solve the free-shape grid in parts on the workers and keep it in this process's model,
    which the workers of the shards, forked from this process, inherit: each would otherwise
    solve most of the grid itself. The parts are sectors around the grid's centre, since an
    entry starts from its neighbour towards the centre (and solves it where missing)."""
    model = _model(params.model)
    indices = sorted(model.free_grid_indices(params.max_tendon_m), key=lambda ij: np.arctan2(*ij))
    parts = [
        GridPart(params.model, tuple(map(tuple, part)))
        for part in np.array_split(np.array(indices), workers)
    ]
    for entries in executor.map_unordered(solve_grid_part, parts, lambda n: None):
        model.add_free_grid(entries)


def generate_dataset(
    n: int,
    out_dir: Path,
    workers: int = 1,
    seed: int = 0,
    shard_size: int = 100,
    progress: Callable[[str], None] | None = None,
    params: DatasetParams | None = None,
    backend: str = "local",
    address: str | None = None,
    bar: bool | None = None,
) -> DatasetReport:
    """Write `n` samples as shards in `out_dir` (see the module docstring), resuming: shards
    already there with the same fingerprint are kept. The shards are made on `backend`
    ('local': `workers` processes; 'ray': Ray tasks on a local Ray of `workers` CPUs, or on the
    cluster at `address`, whose nodes must all see `out_dir`); they are the same whatever the
    backend and the workers. `progress` receives status lines; `bar` draws a tqdm bar instead
    of the periodic ones (None: when stderr is a terminal). One run writes a folder at a time."""
    if n < 1 or workers < 1 or shard_size < 1:
        raise ValueError(
            f"need n >= 1, workers >= 1, shard_size >= 1 (got {n}, {workers}, {shard_size})"
        )
    executor = make_executor(backend, workers, address, start_method="fork")
    params = params or DatasetParams()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(".shard_*.tmp"):  # left by a killed run
        stale.unlink(missing_ok=True)
    fingerprint = _fingerprint(params, seed, shard_size)
    n_shards = (n + shard_size - 1) // shard_size
    counts = [min(shard_size, n - i * shard_size) for i in range(n_shards)]
    done: dict[int, dict[str, int]] = {}
    for i, count in enumerate(counts):
        path = shard_path(out_dir, i)
        if not path.exists():
            continue
        meta = _read_shard_meta(path)
        if meta is not None and meta[0] != fingerprint:
            raise ValueError(
                f"{path} was made with other settings (seed, shard size or "
                "parameters); use another out_dir or delete it"
            )
        if meta is not None and meta[1] == count:
            done[i] = meta[2]
    todo = [
        ShardTask(out_dir, i, c, seed, fingerprint, params)
        for i, c in enumerate(counts)
        if i not in done
    ]
    kept = len(done)
    start = time.monotonic()
    say = progress or (lambda line: None)
    if len(todo) <= 1 and backend == "local":
        executor = InlineExecutor()
    with executor:
        say(
            f"{n} samples in {n_shards} shards: {kept} kept, {len(todo)} to make, "
            f"{executor.description}"
        )
        if executor.forks and workers > 1 and len(todo) > 1:
            say(f"dataset: the free-shape grid, in {workers} parts")
            _share_free_grid(executor, params, workers)
        meter = ProgressMeter(sum(t.count for t in todo), "samples", "dataset", say, bar)
        try:
            for index, _, rejected in executor.map_unordered(make_shard, todo, meter.update):
                done[index] = rejected
        finally:
            meter.close()
    missing = [
        shard_path(out_dir, t.index).name for t in todo if not shard_path(out_dir, t.index).exists()
    ]
    if missing:
        raise RuntimeError(
            f"the workers wrote {missing[:3]} where this machine cannot see them: on a cluster, "
            f"{out_dir} must be one shared path on every node"
        )
    rejected = Counter()
    for counts_i in done.values():
        rejected.update(counts_i)
    seconds = time.monotonic() - start
    manifest = out_dir / "manifest.json"
    body = dict(
        n_samples=n,
        n_shards=n_shards,
        shard_size=shard_size,
        seed=seed,
        fingerprint=fingerprint,
        shards=[shard_path(out_dir, i).name for i in range(n_shards)],
        samples_per_shard=counts,
        rejected={r: int(rejected.get(r, 0)) for r in REJECTION_REASONS},
        object_kinds=list(OBJECT_KINDS),
        params=dataclasses.asdict(params),
        last_run_seconds=seconds,
        last_run_shards_written=len(todo),
    )
    tmp = manifest.with_name(f".manifest.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(body, indent=2, default=str))
    os.replace(tmp, manifest)
    return DatasetReport(out_dir, n, n_shards, len(todo), kept, body["rejected"], seconds, manifest)
