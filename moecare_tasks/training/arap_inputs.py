"""ARAP inputs for training the contact DGCNN: the shapes the network sees at run time.

`prepare_arap_inputs` perturbs each sample's simulated markers (Gaussian noise, randomly missing
markers), fits the smoothed ARAP estimator to them with the free shape of the same tendon state
as rest shape (warm-started along each press, as frames come in at run time) and caches the
fitted vertices beside the shards: ``arap_00000.npz`` ... with ``fitted_m`` (variants, S, V, 3)
float32, ``visible`` (variants, S, M) bool and a ``fingerprint`` of the settings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from moecare_tasks.sim.executors import InlineExecutor, ProgressMeter, make_executor
from perception.arap import ArapShapeEstimator

Progress = Callable[[str], None]


@dataclass(frozen=True)
class ArapInputConfig:
    """How training shapes are made from the simulated markers.

    Attributes:
        marker_noise_m: standard deviation of the noise added to each marker coordinate, m.
        drop_probability: chance that a marker is missing in a sample.
        smoothness: ARAP rotation-smoothness weight (as the shape stage uses it).
        iterations: ARAP iterations per sample (warm-started along the press).
        first_iterations: ARAP iterations for a press's first sample (from the free shape).
        variants: perturbed copies of each sample (each its own noise and missing markers).
        seed: noise seed.
    """

    marker_noise_m: float = 0.0004
    drop_probability: float = 0.1
    smoothness: float = 0.01
    iterations: int = 8
    first_iterations: int = 30
    variants: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.variants < 1 or self.marker_noise_m < 0 or not 0 <= self.drop_probability < 1:
            raise ValueError("need variants >= 1, marker_noise_m >= 0, drop_probability in [0, 1)")


DataDirs = Path | str | list[Path] | list[str] | tuple[Path, ...]


def dataset_dirs(data_dirs: DataDirs) -> list[Path]:
    """One or more dataset directories as a list of paths."""
    return [Path(d) for d in ([data_dirs] if isinstance(data_dirs, str | Path) else data_dirs)]


def dataset_shards(data_dirs: DataDirs) -> list[Path]:
    """The shards of one or more dataset directories, in manifest order."""
    shards = []
    for data_dir in dataset_dirs(data_dirs):
        manifest = data_dir / "manifest.json"
        if not manifest.is_file():
            raise ValueError(f"{data_dir} holds no manifest.json: not a contact dataset directory")
        listed = [data_dir / name for name in json.loads(manifest.read_text())["shards"]]
        missing = [s.name for s in listed if not s.is_file()]
        if missing:
            raise ValueError(f"{data_dir} lacks shards {missing[:3]}: finish generating it")
        shards += listed
    return shards


def arap_path(shard: Path) -> Path:
    """The ARAP cache file beside a shard."""
    return shard.with_name(shard.name.replace("shard_", "arap_"))


def _arap_fingerprint(config: ArapInputConfig, shard: Path) -> str:
    with np.load(shard) as data:
        shard_print = str(data["fingerprint"])
    text = json.dumps([dataclasses.asdict(config), shard.name, shard_print], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cached_fingerprint(path: Path) -> str | None:
    """The fingerprint of an ARAP cache, None if there is none or it is unreadable."""
    try:
        with np.load(path) as cached:
            return str(cached["fingerprint"])
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def fit_arap_shard(
    shard: Path, config: ArapInputConfig, tick: Callable[[int], None] | None = None
) -> dict[str, np.ndarray]:
    """ARAP fits to one shard's perturbed markers: fitted_m (variants, S, V, 3) and
    visible (variants, S, M). `tick(n)` is told of every 20 fits or so."""
    with np.load(shard) as data:
        rest, faces = data["rest_surface_m"].astype(float), data["faces"]
        ids, markers = data["marker_vertex_ids"], data["marker_m"].astype(float)
        free, press = data["free_surface_m"].astype(float), data["press_index"]
        shard_print = int(str(data["fingerprint"]), 16)
    anchors = np.flatnonzero(rest[:, 2] < 1e-6)
    estimator = ArapShapeEstimator(
        rest, faces, ids, anchor_vertex_ids=anchors, smoothness=config.smoothness
    )
    seed = np.random.SeedSequence([config.seed, shard_print, int(shard.stem[-5:])])
    rng = np.random.default_rng(seed)
    shape = (config.variants, len(press))
    fitted = np.empty((*shape, len(rest), 3), dtype=np.float32)
    visible = rng.uniform(size=(*shape, markers.shape[1])) >= config.drop_probability
    for v in range(config.variants):
        last = -1
        for i in range(len(press)):
            observed = markers[i] + rng.normal(0.0, config.marker_noise_m, markers[i].shape)
            observed[~visible[v, i]] = np.nan
            rest_i = free[press[i]]
            first = press[i] != last
            if first:
                estimator.reset(rest_i)
            iterations = config.first_iterations if first else config.iterations
            fitted[v, i] = estimator.fit(observed, rest_vertices_m=rest_i, iterations=iterations)
            last = press[i]
            if tick is not None and i % 20 == 19:
                tick(20)
        if tick is not None and len(press) % 20:
            tick(len(press) % 20)
    return {"fitted_m": fitted, "visible": visible}


@dataclass(frozen=True)
class ArapTask:
    """One shard's ARAP inputs to fit and write."""

    shard: Path
    config: ArapInputConfig
    fingerprint: str


def fit_and_write(task: ArapTask, tick: Callable[[int], None]) -> Path:
    """Fit one shard and write its cache atomically (a shard job for the executors); returns
    the cache path."""
    path = arap_path(task.shard)
    arrays = fit_arap_shard(task.shard, task.config, tick)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, fingerprint=np.asarray(task.fingerprint), **arrays)
    os.replace(tmp, path)
    return path


def prepare_arap_inputs(
    data_dir: DataDirs,
    config: ArapInputConfig = ArapInputConfig(),
    progress: Progress | None = None,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    bar: bool | None = None,
) -> list[Path]:
    """Fit ARAP to every shard's perturbed markers and cache the fits beside the shards
    (``arap_*.npz``) on `backend` ('local': `workers` processes; 'ray': a local Ray of
    `workers` CPUs or the cluster at `address`, whose nodes must all see the shards); caches
    made with the same settings are kept. `progress` receives status lines; `bar` draws a tqdm
    bar instead (None: when stderr is a terminal). Returns the cache paths."""
    say = progress or (lambda line: None)
    executor = make_executor(backend, workers, address, start_method="spawn")
    shards = dataset_shards(data_dir)
    todo, fits = [], 0
    for shard in shards:
        path = arap_path(shard)
        fingerprint = _arap_fingerprint(config, shard)
        if _cached_fingerprint(path) == fingerprint:
            continue
        todo.append(ArapTask(shard, config, fingerprint))
        with np.load(shard) as data:
            fits += config.variants * len(data["press_index"])
    if not todo:
        return [arap_path(shard) for shard in shards]
    if len(todo) == 1 and backend == "local":
        executor = InlineExecutor()
    with executor:
        say(f"ARAP inputs: {len(todo)} of {len(shards)} shards to fit, {executor.description}")
        meter = ProgressMeter(fits, "fits", "ARAP inputs", say, bar)
        try:
            for _ in executor.map_unordered(fit_and_write, todo, meter.update):
                pass
        finally:
            meter.close()
    missing = [arap_path(t.shard).name for t in todo if not arap_path(t.shard).is_file()]
    if missing:
        raise RuntimeError(
            f"the workers wrote {missing[:3]} where this machine cannot see them: on a cluster, "
            "the dataset folders must be shared paths on every node"
        )
    return [arap_path(shard) for shard in shards]
