"""The MOE-Care perception pipeline as the app wires it: free shapes, contacts, task region,
evaluation, and (slow) one probe through the whole chain on the simulated rig."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moecare_tasks.config import load_config
from moecare_tasks.evaluation import evaluate
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.perception_setup import FreeShapes, make_moecare_perception
from moecare_tasks.runner import Session
from moecare_tasks.sim.settings import SubjectConfig
from moecare_tasks.sim.subjects import build_subject
from perception.service import FingerShape, Reconstruction
from perception.tip_contact import TipContactEstimator
from skills.poses import gravity_in


def _two_straight_fingers() -> tuple[np.ndarray, np.ndarray]:
    """(finger of each vertex, free shape): two 80 mm lines of 50 vertices, 30 mm apart."""
    finger = np.repeat([0, 1], 50)
    free = np.zeros((100, 3))
    free[:, 2] = np.tile(np.linspace(0.0, 0.08, 50), 2)
    free[:50, 0], free[50:, 0] = -0.015, 0.015
    return finger, free


def test_tip_contacts_come_from_the_deflected_finger_only():
    finger, free = _two_straight_fingers()
    fitted = free.copy()
    fitted[40:50, 0] += 0.004  # finger 0's tip pushed sideways by 4 mm
    estimate = TipContactEstimator(finger)(fitted, free)
    assert len(estimate.points_moe_m) >= 1
    assert np.all(estimate.points_moe_m[:, 0] < 0), "points from the undeflected finger"
    assert np.all(estimate.points_moe_m[:, 2] >= 0.08 - 0.0015)
    assert len(TipContactEstimator(finger)(free, free).points_moe_m) == 0


def test_tip_contacts_lead_along_the_approach_direction():
    finger, free = _two_straight_fingers()
    fitted = free.copy()
    fitted[:50, 1] += np.linspace(0.0, 0.003, 50)  # finger 0 bent toward +y
    sideways = TipContactEstimator(finger).mask(fitted, free, approach_moe=np.array([0, 2.0, 0]))
    along = TipContactEstimator(finger).mask(fitted, free)
    reach = fitted[:, 1]
    assert sideways.any() and np.all(reach[sideways] >= reach[:50].max() - 0.0015)
    assert np.all(finger[sideways] == 0)
    assert np.all(fitted[along, 2] >= 0.08 - 0.0015)  # default: along the fingers, +z
    everywhere = TipContactEstimator(finger).mask(free, free, min_deflection_m=0.0)
    assert set(finger[everywhere]) == {0, 1}


def test_free_shapes_follow_gravity_in_the_moe_frame():
    shapes = FreeShapes(MoeModel())
    down = shapes(np.zeros(4), np.array([0.0, 0.0, 9.81]))
    sideways = shapes(np.zeros(4), np.array([9.81, 0.0, 0.0]))
    sag_mm = 1e3 * np.linalg.norm(sideways - down, axis=1).max()
    assert sag_mm > 1.0, "a sideways wrist must sag the soft fingers"
    assert shapes(np.zeros(4), np.array([0.0, 0.0, 9.81])) is down  # cached
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # fingers (z) pointing down
    np.testing.assert_allclose(gravity_in(T), [0.0, 0.0, 9.81])


def test_the_trained_contact_network_plugs_into_the_pipeline():
    config = load_config(None, {"perception.contact": "dgcnn"})
    pipeline = make_moecare_perception(config)
    rest = pipeline.template.rest_vertices_m
    estimate = pipeline.contact(rest, rest)
    assert estimate.points_moe_m.ndim == 2 and estimate.points_moe_m.shape[1] == 3
    assert estimate.force_moe_n is not None and estimate.force_moe_n.shape == (3,)


def test_the_deformation_force_is_tared_at_the_free_shape():
    """The network's force for an undeflected shape is its zero, taken off every estimate."""
    config = load_config(None, {"perception.contact": "dgcnn"})
    pipeline = make_moecare_perception(config)
    free = pipeline.free_shape(np.zeros(4), np.array([0.0, 0.0, 9.81]))
    raw = pipeline.contact(free, free).force_moe_n
    pipeline.reset_tracking(np.zeros(4), np.array([0.0, 0.0, 9.81]))
    shape = FingerShape(free, pipeline.template.faces, 0.0)
    tared = pipeline.estimate_contact(shape).force_moe_n
    np.testing.assert_allclose(tared, 0.0, atol=1e-9)
    bent = free.copy()
    bent[pipeline.template.rest_vertices_m[:, 2] > 0.06] += [0.0, 0.004, 0.0]
    deflected = pipeline.contact(bent, free).force_moe_n
    np.testing.assert_allclose(
        pipeline.estimate_contact(FingerShape(bent, pipeline.template.faces, 0.004)).force_moe_n,
        deflected - raw,
    )


def test_task_region_is_the_scalp_and_follows_the_prior():
    config = load_config()
    pipeline = make_moecare_perception(config)
    region, T = pipeline.surface.region, config.subject.pose.matrix()
    top = T[:3, 3] + np.array([0.0, 0.0, 0.09])
    chin = T[:3, 3] + np.array([0.08, 0.0, -0.10])
    assert region(np.array([top, chin])).tolist() == [True, False]


def test_evaluation_of_the_true_surface_is_near_zero():
    subject = build_subject(SubjectConfig(n_hair_strands=0))
    truth = subject.ground_truth.surface_base()
    perfect = Reconstruction(np.asarray(truth.vertices), np.asarray(truth.faces), True)
    figures = evaluate(subject.ground_truth, perfect, np.asarray(truth.vertices[:10]))
    assert figures["chamfer_mean_mm"] < 0.5 and figures["chamfer_scalp_mean_mm"] < 0.5
    assert figures["contact_to_surface_max_mm"] < 1e-3


@pytest.mark.slow
def test_one_probe_through_the_whole_chain_on_the_simulated_head(tmp_path):
    assignments = ["n_probes=2", "min_contacts=2", "max_strokes=1"]
    session = Session("haircare", None, assignments, tmp_path / "run", None)
    outcome = session.run()
    metrics = json.loads((outcome.folder / "metrics.json").read_text())
    assert outcome.status == "success" and metrics["n_probes_failed"] == 0
    assert metrics["contact_to_surface_mean_mm"] < 8.0  # hair layer 5 mm + fit error
    # The presses stay under 3 N. (The run's max_force_n also takes the stroke's deformation
    # estimate, which reads high while the hair drags the fingers: skills/force.py.)
    assert all(p["max_force_n"] < 3.0 for p in metrics["probes"])
    assert metrics["n_strokes"] == 1
    assert (outcome.folder / "surface_error.png").stat().st_size > 0
    # Pipelined (the default config): perception runs beside the rig's steps.
    split = metrics["wall_split_s"]
    assert split["background_work"] > 0 and split["rig_steps"] > 0
    with np.load(outcome.folder / "trajectory.npz", allow_pickle=False) as data:
        trajectory = {name: data[name] for name in data.files}
    n_rows = len(trajectory["t_s"])
    assert trajectory["fingertips_true_base_m"].shape == (n_rows, 2, 3)
    assert trajectory["force_true_n"].shape == (n_rows, 3)
    assert trajectory["force_true_normal_n"].shape == (n_rows, 3)
    pressing = trajectory["phase"] == "press"
    assert pressing.any() and np.isfinite(trajectory["force_deformation_n"][pressing]).any()
    # the fitted fingertips follow the true ones (shape fit, one frame of lag)
    gap = trajectory["fingertips_base_m"][pressing] - trajectory["fingertips_true_base_m"][pressing]
    assert np.nanmedian(np.linalg.norm(gap, axis=2)) < 0.003
    assert np.linalg.norm(trajectory["force_true_n"], axis=1).max() < 3.0  # stroke included
    normal = np.linalg.norm(trajectory["force_true_normal_n"][pressing], axis=1)
    assert 0.0 < normal.max() < 3.0
