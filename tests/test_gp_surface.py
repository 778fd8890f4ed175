"""GP implicit surface: interpolation, reversion to the prior, incremental = refit, fitting."""

import numpy as np
import pytest
import torch

from perception.gp_surface import (
    BlockCholesky,
    GpConfig,
    GpImplicitSurface,
    merge_observations,
    perf_report,
    rbf,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _sphere_prior(points, radius=0.085):
    return np.linalg.norm(points, axis=1) - radius


def _patch(centre_dir, n, rng, radius=0.09, spread=0.15):
    p = np.asarray(centre_dir, dtype=float) + spread * rng.uniform(-1, 1, size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


def _gp(**kw):
    return GpImplicitSurface(GpConfig(device="cpu", **kw))


def test_posterior_interpolates_observations_and_reverts_to_prior_far_away():
    rng = np.random.default_rng(0)
    gp = _gp(noise_std_m=1e-4, length_scale_m=0.03, signal_std_m=0.01)
    points = _patch([0, 0, 1], 60, rng)
    gp.add(points, np.zeros(len(points)), _sphere_prior(points))
    mean, var = gp.predict(points)
    # Observed sdf 0, prior -5 mm... +5 mm: the posterior sdf must be ~0 at the points.
    assert np.abs(_sphere_prior(points) + mean).max() < 5e-4
    assert var.max() < 1e-7
    far = np.array([[0.0, 0.0, -0.09], [0.5, 0.5, 0.5]])
    mean_far, var_far = gp.predict(far)
    assert np.abs(mean_far).max() < 1e-6
    assert np.allclose(var_far, 0.01**2, rtol=1e-6)


def test_block_cholesky_solves_like_dense():
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform(-0.1, 0.1, size=(50, 3)))
    K = rbf(x, x, 0.04, 1e-4) + 1e-6 * torch.eye(50, dtype=torch.float64)
    factor = BlockCholesky()
    for a, b in ((0, 20), (20, 27), (27, 50)):
        factor.append(K[:a, a:b], K[a:b, a:b])
    L = torch.linalg.cholesky(K)
    rhs = torch.as_tensor(rng.normal(size=(50, 4)))
    assert torch.allclose(factor.forward(rhs), torch.linalg.solve_triangular(L, rhs, upper=False))
    assert torch.allclose(factor.backward(rhs), torch.linalg.solve_triangular(L.T, rhs, upper=True))


def test_incremental_update_equals_refit_from_scratch():
    rng = np.random.default_rng(2)
    gp = _gp()
    for direction in ([0, 0, 1], [1, 0, 0.3], [0, -1, 0.2], [-1, 0.5, 0.1]):
        p = _patch(direction, 40, rng) + rng.normal(scale=0.001, size=(40, 3))
        gp.add(p, np.zeros(40), _sphere_prior(p), np.full(40, 0.7))
    query = rng.uniform(-0.12, 0.12, size=(300, 3))
    mean_inc, var_inc = gp.predict(query)
    grad_inc = gp.mean_gradient(query)
    gp.refit()
    mean_ref, var_ref = gp.predict(query)
    assert np.allclose(mean_inc, mean_ref, atol=1e-10)
    assert np.allclose(var_inc, var_ref, atol=1e-12)
    assert np.allclose(grad_inc, gp.mean_gradient(query), atol=1e-8)


def test_new_prior_values_equal_conditioning_from_scratch():
    rng = np.random.default_rng(3)
    points = [_patch(d, 30, rng) for d in ([0, 0, 1], [1, 0, 0])]
    moved = _gp()
    for p in points:
        moved.add(p, np.zeros(30), _sphere_prior(p))
    moved.set_prior_values(_sphere_prior(np.concatenate(points), 0.092))
    fresh = _gp()
    for p in points:
        fresh.add(p, np.zeros(30), _sphere_prior(p, 0.092))
    query = rng.uniform(-0.1, 0.1, size=(100, 3))
    assert np.allclose(moved.predict(query)[0], fresh.predict(query)[0], atol=1e-10)


def test_mean_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    gp = _gp()
    p = _patch([0, 0, 1], 50, rng)
    gp.add(p, np.zeros(50), _sphere_prior(p))
    q = p[:5] + 0.01
    h = 1e-6
    numeric = np.stack(
        [
            (gp.predict(q + h * e, False)[0] - gp.predict(q - h * e, False)[0]) / (2 * h)
            for e in np.eye(3)
        ],
        1,
    )
    assert np.allclose(gp.mean_gradient(q), numeric, atol=1e-5)


def test_hyperparameter_fit_stays_in_bounds_and_finds_the_noise():
    rng = np.random.default_rng(5)
    cfg = dict(length_scale_m=0.07, signal_std_m=0.019, noise_std_m=0.009)
    gp = _gp(**cfg)
    truth = lambda x: 0.004 * np.sin(x[:, 0] / 0.03)  # noqa: E731  a 3 cm-scale residual
    for d in ([0, 0, 1], [1, 0, 0.4], [-1, 0, 0.4], [0, 1, 0.4], [0, -1, 0.4]):
        p = _patch(d, 60, rng)
        gp.add(p, truth(p) + rng.normal(scale=0.002, size=60), np.zeros(60))
    fitted = gp.fit_hyperparameters()
    c = gp.config
    assert (
        c.length_scale_bounds_m[0] - 1e-9
        <= fitted["length_scale_m"]
        <= c.length_scale_bounds_m[1] + 1e-9
    )
    assert c.noise_std_bounds_m[0] - 1e-9 <= fitted["noise_std_m"] <= c.noise_std_bounds_m[1] + 1e-9
    # Noise near the true 2 mm, far below the 9 mm start.
    assert fitted["noise_std_m"] < 0.004


def test_merge_observations_averages_per_voxel():
    points = np.array([[0.0001, 0.0001, 0.0001], [0.0009, 0.0001, 0.0001], [0.01, 0.0, 0.0]])
    merged, values, scale = merge_observations(points, np.array([1.0, 3.0, 5.0]), 0.001, 0.5)
    order = np.argsort(merged[:, 0])
    assert np.allclose(merged[order][0], [0.0005, 0.0001, 0.0001])
    assert np.allclose(values[order], [2.0, 5.0])
    assert np.allclose(scale[order], [1 / np.sqrt(2), 1.0])


def test_perf_report_is_exact_and_complete():
    report = perf_report(n_points=300, n_probes=6, n_candidates=200)
    for key in ("raw_update_ms", "raw_refit_ms", "raw_variance_ms", "merged_update_ms"):
        assert report[key] > 0
    assert report["raw_max_mean_diff_m"] < 1e-9
    assert report["raw_observations"] == 300


def test_bad_device_is_refused():
    with pytest.raises(ValueError, match="'auto', 'cpu' or 'cuda'"):
        GpImplicitSurface(GpConfig(device="tpu"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(6)
    p = _patch([0, 0, 1], 80, rng)
    results = []
    for device in ("cpu", "cuda"):
        gp = GpImplicitSurface(GpConfig(device=device))
        gp.add(p[:40], np.zeros(40), _sphere_prior(p[:40]))
        gp.add(p[40:], np.zeros(40), _sphere_prior(p[40:]))
        results.append(gp.predict(p + 0.01))
    assert np.allclose(results[0][0], results[1][0], atol=1e-10)
    assert np.allclose(results[0][1], results[1][1], atol=1e-12)
