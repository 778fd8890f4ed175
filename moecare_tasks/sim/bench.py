"""Solver benchmark: draws presses exactly as the dataset does and times them in this process."""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.sim.dataset import DatasetParams
from moecare_tasks.sim.press_sampler import PressSampler


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    p50, p95, p100 = np.percentile(np.asarray(values, dtype=float), [50, 95, 100])
    return {"p50": float(p50), "p95": float(p95), "max": float(p100)}


def bench(n_samples: int = 50, seed: int = 0, params: DatasetParams | None = None) -> dict:
    """Solve presses until `n_samples` samples are accepted (one process, one core).

    Returns samples_per_s (accepted samples per wall second, including rejected work and the
    free solves) and samples_per_cpu_s (per second of this process's CPU time: the rate on a
    dedicated core, which a loaded machine's wall clock understates), the mesh sizes,
    rejection counts, the share of accepted samples with the fingers touching each other, and
    percentiles of Newton iterations, residual (N), penetration into the object and of one
    finger into the other (m) over the accepted samples. The model's grid of free shapes
    (built lazily over a dataset run) is prepared first and timed apart (grid_seconds).
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1 (got {n_samples})")
    params = params or DatasetParams()
    model = MoeModel(params.model)
    sampler = PressSampler(model, params)
    grid_start = time.perf_counter()
    grid_shapes = model.prepare_free_grid(params.max_tendon_m)
    grid_seconds = time.perf_counter() - grid_start
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    start, start_cpu = time.perf_counter(), time.process_time()
    accepted, presses, rejected = [], 0, Counter()
    free_iterations = []
    for press in sampler.stream(rng):
        presses += 1
        free_iterations.append(press.free.iterations)
        rejected.update(press.rejected)
        accepted += [result for result, _ in press.samples]
        if len(accepted) >= n_samples:
            break
    seconds = time.perf_counter() - start
    cpu_seconds = time.process_time() - start_cpu
    accepted = accepted[:n_samples]
    return {
        "samples": len(accepted),
        "presses": presses,
        "seconds": seconds,
        "samples_per_s": len(accepted) / seconds,
        "cpu_seconds": cpu_seconds,
        "samples_per_cpu_s": len(accepted) / cpu_seconds,
        "grid_shapes": grid_shapes,
        "grid_seconds": grid_seconds,
        "coarse_nodes_per_finger": len(model.mesh.nodes_m),
        "tets_per_finger": len(model.mesh.tets),
        "surface_vertices": len(model.rest_surface_m),
        "rejected": dict(rejected),
        "fingers_touching": float(
            np.mean([r.finger_gap_m < params.model.contact_onset_m for r in accepted])
        ),
        "finger_penetration_m": _percentiles([max(0.0, -r.finger_gap_m) for r in accepted]),
        "iterations": _percentiles([r.iterations for r in accepted]),
        "free_iterations": _percentiles(free_iterations),
        "residual_n": _percentiles([r.residual_n for r in accepted]),
        "max_penetration_m": _percentiles([r.max_penetration_m for r in accepted]),
        "contact_vertices": _percentiles([float(r.contact_label.sum()) for r in accepted]),
        "net_force_n": _percentiles([float(np.linalg.norm(r.net_force_n)) for r in accepted]),
    }
