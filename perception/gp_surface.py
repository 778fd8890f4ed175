"""Gaussian-process implicit surface on the residual from a prior signed distance field.

The field is sdf(x) = prior(x) + f(x) with f ~ GP(0, s_f^2 exp(-|x - x'|^2 / (2 l^2))).
Observations are signed distances at points (0 at contacts, +d at free-space points d along
the approach) with Gaussian noise; the GP is fitted to the residual `value - prior(x)`, so the
posterior reverts to the prior far from the data. Torch, float64, on CPU or CUDA.

The Cholesky factor of the noisy kernel matrix is kept as block rows (one per probe): adding a
probe costs one blockwise forward solve and a small Cholesky, never a refactorisation. A new
prior (re-registration) changes only the targets, so it costs two triangular solves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import minimize

DTYPE = torch.float64


@dataclass(frozen=True)
class GpConfig:
    """Kernel, noise and fitting settings (lengths in metres).

    Attributes:
        length_scale_m: RBF length scale before any fit.
        signal_std_m: prior standard deviation of the residual field.
        noise_std_m: contact observation noise standard deviation.
        length_scale_bounds_m: allowed length scale range for the marginal-likelihood fit;
            bounded because zero-valued contacts alone favour a flat, huge-scale field.
        signal_std_bounds_m: allowed signal standard deviation range.
        noise_std_bounds_m: allowed noise standard deviation range.
        fit_max_points: observations (random subset) used by the marginal-likelihood fit.
        fit_iterations: L-BFGS-B iterations of that fit.
        device: 'auto' (CUDA when available), 'cpu' or 'cuda'.
        query_batch: query points per batch in prediction (memory bound).
    """

    length_scale_m: float = 0.04
    signal_std_m: float = 0.01
    noise_std_m: float = 0.002
    length_scale_bounds_m: tuple[float, float] = (0.035, 0.08)
    signal_std_bounds_m: tuple[float, float] = (0.002, 0.02)
    noise_std_bounds_m: tuple[float, float] = (0.0015, 0.01)
    fit_max_points: int = 400
    fit_iterations: int = 60
    device: str = "auto"
    query_batch: int = 2048


def pick_device(name: str) -> torch.device:
    """'auto' gives CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for but torch sees no CUDA device")
    return torch.device(name)


def rbf(
    a: torch.Tensor, b: torch.Tensor, length_scale: torch.Tensor | float, signal_var
) -> torch.Tensor:
    """RBF kernel matrix between (N, 3) and (M, 3) points."""
    if isinstance(length_scale, torch.Tensor) and length_scale.requires_grad:
        sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
        return signal_var * torch.exp(-0.5 * sq.clamp_min(0.0) / length_scale**2)
    # In place: this is the hot loop of grid evaluation.
    inv = 1.0 / float(length_scale) ** 2
    out = a @ b.T
    out.mul_(inv)
    out.sub_(0.5 * inv * (a * a).sum(1)[:, None]).sub_(0.5 * inv * (b * b).sum(1)[None, :])
    return out.clamp_max_(0.0).exp_().mul_(float(signal_var))


def _cholesky(matrix: torch.Tensor) -> torch.Tensor:
    """Cholesky factor, adding jitter if the matrix is numerically indefinite."""
    factor, info = torch.linalg.cholesky_ex(matrix)
    jitter = 1e-12 * float(matrix.diagonal().mean())
    while int(info) != 0:
        eye = torch.eye(len(matrix), dtype=matrix.dtype, device=matrix.device)
        factor, info = torch.linalg.cholesky_ex(matrix + jitter * eye)
        jitter *= 10.0
        if jitter > 1e-2 * float(matrix.diagonal().mean()):
            raise ValueError("kernel matrix is not positive definite; check for duplicate points")
    return factor


class BlockCholesky:
    """A lower Cholesky factor stored as block rows [R_j | D_j], all contiguous."""

    def __init__(self) -> None:
        self.rows: list[torch.Tensor] = []
        self.diags: list[torch.Tensor] = []
        self.offsets: list[int] = [0]

    @property
    def size(self) -> int:
        return self.offsets[-1]

    def forward(self, rhs: torch.Tensor) -> torch.Tensor:
        """Solve L X = rhs for an (n, m) right-hand side."""
        out = torch.empty_like(rhs)
        for j, (row, diag) in enumerate(zip(self.rows, self.diags, strict=True)):
            a, b = self.offsets[j], self.offsets[j + 1]
            block = rhs[a:b] - row @ out[:a] if a else rhs[a:b]
            out[a:b] = torch.linalg.solve_triangular(diag, block, upper=False)
        return out

    def backward(self, rhs: torch.Tensor) -> torch.Tensor:
        """Solve L^T X = rhs for an (n, m) right-hand side."""
        out = torch.empty_like(rhs)
        acc = torch.zeros_like(rhs)
        for j in range(len(self.rows) - 1, -1, -1):
            a, b = self.offsets[j], self.offsets[j + 1]
            out[a:b] = torch.linalg.solve_triangular(
                self.diags[j].T, rhs[a:b] - acc[a:b], upper=True
            )
            if a:
                acc[:a] += self.rows[j].T @ out[a:b]
        return out

    def append(self, cross: torch.Tensor, block: torch.Tensor) -> None:
        """Extend the factor of K to that of [[K, cross], [cross^T, block]]."""
        row = self.forward(cross).T.contiguous() if self.size else cross.new_zeros((len(block), 0))
        self.rows.append(row)
        self.diags.append(_cholesky(block - row @ row.T))
        self.offsets.append(self.size + len(block))


def merge_observations(
    points_m: np.ndarray, values_m: np.ndarray, voxel_m: float, min_noise_scale: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average observations that share a voxel (much smaller than the length scale).

    The mean of c observations has noise scaled by 1/sqrt(c), floored at `min_noise_scale`
    because the errors of one probe's contacts are correlated.

    Returns:
        points (M, 3), values (M,), noise scale (M,) (multiplies the GP noise std).
    """
    points = np.asarray(points_m, dtype=np.float64)
    values = np.asarray(values_m, dtype=np.float64)
    if voxel_m <= 0:
        return points, values, np.ones(len(points))
    _, inverse, counts = np.unique(
        np.floor(points / voxel_m).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    inverse = inverse.ravel()
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, points)
    merged_values = np.bincount(inverse, weights=values, minlength=len(counts))
    scale = np.maximum(1.0 / np.sqrt(counts), min_noise_scale)
    return merged / counts[:, None], merged_values / counts, scale


class GpImplicitSurface:
    """The GP residual field with incremental conditioning (see the module docstring)."""

    def __init__(self, config: GpConfig = GpConfig()) -> None:
        self.config = config
        self.device = pick_device(config.device)
        self.length_scale_m = config.length_scale_m
        self.signal_std_m = config.signal_std_m
        self.noise_std_m = config.noise_std_m
        empty = torch.zeros(0, dtype=DTYPE, device=self.device)
        self._points = empty.reshape(0, 3)
        self._values = empty
        self._prior = empty
        self._noise_scale = empty
        self._factor = BlockCholesky()
        self._z = empty
        self._alpha = empty

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float64), dtype=DTYPE, device=self.device)

    @property
    def n_points(self) -> int:
        return len(self._points)

    @property
    def points_m(self) -> np.ndarray:
        return self._points.cpu().numpy()

    def _noise_var(self, scale: torch.Tensor) -> torch.Tensor:
        return (self.noise_std_m * scale) ** 2

    def _kernel(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return rbf(a, b, self.length_scale_m, self.signal_std_m**2)

    def add(
        self,
        points_m: np.ndarray,
        values_m: np.ndarray,
        prior_values_m: np.ndarray,
        noise_scale: np.ndarray | None = None,
    ) -> None:
        """Condition on new observations (a rank-k block update of the factor).

        Args:
            points_m: (k, 3) observation points.
            values_m: (k,) observed signed distance (0 on the surface).
            prior_values_m: (k,) prior signed distance there.
            noise_scale: (k,) multiplier of the noise std per point (default 1).
        """
        points = self._tensor(points_m).reshape(-1, 3)
        k = len(points)
        values = self._tensor(values_m).reshape(k)
        prior = self._tensor(prior_values_m).reshape(k)
        scale = self._tensor(np.ones(k) if noise_scale is None else noise_scale).reshape(k)
        if k == 0:
            return
        block = self._kernel(points, points) + torch.diag(self._noise_var(scale))
        self._factor.append(self._kernel(self._points, points), block)
        target = values - prior
        row, diag = self._factor.rows[-1], self._factor.diags[-1]
        z_new = target - row @ self._z if self.n_points else target
        z_new = torch.linalg.solve_triangular(diag, z_new[:, None], upper=False)[:, 0]
        self._points = torch.cat([self._points, points])
        self._values = torch.cat([self._values, values])
        self._prior = torch.cat([self._prior, prior])
        self._noise_scale = torch.cat([self._noise_scale, scale])
        self._z = torch.cat([self._z, z_new])
        self._alpha = self._factor.backward(self._z[:, None])[:, 0]

    def set_prior_values(self, prior_values_m: np.ndarray) -> None:
        """Replace the prior at all observation points (after re-registration): O(n^2)."""
        prior = self._tensor(prior_values_m).reshape(self.n_points)
        self._prior = prior
        self._z = self._factor.forward((self._values - prior)[:, None])[:, 0]
        self._alpha = self._factor.backward(self._z[:, None])[:, 0]

    def refit(self) -> None:
        """Refactor from scratch with one dense Cholesky (after a hyperparameter change)."""
        K = self._kernel(self._points, self._points) + torch.diag(
            self._noise_var(self._noise_scale)
        )
        self._factor = BlockCholesky()
        if self.n_points:
            self._factor.rows.append(K.new_zeros((self.n_points, 0)))
            self._factor.diags.append(_cholesky(K))
            self._factor.offsets.append(self.n_points)
        self._z = self._factor.forward((self._values - self._prior)[:, None])[:, 0]
        self._alpha = self._factor.backward(self._z[:, None])[:, 0]

    def predict(
        self, query_m: np.ndarray, with_variance: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Posterior mean residual (m) and variance (m^2) at (M, 3) query points."""
        query = self._tensor(query_m).reshape(-1, 3)
        means, variances = [], []
        for start in range(0, len(query), self.config.query_batch):
            q = query[start : start + self.config.query_batch]
            Kq = self._kernel(self._points, q)
            means.append(Kq.T @ self._alpha)
            if with_variance:
                v = self._factor.forward(Kq) if self.n_points else Kq
                variances.append((self.signal_std_m**2 - (v * v).sum(0)).clamp_min(0.0))
        mean = torch.cat(means).cpu().numpy() if means else np.zeros(0)
        var = (
            (torch.cat(variances).cpu().numpy() if variances else np.zeros(0))
            if with_variance
            else None
        )
        return mean, var

    def mean_and_gradient(self, query_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean residual (M,) in m and its gradient (M, 3) at (M, 3) query points."""
        query = self._tensor(query_m).reshape(-1, 3)
        means, grads = [], []
        for start in range(0, len(query), self.config.query_batch):
            q = query[start : start + self.config.query_batch]
            weights = self._kernel(q, self._points) * self._alpha[None, :]
            total = weights.sum(1)
            means.append(total)
            grads.append((weights @ self._points - total[:, None] * q) / self.length_scale_m**2)
        if not means:
            return np.zeros(0), np.zeros((0, 3))
        return torch.cat(means).cpu().numpy(), torch.cat(grads).cpu().numpy()

    def mean_gradient(self, query_m: np.ndarray) -> np.ndarray:
        """(M, 3) gradient of the posterior mean residual (dimensionless)."""
        return self.mean_and_gradient(query_m)[1]

    def fit_hyperparameters(self, seed: int = 0) -> dict[str, float]:
        """Maximise the marginal likelihood of the residuals within the configured bounds.

        Uses a random subset of `fit_max_points` observations, then refactors exactly.

        Returns:
            the chosen length_scale_m, signal_std_m, noise_std_m and the subset's nll.
        """
        cfg = self.config
        n = self.n_points
        if n < 3:
            raise ValueError(f"need at least 3 observations to fit hyperparameters, have {n}")
        pick = torch.as_tensor(
            np.sort(np.random.default_rng(seed).permutation(n)[: cfg.fit_max_points]),
            device=self.device,
        )
        X, y, s = self._points[pick], (self._values - self._prior)[pick], self._noise_scale[pick]

        def nll(log_params: np.ndarray) -> tuple[float, np.ndarray]:
            theta = torch.tensor(log_params, dtype=DTYPE, device=self.device, requires_grad=True)
            ell, sf, sn = torch.exp(theta)
            K = rbf(X, X, ell, sf**2) + torch.diag((sn * s) ** 2 + 1e-12)
            L = torch.linalg.cholesky(K)
            a = torch.cholesky_solve(y[:, None], L)
            value = 0.5 * (y[:, None] * a).sum() + torch.log(L.diagonal()).sum()
            value.backward()
            return float(value.detach()), theta.grad.cpu().numpy()

        bounds = [
            np.log(cfg.length_scale_bounds_m),
            np.log(cfg.signal_std_bounds_m),
            np.log(cfg.noise_std_bounds_m),
        ]
        start = np.clip(
            np.log([self.length_scale_m, self.signal_std_m, self.noise_std_m]),
            [b[0] for b in bounds],
            [b[1] for b in bounds],
        )
        result = minimize(
            nll,
            start,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": cfg.fit_iterations},
        )
        self.length_scale_m, self.signal_std_m, self.noise_std_m = (
            float(v) for v in np.exp(result.x)
        )
        self.refit()
        return {
            "length_scale_m": self.length_scale_m,
            "signal_std_m": self.signal_std_m,
            "noise_std_m": self.noise_std_m,
            "nll": float(result.fun) + 0.5 * len(y) * np.log(2 * np.pi),
        }


def _sphere_patches(n_points: int, n_probes: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Synthetic probes: contact patches (12 mm radius) on a 90 mm sphere, with 1 mm noise."""
    centres = rng.normal(size=(n_probes, 3))
    centres[:, 2] = np.abs(centres[:, 2])
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    per = np.diff(np.linspace(0, n_points, n_probes + 1).astype(int))
    patches = []
    for c, m in zip(centres, per, strict=True):
        p = c + 0.13 * rng.uniform(-1, 1, size=(m, 3))
        p = 0.09 * p / np.linalg.norm(p, axis=1, keepdims=True)
        patches.append(p + rng.normal(scale=0.001, size=p.shape))
    return patches


def perf_report(
    n_points: int = 3000,
    n_probes: int = 30,
    n_candidates: int = 2000,
    merge_voxel_m: float = 0.004,
    coarse_voxel_m: float = 0.01,
    seed: int = 0,
) -> dict[str, float | int | str]:
    """Time the incremental update, candidate variance and an exact torch refit, same run.

    Synthetic probes on a sphere with a spherical prior 5 mm too small. The last probe is
    added incrementally and compared with a from-scratch dense Cholesky of all observations;
    this is done with every contact as an observation ('raw'), with the contacts merged per
    4 mm voxel as the surface service's model does ('merged'), and per 10 mm voxel as its
    variance twin for probe scoring does ('coarse').

    Returns:
        figures in milliseconds (`*_ms`), sizes, the largest incremental-vs-refit difference
        of the posterior mean (m), torch threads and device.
    """
    rng = np.random.default_rng(seed)
    patches = _sphere_patches(n_points, n_probes, rng)
    candidates = rng.normal(size=(n_candidates, 3))
    candidates = 0.09 * candidates / np.linalg.norm(candidates, axis=1, keepdims=True)
    report: dict[str, float | int | str] = {
        "n_points": n_points,
        "n_probes": n_probes,
        "n_candidates": n_candidates,
        "torch_threads": torch.get_num_threads(),
    }

    def prior(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p, axis=1) - 0.085

    for label, voxel in (("raw", 0.0), ("merged", merge_voxel_m), ("coarse", coarse_voxel_m)):
        gp = GpImplicitSurface()
        report["device"] = str(gp.device)
        observations = [merge_observations(p, np.zeros(len(p)), voxel) for p in patches]
        for p, v, s in observations[:-1]:
            gp.add(p, v, prior(p), s)
        p, v, s = observations[-1]
        _sync(gp.device)
        t0 = time.perf_counter()
        gp.add(p, v, prior(p), s)
        _sync(gp.device)
        t1 = time.perf_counter()
        mean_inc, _ = gp.predict(candidates, with_variance=False)
        t2 = time.perf_counter()
        _, var = gp.predict(candidates)
        _sync(gp.device)
        t3 = time.perf_counter()
        gp.refit()
        _sync(gp.device)
        t4 = time.perf_counter()
        mean_refit, _ = gp.predict(candidates, with_variance=False)
        report[f"{label}_observations"] = gp.n_points
        report[f"{label}_update_ms"] = 1e3 * (t1 - t0)
        report[f"{label}_variance_ms"] = 1e3 * (t3 - t2)
        report[f"{label}_refit_ms"] = 1e3 * (t4 - t3)
        report[f"{label}_max_mean_diff_m"] = float(np.abs(mean_inc - mean_refit).max())
        report[f"{label}_max_variance_m2"] = float(var.max())
    return report


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()
