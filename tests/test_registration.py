"""Robust similarity registration of a prior to contact points."""

import mne
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from moecare_tasks.sim.subjects import arm_axis_points
from perception.priors import (
    CapsulePrior,
    ElbowArmPrior,
    MeshPrior,
    PlacedPrior,
    SpherePrior,
    similarity_matrix,
)
from perception.registration import RegistrationConfig, fit_elbow, register_arm, register_prior


@pytest.fixture(scope="module")
def head():
    path = f"{mne.__path__[0]}/data/fsaverage/fsaverage-head.fif"
    surf = mne.read_bem_surfaces(path, verbose=False)[0]
    return surf["rr"], surf["tris"]


def _scalp_probes(vertices, faces, n_probes, rng):
    """Contact patches (10 mm radius, 1 mm noise) on the scalp (z > 0 in the head frame)."""
    dense, _ = trimesh.sample.sample_surface(
        trimesh.Trimesh(vertices, faces, process=False), 30000, seed=3
    )
    scalp = dense[dense[:, 2] > 0.0]
    centres = scalp[rng.choice(len(scalp), n_probes, replace=False)]
    patches = [scalp[np.linalg.norm(scalp - c, axis=1) < 0.01][:40] for c in centres]
    points = np.concatenate(patches)
    return points + rng.normal(scale=0.001, size=points.shape)


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_known_similarity_30mm_20deg(head, seed):
    vertices, faces = head
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    rotation = Rotation.from_rotvec(np.deg2rad(20) * axis / np.linalg.norm(axis)).as_matrix()
    offset = rng.normal(size=3)
    nominal = similarity_matrix(np.eye(3), np.array([0.5, 0.1, 0.3]), 1.0)
    T_true = similarity_matrix(
        rotation, nominal[:3, 3] + 0.03 * offset / np.linalg.norm(offset), 1.04
    )
    contacts = _scalp_probes(vertices, faces, 30, rng) @ T_true[:3, :3].T + T_true[:3, 3]
    result = register_prior(MeshPrior(vertices, faces), contacts, nominal)
    T = result.T_base_prior
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    angle = Rotation.from_matrix(T[:3, :3] / scale @ rotation.T).magnitude()
    placed_error = np.linalg.norm(
        (vertices @ T[:3, :3].T + T[:3, 3]) - (vertices @ T_true[:3, :3].T + T_true[:3, 3]), axis=1
    )
    assert np.rad2deg(angle) < 2.0
    assert abs(scale - 1.04) < 0.01
    assert placed_error.mean() < 2.5e-3
    assert result.inlier_fraction > 0.95
    assert result.rms_residual_m < 1.5e-3


def test_robust_to_outlier_contacts(head):
    vertices, faces = head
    rng = np.random.default_rng(7)
    nominal = similarity_matrix(np.eye(3), np.zeros(3), 1.0)
    T_true = similarity_matrix(
        Rotation.from_rotvec([0.0, 0.2, 0.1]).as_matrix(), [0.02, -0.01, 0.015], 1.0
    )
    contacts = _scalp_probes(vertices, faces, 25, rng) @ T_true[:3, :3].T + T_true[:3, 3]
    outliers = contacts[rng.choice(len(contacts), len(contacts) // 10)] + rng.normal(
        scale=0.02, size=(len(contacts) // 10, 3)
    )
    result = register_prior(
        MeshPrior(vertices, faces), np.concatenate([contacts, outliers]), nominal
    )
    error = np.linalg.norm(
        (vertices @ result.T_base_prior[:3, :3].T + result.T_base_prior[:3, 3])
        - (vertices @ T_true[:3, :3].T + T_true[:3, 3]),
        axis=1,
    )
    assert error.mean() < 3e-3


def test_capsule_arm_axis_is_recovered():
    arm = CapsulePrior(
        np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]]), np.array([0.03, 0.04, 0.05])
    )
    T_true = similarity_matrix(
        Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix(), [0.02, 0.03, -0.01], 1.0
    )
    rng = np.random.default_rng(4)
    t = rng.uniform(0.0, 0.48, 2000)
    u = rng.uniform(0, np.pi, 2000)  # the upper half only, as a gown would allow
    radius = np.interp(t, [0, 0.25, 0.5], [0.03, 0.04, 0.05])
    canonical = np.stack([t, radius * np.cos(u), radius * np.sin(u)], 1)
    cap = rng.normal(size=(300, 3))  # and the wrist's end, which pins the slide along the axis
    cap[:, 0] = -np.abs(cap[:, 0])
    cap = 0.03 * cap / np.linalg.norm(cap, axis=1, keepdims=True)
    canonical = np.concatenate([canonical, cap])
    contacts = canonical @ T_true[:3, :3].T + T_true[:3, 3]
    contacts += rng.normal(scale=0.001, size=contacts.shape)
    result = register_prior(arm, contacts, np.eye(4), RegistrationConfig(scale_bounds=(0.9, 1.1)))
    placed = PlacedPrior(arm, result.T_base_prior)
    ends_true = arm.axis_m @ T_true[:3, :3].T + T_true[:3, 3]
    ends = arm.axis_m @ placed.rotation.T * placed.scale + placed.translation_m
    assert np.linalg.norm(ends - ends_true, axis=1).max() < 0.01
    assert np.abs(placed.sdf(contacts)).mean() < 1.5e-3


def test_placed_sphere_is_a_scaled_signed_distance():
    placed = PlacedPrior(
        SpherePrior((0.0, 0.0, 0.0), 0.1), similarity_matrix(np.eye(3), [1.0, 0, 0], 1.2)
    )
    points = np.array([[1.0, 0, 0], [1.12, 0, 0], [1.0, 0.3, 0]])
    assert np.allclose(placed.sdf(points), [-0.12, 0.0, 0.18])
    assert np.allclose(placed.gradient(points[1:]), [[1, 0, 0], [0, 1, 0]])


def test_rejects_reflections_and_too_few_points():
    with pytest.raises(ValueError, match="positive scale"):
        PlacedPrior(SpherePrior((0.0, 0.0, 0.0), 0.1), np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="N >= 3"):
        register_prior(SpherePrior((0.0, 0.0, 0.0), 0.1), np.zeros((2, 3)), np.eye(4))


def _arm_contacts(arm: ElbowArmPrior, T: np.ndarray, n: int, rng, forearm: bool = True):
    """Contacts with 1 mm noise on the upper half of an arm prior (and of its forearm)."""
    segments = [(0, 1)] + ([(1, 2)] if forearm else [])
    points = []
    for a, b in segments:
        start, end = arm.axis_m[a], arm.axis_m[b]
        t = rng.uniform(0.05, 0.95, n)
        u = rng.uniform(0.2, np.pi - 0.2, n)
        radius = arm.radii_m[a] + t * (arm.radii_m[b] - arm.radii_m[a])
        along = (end - start) / np.linalg.norm(end - start)
        side = np.cross([0.0, 0.0, 1.0], along)
        centre = start + t[:, None] * (end - start)
        points.append(
            centre + radius[:, None] * (np.cos(u)[:, None] * side + np.sin(u)[:, None] * [0, 0, 1])
        )
    points = np.concatenate(points)
    points = points @ T[:3, :3].T + T[:3, 3]
    return points + rng.normal(scale=0.001, size=points.shape)


def test_the_elbow_is_bent_to_the_contacts():
    rng = np.random.default_rng(5)
    nominal = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.5)
    T = similarity_matrix(Rotation.from_rotvec([0, 0, 0.2]).as_matrix(), [0.5, 0.0, 0.15], 1.0)
    for true_elbow in (0.05, 0.9, 1.3):
        contacts = _arm_contacts(nominal.with_elbow(true_elbow), T, 150, rng)
        assert fit_elbow(nominal, contacts, T, 0.5) == pytest.approx(true_elbow, abs=0.03)


def test_contacts_on_the_upper_arm_alone_leave_the_elbow_at_the_nominal():
    rng = np.random.default_rng(6)
    nominal = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.5)
    contacts = _arm_contacts(nominal.with_elbow(1.2), np.eye(4), 150, rng, forearm=False)
    assert fit_elbow(nominal, contacts, np.eye(4), 0.5) == pytest.approx(0.5, abs=0.05)


def test_the_arm_prior_bends_like_the_simulated_arm():
    params = {"upper_length_m": 0.3, "forearm_length_m": 0.25, "elbow_flexion_rad": 0.7}
    arm = ElbowArmPrior(0.3, 0.25, (0.05, 0.04, 0.03), 0.7)
    np.testing.assert_allclose(arm.axis_m, np.array(arm_axis_points(params)), atol=1e-12)
    with pytest.raises(ValueError, match="outside elbow_bounds_rad"):
        arm.with_elbow(2.5)


def test_the_surface_model_of_a_bent_arm_follows_its_forearm(one_torch_thread):
    from perception.surface_service import SurfaceService, SurfaceServiceConfig

    rng = np.random.default_rng(7)
    nominal = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.5)
    true = nominal.with_elbow(1.0)
    config = SurfaceServiceConfig(register_from_probes=3, multi_start_at_probes=(3,))
    service = SurfaceService(config, nominal, np.eye(4), lambda p: np.ones(len(p), dtype=bool))
    contacts = _arm_contacts(true, np.eye(4), 60, rng).reshape(2, 6, 10, 3)
    for k in range(6):  # probes alternate between the upper arm and the forearm
        service.update_surface(contacts[k % 2, k], np.array([0.0, 0.0, -1.0]))
    assert service.canonical_prior.elbow_rad == pytest.approx(1.0, abs=0.08)
    wrist_top = true.axis_m[2] + [0.0, 0.0, true.radii_m[2]]
    assert abs(service.posterior_sdf(wrist_top[None])[0]) < 0.005
    assert abs(PlacedPrior(nominal, np.eye(4)).sdf(wrist_top[None])[0]) > 0.05  # unbent: far off


def test_empty_presses_keep_the_arm_off_their_paths():
    rng = np.random.default_rng(8)
    nominal = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.5)
    contacts = _arm_contacts(nominal.with_elbow(1.1), np.eye(4), 150, rng, forearm=False)
    # A press straight down through the middle of the nominal forearm touched nothing.
    middle = 0.6 * nominal.axis_m[2]
    path = middle + np.linspace(0.06, -0.03, 10)[:, None] * [0.0, 0.0, 1.0]
    assert nominal.sdf(path).min() < -0.02  # the nominal arm is in the way
    elbow = fit_elbow(nominal, contacts, np.eye(4), 0.5, outside_m=path)
    margin = RegistrationConfig().outside_margin_m
    assert nominal.with_elbow(elbow).sdf(path).min() > margin - 0.002
    result, bent = register_arm(nominal, contacts, np.eye(4), 0.5, outside_m=path)
    placed = PlacedPrior(bent, result.T_base_prior)
    assert placed.sdf(path).min() > margin - 0.002
    assert np.abs(placed.sdf(contacts)).mean() < 2e-3  # still on the contacts
