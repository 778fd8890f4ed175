"""Contact estimation end to end: simulated presses -> noisy markers -> ARAP -> the shipped
model's contact points, which must lie near the true contact patch."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks.moe.moe_model import ContactSpec, MoeModel
from moecare_tasks.sim.shapes import Sphere
from perception.arap import ArapShapeEstimator
from perception.contact_model import ContactEstimator, ContactModelConfig

# (sphere centre direction from the pressed point, pressed point) in the MOE frame, m.
PRESSES = [
    (np.array([1.0, 0.0, 0.0]), np.array([0.024, 0.0, 0.065])),  # outer side of finger 1
    (np.array([0.0, 1.0, 0.0]), np.array([-0.015, 0.009, 0.05])),  # back of finger 0
    (np.array([0.0, 0.0, 1.0]), np.array([0.015, 0.0, 0.08])),  # tip of finger 1
]


@pytest.fixture(scope="module")
def chain():
    model = MoeModel()
    anchors = np.flatnonzero(model.rest_surface_m[:, 2] < 1e-6)
    arap = ArapShapeEstimator(
        model.rest_surface_m, model.surface_faces, model.marker_vertex_ids, anchors
    )
    return model, arap, ContactEstimator(ContactModelConfig(device="cpu"))


def _press(model: MoeModel, direction: np.ndarray, point: np.ndarray, depth_m: float):
    radius = 0.03
    pose = np.eye(4)
    pose[:3, 3] = point + direction * (radius + model.params.contact_onset_m - depth_m)
    return model.solve(np.zeros(4), ContactSpec(Sphere(pose=pose, radius_m=radius)))


def test_predicted_points_lie_near_the_true_contact_patch(chain):
    """On the pressed finger, and a median distance to the patch within 12 mm (a loose bound:
    the shipped model's held-out figures are in perception/models/contact_dgcnn.json)."""
    model, arap, estimator = chain
    rng = np.random.default_rng(0)
    free = model.solve(np.zeros(4)).surface_m
    distances = []
    for depth in (0.006, 0.010):
        for direction, point in PRESSES:
            truth = _press(model, direction, point, depth)
            assert truth.contact_label.any()
            markers = truth.marker_m + rng.normal(0.0, 3e-4, truth.marker_m.shape)
            markers[rng.integers(len(markers))] = np.nan  # one marker missing
            arap.reset(free)
            fitted = arap.fit(markers, rest_vertices_m=free, iterations=40)
            estimate = estimator.estimate_contact(fitted, free, approach_moe=direction)
            assert estimate.force_moe_n.shape == (3,)
            points = estimate.points_moe_m
            assert len(points) >= 1  # min_points: the shape is known to be in contact
            pressed = model.finger_of_vertex[truth.contact_label][0]
            on_finger = np.sign(points[:, 0]) == (1 if pressed == 1 else -1)
            assert on_finger.mean() > 0.5, (point, points)
            patch = truth.surface_m[truth.contact_label]
            d = np.linalg.norm(points[:, None] - patch[None], axis=2).min(axis=1)
            distances.append(float(np.median(d)))
    assert np.median(distances) < 0.012, distances


def test_estimator_checks_its_input(chain):
    _, _, estimator = chain
    with pytest.raises(ValueError, match="must be"):
        estimator.estimate(np.zeros((10, 3)), np.zeros((10, 3)))
    V = estimator.n_vertices
    with pytest.raises(ValueError, match="approach_moe must be"):
        estimator.estimate_batch(np.zeros((2, V, 3)), np.zeros((2, V, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="non-zero 3-vector"):
        ContactModelConfig(approach_moe=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="no contact checkpoint"):
        ContactEstimator(ContactModelConfig(checkpoint="/nonexistent/model.pt"))


@pytest.mark.slow
def test_bench_rows_have_the_table_columns():
    from moecare_tasks.benches.contact import (
        ContactBenchConfig,
        format_table,
        goals,
        run_contact_bench,
    )

    rows = run_contact_bench(ContactBenchConfig(conditions=(1, 0, 1)))
    assert [(r["subject"], r["method"]) for r in rows] == [
        (subject, method)
        for subject in ("bald", "arm")
        for method in ("ours", "baseline", "extreme")
    ]
    for r in rows:
        assert r["conditions"] == 1
        if r["points"]:
            assert r["max_cd_mm"] >= r["avg_cd_mm"] >= 0.0
    assert "avg CD" in format_table(rows)
    assert set(goals(rows)) == {
        "avg_cd_30pct_below_paper",
        "avg_cd_below_baseline",
        "ms_per_shape_le_50",
    }


@pytest.mark.slow
def test_training_runs_on_a_tiny_dataset(tmp_path):
    from moecare_tasks.sim.dataset import generate_dataset
    from moecare_tasks.training.contact import TrainConfig, train_contact
    from perception.dgcnn import DgcnnConfig

    generate_dataset(24, tmp_path / "data", shard_size=12, seed=3)
    out = tmp_path / "model.pt"
    config = TrainConfig(network=DgcnnConfig(n_points=64, k=8), epochs=2, threads=1)
    metrics = train_contact(tmp_path / "data", out, config, progress=lambda line: None)
    for suffix in (".json", "_curve.json", "_curve.png", "_knn.npz"):
        assert out.with_name(out.stem + suffix).is_file()
    assert metrics["epochs_run"] == 2 and 0.0 <= metrics["held_out_iou"] <= 1.0
    estimator = ContactEstimator(ContactModelConfig(checkpoint=str(out)))
    assert estimator.n_vertices == len(MoeModel().rest_surface_m)
