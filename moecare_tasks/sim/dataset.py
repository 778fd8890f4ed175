"""The contact dataset: presses of random objects against the MOE, solved by `MoeModel`.

A press draws a random tendon state, solves the free (contact-free) shape, picks a point on one
finger's free surface and a press direction within a cone around its inward normal, places a
random object (sphere, ellipsoid, capsule, box, head, arm) in a random orientation so that its
leading point just touches that point (or the outside of its compliant layer), then moves the
object along the press direction in steps of ``press_step_m`` up to a random deepest depth; each
step is one warm-started solve (with a linear predictor) and one sample. This is the finger's
press trajectory seen from the MOE frame.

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
  ``HeadShapeConfig()`` and ``default_rng(object_seed)``; others as in ``_draw_object``).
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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.moe.finger_mesh import vertex_normals
from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, MoeParams, SolveResult
from moecare_tasks.sim import shapes
from moecare_tasks.sim.executors import InlineExecutor, ProgressMeter, make_executor

OBJECT_KINDS = ("sphere", "ellipsoid", "capsule", "box", "head", "arm")
REJECTION_REASONS = ("no_convergence", "hits_wrist", "no_contact", "penetration", "object_error")


@dataclass(frozen=True)
class DatasetParams:
    """How presses are drawn.

    Attributes:
        model: the MOE model.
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

    model: MoeParams = field(default_factory=MoeParams)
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


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def _draw_object(kind: str, object_seed: int, p: DatasetParams):
    """(sdf in the object frame, params (8,), layer thickness m) for one object."""
    rng = np.random.default_rng(object_seed)
    params = np.zeros(8)
    layer = 0.0
    if kind == "sphere":
        params[0] = rng.uniform(*p.sphere_radius_m)
        sdf = shapes.Sphere(radius_m=params[0])
    elif kind == "ellipsoid":
        params[:3] = rng.uniform(*p.ellipsoid_radius_m, 3)
        sdf = shapes.Ellipsoid(radii_m=tuple(params[:3]))
    elif kind == "capsule":
        params[:2] = rng.uniform(*p.capsule_radius_m), rng.uniform(*p.capsule_half_length_m)
        sdf = shapes.Capsule(radius_m=params[0], half_length_m=params[1])
    elif kind == "box":
        params[:3] = rng.uniform(*p.box_half_extent_m, 3)
        sdf = shapes.Box(half_extents_m=tuple(params[:3]))
    elif kind == "head":
        from moecare_tasks.sim import subjects

        vertices, faces, _, head = subjects.random_head(subjects.HeadShapeConfig(), rng)
        params[:3] = head["scale"]
        sdf = shapes.MeshSdf(vertices, faces)
        if rng.uniform() < p.layered_fraction:
            layer = rng.uniform(*p.hair_thickness_m)
    elif kind == "arm":
        from moecare_tasks.sim import subjects

        arm = subjects.random_arm(subjects.ArmShapeConfig(), rng)
        shoulder, elbow, wrist = subjects.arm_axis_points(arm)
        params[:6] = [
            arm[k]
            for k in (
                "upper_length_m",
                "shoulder_radius_m",
                "elbow_radius_m",
                "forearm_length_m",
                "wrist_radius_m",
                "elbow_flexion_rad",
            )
        ]
        sdf = shapes.Union(
            [
                _tapered(shoulder, elbow, params[1], params[2]),
                _tapered(elbow, wrist, params[2], params[4]),
            ]
        )
        if rng.uniform() < p.layered_fraction:
            layer = rng.uniform(*p.gown_thickness_m)
    else:
        raise ValueError(f"unknown object kind {kind!r}; valid: {', '.join(OBJECT_KINDS)}")
    return sdf, params, layer


def _tapered(start: np.ndarray, end: np.ndarray, r0: float, r1: float) -> shapes.TaperedCapsule:
    axis = end - start
    length = float(np.linalg.norm(axis))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])[0].as_matrix()
    pose[:3, 3] = start
    return shapes.TaperedCapsule(pose=pose, radius_0_m=r0, radius_1_m=r1, length_m=length)


def _available_kinds() -> tuple[bool, ...]:
    """Heads and arms need the subjects module (another part of the simulator)."""
    try:
        from moecare_tasks.sim import subjects  # noqa: F401
    except ImportError:
        return (True, True, True, True, False, False)
    return (True,) * len(OBJECT_KINDS)


def _wrist_points(p: DatasetParams, spacing_m: float = 0.005) -> np.ndarray:
    """A grid filling the wrist box, faces included (MOE frame, m)."""
    h, c = np.asarray(p.wrist_half_extents_m), np.asarray(p.wrist_centre_m)
    axes = [np.linspace(-h[i], h[i], max(2, int(2 * h[i] / spacing_m) + 1)) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) + c


def _cone_direction(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """A unit vector uniformly distributed in the cone of `half_angle` around `axis`."""
    cos_t = rng.uniform(np.cos(half_angle), 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    sin_t = np.sqrt(1.0 - cos_t**2)
    return cos_t * axis + sin_t * (np.cos(phi) * e1 + np.sin(phi) * e2)


def _leading_point(sdf, direction: np.ndarray, far_m: float = 1.0) -> np.ndarray:
    """The object's surface point nearest to a point far along `direction` (its leading point
    when it moves that way), by repeated projection along the SDF gradient."""
    point = direction[None, :] * far_m
    for _ in range(8):
        d, n = sdf(point)
        point = point - d[:, None] * n
        if abs(d[0]) < 1e-7:
            break
    return point[0]


def _first_touch(
    local,
    T: np.ndarray,
    centre: np.ndarray,
    direction: np.ndarray,
    surface_m: np.ndarray,
    layer_m: float,
) -> np.ndarray:
    """Object position on its trajectory (moving along `direction`) where it first touches the
    free surface: backs it off from `centre` until no vertex is closer than `layer_m` (the
    aimed vertex touches unless another part of the fingers is in the way), by bisection."""

    def clear(back_m: float) -> bool:
        T_try = T.copy()
        T_try[:3, 3] = centre - direction * back_m
        return bool(np.min(local.moved(T_try)(surface_m)[0]) >= layer_m - 1e-7)

    if clear(0.0):
        return centre
    lo, hi = 0.0, 0.002
    while not clear(hi):
        lo, hi = hi, 2.0 * hi
        if hi > 1.0:
            return centre - direction * hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clear(mid) else (mid, hi)
    return centre - direction * hi


@dataclass
class _Press:
    free: SolveResult
    samples: list[tuple[SolveResult, dict]]
    rejected: Counter


class PressSampler:
    """Draws presses and their samples for one random stream (one shard or one bench run)."""

    def __init__(self, model: MoeModel, params: DatasetParams):
        self.model, self.p = model, params
        self.wrist = _wrist_points(params)
        weights = np.asarray(params.object_weights) * np.asarray(_available_kinds())
        if weights.sum() <= 0:
            raise ValueError("object_weights leave no available object kind")
        self.kind_prob = weights / weights.sum()
        rest = model.rest_surface_m
        fp = params.model.finger
        high = rest[:, 2] >= params.min_aim_height_m
        self.tip_vertices = np.flatnonzero(rest[:, 2] >= fp.length_m - fp.width_m)
        self.side_vertices = np.flatnonzero(high & (rest[:, 2] < fp.length_m - fp.width_m))

    def press(self, rng: np.random.Generator) -> _Press:
        p, model = self.p, self.model
        rejected: Counter = Counter()
        u = rng.uniform(-p.max_tendon_m, p.max_tendon_m, 4)
        free = model.solve(u)
        kind = OBJECT_KINDS[rng.choice(len(OBJECT_KINDS), p=self.kind_prob)]
        object_seed = int(rng.integers(2**62))
        pool = self.tip_vertices if rng.uniform() < p.tip_fraction else self.side_vertices
        vertex = int(rng.choice(pool))
        direction = _cone_direction(
            -vertex_normals(free.surface_m, model.surface_faces)[vertex], p.press_cone_rad, rng
        )
        R = _random_rotation(rng)
        deepest = rng.uniform(*p.press_depth_m)
        n_steps = int(np.ceil(deepest / p.press_step_m - 1e-9))
        depths = deepest * np.arange(1, n_steps + 1) / n_steps
        if not free.converged:
            rejected["no_convergence"] += n_steps
            return _Press(free, [], rejected)
        try:
            local, obj_params, layer = _draw_object(kind, object_seed, p)
        except (ImportError, OSError, ValueError):
            rejected["object_error"] += n_steps
            return _Press(free, [], rejected)
        T = np.eye(4)
        T[:3, :3] = R
        rotated = local.moved(T)
        touch = free.surface_m[vertex] - _leading_point(rotated, direction)
        touch = _first_touch(local, T, touch, direction, free.surface_m, layer)
        mu = float(np.random.default_rng([object_seed, 1]).uniform(*p.friction_coefficient))
        samples = []
        state, previous, last_depth, last_step = free.state, None, 0.0, 0.0
        for j, depth in enumerate(depths):
            T[:3, 3] = touch + direction * depth
            sdf = local.moved(T)
            if np.min(sdf(self.wrist)[0]) < 0.0:
                rejected["hits_wrist"] += n_steps - j
                break
            warm = state
            if previous is not None:
                warm = state.extrapolated(previous, (depth - last_depth) / last_step)
            motion = np.eye(4)
            motion[:3, 3] = direction * (depth - last_depth)  # the object since `state`
            spec = ContactSpec(sdf, layer_thickness_m=layer, friction_coefficient=mu)
            result = model.solve(u, spec, warm=warm, object_motion=motion)
            if not result.converged:
                rejected["no_convergence"] += n_steps - j
                break
            previous, state = state, result.state
            last_step, last_depth = depth - last_depth, depth
            if result.max_penetration_m > p.max_penetration_m:
                rejected["penetration"] += 1
                continue
            if p.require_contact and not result.contact_label.any():
                rejected["no_contact"] += 1
                continue
            info = dict(
                kind=OBJECT_KINDS.index(kind),
                params=obj_params,
                seed=object_seed,
                T=T.copy(),
                layer=layer,
                friction=mu,
                direction=direction,
                depth=depth,
                finger=int(model.finger_of_vertex[vertex]),
                vertex=vertex,
            )
            samples.append((result, info))
        return _Press(free, samples, rejected)

    def stream(self, rng: np.random.Generator) -> Iterator[_Press]:
        while True:
            yield self.press(rng)


def _fingerprint(params: DatasetParams, seed: int, shard_size: int) -> str:
    text = json.dumps([dataclasses.asdict(params), seed, shard_size], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _shard_arrays(model: MoeModel, presses: list[_Press], count: int) -> dict[str, np.ndarray]:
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
