"""The contact dataset: format, determinism, resumption, rejection counts; and the bench."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter

import numpy as np
import pytest

from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.newton import NewtonParams
from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.sim import dataset, press_sampler, shapes
from moecare_tasks.sim.bench import bench
from moecare_tasks.sim.dataset import DatasetParams, generate_dataset, shard_path
from moecare_tasks.sim.press_sampler import PressSampler

SMALL = DatasetParams(
    model=MoeParams(
        finger=FingerParams(
            coarse_cells_across=2, coarse_cells_along=6, fine_cells_across=4, fine_cells_along=12
        )
    ),
    max_tendon_m=0.002,
    press_depth_m=(0.002, 0.005),
    press_step_m=0.0025,
    # Primitives only: fast, and independent of the subjects module.
    object_weights=(1.0, 1.0, 1.0, 1.0, 0.0, 0.0),
)


def _load(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_shards_hold_documented_arrays_and_consistent_labels(tmp_path):
    lines = []
    report = generate_dataset(
        7, tmp_path, seed=3, shard_size=4, progress=lines.append, params=SMALL
    )
    assert report.n_shards == 2 and report.shards_written == 2 and report.shards_kept == 0
    assert lines and "7 samples" in lines[0]
    a = _load(shard_path(tmp_path, 0))
    b = _load(shard_path(tmp_path, 1))
    assert len(a["surface_m"]) == 4 and len(b["surface_m"]) == 3
    S, V = a["contact_label"].shape
    assert a["surface_m"].shape == (S, V, 3) and a["contact_force_n"].shape == (S, V, 3)
    assert a["marker_m"].shape == (S, 14, 3) and a["tendon_displacement_m"].shape == (S, 4)
    assert a["T_moe_object"].shape == (S, 4, 4) and a["object_params"].shape == (S, 8)
    assert a["free_surface_m"].shape[1:] == (V, 3)
    assert a["press_index"].max() < len(a["free_surface_m"])
    kinds = set(a["object_kinds"][a["object_kind"]]) | set(b["object_kinds"][b["object_kind"]])
    assert kinds <= {"sphere", "ellipsoid", "capsule", "box"}
    tol = SMALL.model.label_tolerance_m
    for shard in (a, b):
        assert shard["contact_label"].any(axis=1).all()  # contact is required
        expected = shard["surface_distance_m"] <= shard["layer_thickness_m"][:, None] + tol + 1e-7
        np.testing.assert_array_equal(shard["contact_label"], expected)
        assert np.all(shard["max_penetration_m"] <= SMALL.max_penetration_m)
        np.testing.assert_allclose(
            shard["marker_m"], shard["surface_m"][:, shard["marker_vertex_ids"]], atol=0
        )
    manifest = json.loads(report.manifest.read_text())
    assert manifest["n_samples"] == 7 and manifest["shards"] == [
        "shard_00000.npz",
        "shard_00001.npz",
    ]
    assert set(manifest["rejected"]) == set(dataset.REJECTION_REASONS)
    assert manifest["rejected"] == report.rejected


def test_dataset_is_deterministic_per_seed(tmp_path):
    generate_dataset(4, tmp_path / "a", seed=5, shard_size=4, params=SMALL)
    generate_dataset(4, tmp_path / "b", seed=5, shard_size=4, params=SMALL)
    generate_dataset(4, tmp_path / "c", seed=6, shard_size=4, params=SMALL)
    a, b, c = (_load(shard_path(tmp_path / d, 0)) for d in "abc")
    for key in ("surface_m", "contact_label", "T_moe_object", "tendon_displacement_m"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["tendon_displacement_m"], c["tendon_displacement_m"])


def test_dataset_resumes_after_an_interruption(tmp_path, monkeypatch):
    real = dataset.make_shard

    def interrupted(task, tick):
        if task.index == 1:
            raise KeyboardInterrupt
        return real(task, tick)

    monkeypatch.setattr(dataset, "make_shard", interrupted)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(8, tmp_path, seed=1, shard_size=4, params=SMALL)
    assert shard_path(tmp_path, 0).exists() and not shard_path(tmp_path, 1).exists()
    first = _load(shard_path(tmp_path, 0))
    monkeypatch.setattr(dataset, "make_shard", real)
    report = generate_dataset(8, tmp_path, seed=1, shard_size=4, params=SMALL)
    assert report.shards_kept == 1 and report.shards_written == 1
    np.testing.assert_array_equal(_load(shard_path(tmp_path, 0))["surface_m"], first["surface_m"])
    assert not list(tmp_path.glob(".*tmp"))
    # Same shards, other settings: refused rather than mixed.
    with pytest.raises(ValueError, match="other settings"):
        generate_dataset(8, tmp_path, seed=2, shard_size=4, params=SMALL)


def _presses_with(n: int = 4, **changes) -> tuple[list, Counter]:
    """Samples and rejection counts of n presses with changed dataset parameters."""
    params = DatasetParams(**{**SMALL.__dict__, **changes})
    sampler = PressSampler(MoeModel(params.model), params)
    rng = np.random.default_rng(0)
    samples, rejected = [], Counter()
    for _ in range(n):
        press = sampler.press(rng)
        samples += press.samples
        rejected.update(press.rejected)
    return samples, rejected


def test_rejections_are_counted_by_reason():
    # A wrist box swallowing the fingers: every press hits it.
    samples, rejected = _presses_with(
        wrist_half_extents_m=(0.2, 0.2, 0.2), wrist_centre_m=(0.0, 0.0, 0.0)
    )
    assert samples == [] and rejected["hits_wrist"] >= 4
    # No penetration allowed at all: every solved sample is rejected for it.
    samples, rejected = _presses_with(max_penetration_m=-1.0)
    assert samples == [] and rejected["penetration"] >= 1
    # One Newton iteration is never enough from rest.
    stiff = MoeParams(finger=SMALL.model.finger, newton=NewtonParams(max_iterations=1))
    samples, rejected = _presses_with(model=stiff)
    assert samples == [] and rejected["no_convergence"] >= 4
    samples, _ = _presses_with()
    assert samples and all(r.contact_label.any() for r, _ in samples)


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="n >= 1"):
        generate_dataset(0, tmp_path)
    with pytest.raises(ValueError, match="object_weights"):
        DatasetParams(object_weights=(1.0,))


def test_bench_reports_rate_and_solve_statistics():
    result = bench(n_samples=3, seed=0, params=SMALL)
    assert result["samples"] == 3 and result["samples_per_s"] > 0
    for key in ("iterations", "residual_n", "max_penetration_m"):
        assert set(result[key]) == {"p50", "p95", "max"}
    assert result["max_penetration_m"]["max"] < 0.0005
    assert 0.0 <= result["fingers_touching"] <= 1.0


def test_presses_with_the_fingers_bent_together_keep_them_apart(tmp_path):
    """Tendons up to 6 mm bend the fingers into each other in some presses; no stored sample
    has one finger's surface inside the other's (measured on the shard's own meshes)."""
    import open3d as o3d

    params = dataclasses.replace(SMALL, max_tendon_m=0.006)
    generate_dataset(16, tmp_path, seed=5, shard_size=16, params=params)
    shard = _load(shard_path(tmp_path, 0))
    nv = int(np.sum(shard["finger_of_vertex"] == 0))
    faces = shard["faces"][: len(shard["faces"]) // 2].astype(np.uint32)
    gaps = []
    for surface in shard["surface_m"]:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(surface[nv:]), o3d.core.Tensor(faces))
        query = o3d.core.Tensor(surface[:nv].astype(np.float32))
        gaps.append(scene.compute_signed_distance(query, nsamples=3).numpy().min())
    gaps = np.asarray(gaps)
    assert np.sum(gaps < 0.0005) >= 2, gaps  # the fingers touch in some samples
    assert gaps.min() > -5e-5, gaps


def test_training_reads_the_approach_as_the_press_direction_reversed(tmp_path):
    """The fingers move against the object's press direction: the labelled contacts lead along
    the approach the network is given."""
    from moecare_tasks.training.contact import load_contact_data

    generate_dataset(12, tmp_path / "data", shard_size=12, seed=3)
    data = load_contact_data(tmp_path / "data", use_arap_inputs=False)
    with np.load(tmp_path / "data" / "shard_00000.npz") as shard:
        np.testing.assert_allclose(data.approach, -shard["press_direction"])
    leads = []
    for x, a, y in zip(data.vertices_m, data.approach, data.label, strict=True):
        reach = x @ a
        leads.append(np.mean(reach[y] > np.median(reach)))
    assert np.mean(leads) > 0.9, leads


def test_friction_leaves_the_presses_and_their_first_touch_alone(tmp_path):
    """The friction coefficient is drawn apart from the press stream: the same presses come out,
    identical at each press's first step (no anchors yet) and dragged after it."""
    shards = {}
    for mu in (0.0, 0.8):
        params = dataclasses.replace(SMALL, friction_coefficient=(mu, mu), press_step_m=0.0015)
        generate_dataset(10, tmp_path / str(mu), seed=3, shard_size=10, params=params)
        shards[mu] = _load(shard_path(tmp_path / str(mu), 0))
    plain, rough = shards[0.0], shards[0.8]
    np.testing.assert_array_equal(plain["object_seed"], rough["object_seed"])
    np.testing.assert_allclose(rough["friction_coefficient"], 0.8)
    first = np.r_[True, np.diff(plain["press_index"]) != 0]
    assert first.sum() < len(first)  # some presses have later steps
    np.testing.assert_allclose(rough["surface_m"][first], plain["surface_m"][first], atol=1e-9)
    moved = np.abs(rough["surface_m"][~first] - plain["surface_m"][~first]).max(axis=(1, 2))
    assert moved.max() > 1e-5


def _first_touch_on_every_vertex(local, T, centre, direction, surface, layer):
    """The search without the pruning: bisection on all vertices (the reference)."""

    def clear(back):
        T_try = T.copy()
        T_try[:3, 3] = centre - direction * back
        return np.min(local.moved(T_try)(surface)[0]) >= layer - 1e-7

    lo, hi = 0.0, 0.002
    while not clear(hi):
        lo, hi = hi, 2.0 * hi
    while hi - lo > press_sampler.TOUCH_TOLERANCE_M:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clear(mid) else (mid, hi)
    return centre - direction * hi


@pytest.mark.parametrize(
    "local",
    [
        shapes.Sphere(radius_m=0.03),
        shapes.Box(half_extents_m=(0.05, 0.01, 0.03)),
        shapes.Ellipsoid(radii_m=(0.08, 0.01, 0.02)),  # approximate: checked on every vertex
    ],
)
def test_the_first_touch_looks_only_where_it_can_touch_and_finds_the_same_place(local):
    model = MoeModel(MoeParams())
    surface = model.solve(np.array([0.004, -0.002, 0.0, 0.003])).surface_m
    rng = np.random.default_rng(3)
    for layer in (0.0, 0.004):
        T = np.eye(4)
        T[:3, :3] = press_sampler._random_rotation(rng)
        direction = np.array([1.0, 0.2, -0.1]) / np.linalg.norm([1.0, 0.2, -0.1])
        centre = surface[200] + 0.01 * direction  # the object deep in the finger
        found = press_sampler._first_touch(local, T, centre, direction, surface, layer)
        reference = _first_touch_on_every_vertex(local, T, centre, direction, surface, layer)
        np.testing.assert_allclose(found, reference, atol=2 * press_sampler.TOUCH_TOLERANCE_M)
        T[:3, 3] = found
        assert np.min(local.moved(T)(surface)[0]) >= layer - 1e-7  # clear where it stops
        T[:3, 3] = found + 2 * press_sampler.TOUCH_TOLERANCE_M * direction
        assert np.min(local.moved(T)(surface)[0]) < layer  # and touching just past it


def test_the_wrist_check_after_the_first_depth_looks_only_at_the_points_the_object_nears():
    wrist = press_sampler._wrist_points(DatasetParams())
    direction = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    for local in (shapes.Sphere(radius_m=0.02), shapes.Ellipsoid(radii_m=(0.03, 0.01, 0.02))):
        check = press_sampler._WristCheck(wrist, local.exact_outside)
        answers = []
        for depth in np.arange(0.0, 0.06, 0.0015):
            T = np.eye(4)
            T[:3, 3] = np.array([0.0, 0.0, 0.045]) + direction * depth  # towards the wrist
            sdf = local.moved(T)
            direct = bool(np.min(sdf(wrist)[0]) < 0.0)
            assert check.reached(sdf, depth) == direct
            answers.append(direct)
        assert not answers[0] and answers[-1]  # it starts clear and ends inside
