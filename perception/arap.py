"""Smoothed-rotation ARAP shape estimation of the MOE fingers from tracked markers.

The energy is the paper's (Section III-B): Sorkine & Alexa's as-rigid-as-possible energy with one
rotation per vertex (its one-ring "spokes"), cotangent edge weights, plus the rotation-smoothness
penalty of Levi & Gotsman,

    E(S') = sum_k sum_{l in N(k)} c_kl |(p'_k - p'_l) - R_k (p_k - p_l)|^2
          + lambda * A * sum_k sum_{l in N(k)} w_kl |R_k - R_l|_F^2,

with c_kl the cotangent weight (mean of the cotangents opposite the edge, clamped from below),
A the rest surface area and w_kl = (1/|N(k)| + 1/|N(l)|) / 2. This is open3d's
`DeformAsRigidAsPossibleEnergy.Smoothed` with `smoothed_alpha = lambda` (open3d's rotation update
uses 1/|N(k)|, which is not symmetric; the minimisers agree closely). Handle vertices (the
template vertices nearest the markers) are held at the observed marker positions; the rest
minimise E.

Minimisation alternates a rotation step and a position step, both of which lower E:

- Rotations: the smoothness term couples neighbouring rotations. Subtracting
  4 lambda A sum_k d_k |R_k|^2 (d_k = sum_l w_kl; a constant, as |R|^2 = 3 on rotations) makes
  it concave, so its linearisation majorises it and each vertex's rotation then maximises
  tr(R_k M_k) on its own.
  That maximum is Horn's quaternion eigenproblem, approached by warm-started power steps on the
  shifted 4x4 matrix (Rayleigh quotients of power iterates never decrease), batched over vertices.
- Positions: the linear solve L_ff p_f = b_f - L_fc p_c over the free vertices. L_ff depends only
  on which handles are active, so its factorisation is cached per active-handle mask.

The iteration converges slowly when few handles bend a long body, so it is accelerated
(Anderson acceleration on the quaternions, as Peng et al. 2018 do for local-global solvers) with
an energy safeguard: an extrapolated step is kept only if it lowers the energy, else the plain
step is taken, so the energy never rises. Each fit warm-starts from the previous one. Anchor
vertices (the finger bases clamped to the wrist) can be held at the free shape; a connected
component (finger) with neither a visible marker nor an anchor keeps its previous fitted shape,
since nothing observes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

# Quaternion (w, x, y, z) products q_i q_j (flattened 4x4) -> rotation entries R[a, b] at 3a + b.
_QUAT_TO_ROT = np.zeros((16, 9))
for _entry, _terms in enumerate(
    [
        [(0, 0, 1), (1, 1, 1), (2, 2, -1), (3, 3, -1)],
        [(1, 2, 2), (0, 3, -2)],
        [(1, 3, 2), (0, 2, 2)],
        [(1, 2, 2), (0, 3, 2)],
        [(0, 0, 1), (1, 1, -1), (2, 2, 1), (3, 3, -1)],
        [(2, 3, 2), (0, 1, -2)],
        [(1, 3, 2), (0, 2, -2)],
        [(2, 3, 2), (0, 1, 2)],
        [(0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, 1)],
    ]
):
    for _i, _j, _coef in _terms:
        _QUAT_TO_ROT[4 * _i + _j, _entry] = _coef

# The same from the ten distinct products q_i q_j, i <= j.
_PAIR_I, _PAIR_J = np.triu_indices(4)
_PAIRS_TO_ROT = _QUAT_TO_ROT.reshape(4, 4, 9)[_PAIR_I, _PAIR_J] + np.where(
    (_PAIR_I != _PAIR_J)[:, None], _QUAT_TO_ROT.reshape(4, 4, 9)[_PAIR_J, _PAIR_I], 0.0
)

# Horn's matrix N (flattened 4x4) is linear in M (flattened 3x3): N[4r + c] = sum M[3a + b] H.
# Rows: (r, c, [(a, b, sign), ...]) for the upper triangle.
_HORN_TERMS = [
    (0, 0, [(0, 0, 1), (1, 1, 1), (2, 2, 1)]),
    (1, 1, [(0, 0, 1), (1, 1, -1), (2, 2, -1)]),
    (2, 2, [(0, 0, -1), (1, 1, 1), (2, 2, -1)]),
    (3, 3, [(0, 0, -1), (1, 1, -1), (2, 2, 1)]),
    (0, 1, [(1, 2, 1), (2, 1, -1)]),
    (0, 2, [(2, 0, 1), (0, 2, -1)]),
    (0, 3, [(0, 1, 1), (1, 0, -1)]),
    (1, 2, [(0, 1, 1), (1, 0, 1)]),
    (1, 3, [(2, 0, 1), (0, 2, 1)]),
    (2, 3, [(1, 2, 1), (2, 1, 1)]),
]
_M_TO_HORN = np.zeros((9, 16))
for _r, _c, _terms in _HORN_TERMS:
    for _a, _b, _sign in _terms:
        _M_TO_HORN[3 * _a + _b, 4 * _r + _c] = _sign
        if _r != _c:
            _M_TO_HORN[3 * _a + _b, 4 * _c + _r] = _sign
# The same map applied to M^T.
_MT_TO_HORN = _M_TO_HORN[[3 * (k % 3) + k // 3 for k in range(9)]]
_DIAG4 = [0, 5, 10, 15]


def edges_and_cot_weights(
    vertices: np.ndarray, faces: np.ndarray, min_weight: float
) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) and their cotangent weights (E,).

    The weight of an edge is the mean over its adjacent triangles of the cotangent of the angle
    opposite it, clamped from below to `min_weight`.
    """
    corners = np.stack([faces[:, [1, 2, 0]], faces[:, [2, 0, 1]], faces], axis=2)  # (F, 3, 3)
    a = vertices[corners[:, :, 0]] - vertices[corners[:, :, 2]]
    b = vertices[corners[:, :, 1]] - vertices[corners[:, :, 2]]
    cot = np.einsum("fcd,fcd->fc", a, b) / np.maximum(
        np.linalg.norm(np.cross(a, b), axis=2), 1e-300
    )
    pairs = np.sort(corners[:, :, :2].reshape(-1, 2), axis=1)
    edges, inverse, counts = np.unique(pairs, axis=0, return_inverse=True, return_counts=True)
    weights = np.bincount(inverse.ravel(), weights=cot.ravel(), minlength=len(edges)) / counts
    return edges, np.maximum(weights, min_weight)


def quaternions_to_rotations(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) as (w, x, y, z) to rotation matrices (N, 3, 3)."""
    return _rotations_flat(q).reshape(-1, 3, 3)


def horn_matrices(M: np.ndarray) -> np.ndarray:
    """Horn's symmetric 4x4 matrices (N, 4, 4) of M (N, 3, 3): q^T N q = tr(R(q) M), unit q.

    The rotation maximising tr(R M) is R(q) for q the eigenvector of the largest eigenvalue.
    """
    return (M.reshape(-1, 9) @ _M_TO_HORN).reshape(-1, 4, 4)


def _rotations_flat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) to flattened rotations (N, 9), R[a, b] at 3a + b."""
    return (q[:, _PAIR_I] * q[:, _PAIR_J]) @ _PAIRS_TO_ROT


def deflection_m(vertices_m: np.ndarray, free_vertices_m: np.ndarray) -> float:
    """Largest vertex displacement (m) of a fitted shape from the free (contact-free) shape."""
    return float(np.sqrt(np.max(np.sum((vertices_m - free_vertices_m) ** 2, axis=1))))


def nearest_vertex_ids(vertices_m: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """Index (N,) of the vertex nearest each point (N, 3): the markers' handle vertices."""
    d2 = np.sum((points_m[:, None, :] - vertices_m[None, :, :]) ** 2, axis=2)
    return np.argmin(d2, axis=1)


_MAX_BAND = 128  # widest band (after reverse Cuthill-McKee) solved by banded Cholesky
_MAX_SYSTEMS = 256  # cached factorisations (one per active-handle mask)


class _System:
    """The position-step system L[free, free] p_free = rhs for one active-handle mask.

    The free vertices are ordered by reverse Cuthill-McKee and the symmetric positive definite
    matrix is factored by SuperLU in that order without pivoting, A = L U. When the band is
    narrow (finger-like tubes), diag(U)^(-1/2) U is the Cholesky factor and solves run on the band
    (LAPACK pbtrs); otherwise the LU factors solve. LAPACK's banded factorisation is not used: its
    threaded BLAS can stall for a long time on a busy machine.
    """

    def __init__(self, L: sp.csr_matrix, is_free: np.ndarray) -> None:
        free = np.flatnonzero(is_free)
        L_ff = L[free][:, free].tocsr()
        order = csgraph.reverse_cuthill_mckee(L_ff, symmetric_mode=True)
        self.free = free[order]
        self.fixed = np.flatnonzero(~is_free)
        self.L_free_fixed = L[self.free][:, self.fixed].tocsr()
        self._cholesky: np.ndarray | None = None
        self._lu: spla.SuperLU | None = None
        if not len(free):
            return
        self._lu = spla.splu(
            L_ff[order][:, order].tocsc(),
            permc_spec="NATURAL",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
        U = self._lu.U.tocoo()
        band = int(np.max(U.col - U.row))
        if band < _MAX_BAND:
            scale = 1.0 / np.sqrt(self._lu.U.diagonal())
            self._cholesky = np.zeros((band + 1, len(free)))
            self._cholesky[band + U.row - U.col, U.col] = U.data * scale[U.row]
            self._pbtrs = sla.get_lapack_funcs("pbtrs", (self._cholesky,))

    @property
    def empty(self) -> bool:
        """True when nothing is free (every component held)."""
        return len(self.free) == 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """L[free, free]^-1 rhs, rows in the order of `free`."""
        if self._cholesky is not None:
            out, info = self._pbtrs(self._cholesky, rhs, lower=0)
            if info != 0:
                raise RuntimeError(f"banded Cholesky solve failed (LAPACK info {info})")
            return out
        return self._lu.solve(rhs)


@dataclass
class _State:
    """Positions optimal for given rotations, with what the next rotation step needs."""

    x: np.ndarray  # (V, 3) positions
    R: np.ndarray  # (V, 9) flattened rotations
    S: np.ndarray  # (V, 9) flattened covariances sum_l c_kl e_kl e'_kl^T
    neighbours: np.ndarray | None  # (V, 9) sum_l w_kl R_l, None without smoothing
    energy: float


class ArapShapeEstimator:
    """Fits the whole template surface to observed marker positions, frame after frame.

    Args:
        rest_vertices_m: (V, 3) template (undeformed) surface vertices; may hold several
            connected components (the fingers).
        faces: (F, 3) triangles of the template.
        marker_vertex_ids: (M,) handle vertex per marker (see `nearest_vertex_ids`); distinct.
        anchor_vertex_ids: vertices always held at their rest (free-shape) position, e.g. the
            finger bases clamped to the wrist; distinct from the marker vertices. None: none.
        smoothness: lambda, the weight of the rotation-smoothness term (dimensionless: the term
            is scaled by the rest surface area). 0 gives plain ARAP.
        iterations: rotation/position iterations per `fit` (each warm-started).
        power_steps: quaternion power steps per rotation update.
        anderson_window: past steps the Anderson acceleration combines (0: plain iteration).
        min_cot_weight: lower clamp of the cotangent weights (keeps the system definite).
    """

    def __init__(
        self,
        rest_vertices_m: np.ndarray,
        faces: np.ndarray,
        marker_vertex_ids: np.ndarray,
        anchor_vertex_ids: np.ndarray | None = None,
        smoothness: float = 0.01,
        iterations: int = 8,
        power_steps: int = 1,
        anderson_window: int = 5,
        min_cot_weight: float = 1e-3,
    ) -> None:
        rest = np.array(rest_vertices_m, dtype=float)
        faces = np.asarray(faces, dtype=np.int64)
        ids = np.asarray(marker_vertex_ids, dtype=np.int64)
        anchors = np.asarray([] if anchor_vertex_ids is None else anchor_vertex_ids, np.int64)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise ValueError(f"rest_vertices_m must be (V, 3), got {rest.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(rest):
            raise ValueError(f"faces must be (F, 3) indices into {len(rest)} vertices")
        if ids.ndim != 1 or ids.min() < 0 or ids.max() >= len(rest):
            raise ValueError(f"marker_vertex_ids must be (M,) indices into {len(rest)} vertices")
        if len(np.unique(ids)) != len(ids):
            raise ValueError("marker_vertex_ids must be distinct (one handle vertex per marker)")
        if anchors.ndim != 1 or (
            len(anchors) and (anchors.min() < 0 or anchors.max() >= len(rest))
        ):
            raise ValueError(f"anchor_vertex_ids must be indices into {len(rest)} vertices")
        if len(np.unique(np.concatenate([ids, anchors]))) != len(ids) + len(anchors):
            raise ValueError("anchor_vertex_ids must be distinct and not marker vertices")
        if smoothness < 0 or iterations < 1 or power_steps < 1 or anderson_window < 0:
            raise ValueError(
                "need smoothness >= 0, iterations >= 1, power_steps >= 1, anderson_window >= 0"
            )
        self.faces = faces
        self.marker_vertex_ids = ids
        self.anchor_vertex_ids = anchors
        self.smoothness = float(smoothness)
        self.iterations = int(iterations)
        self.power_steps = int(power_steps)
        self.anderson_window = int(anderson_window)
        V = len(rest)
        edges, cot = edges_and_cot_weights(rest, faces, min_cot_weight)
        # Directed edges k -> l, both ways.
        self._src = np.concatenate([edges[:, 0], edges[:, 1]])
        self._dst = np.concatenate([edges[:, 1], edges[:, 0]])
        self._c = np.concatenate([cot, cot])
        W = sp.csr_matrix((cot, (edges[:, 0], edges[:, 1])), shape=(V, V))
        W = W + W.T
        self._L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
        n_nbs = np.bincount(self._src, minlength=V).astype(float)
        w_smooth = 0.5 * (1.0 / n_nbs[self._src] + 1.0 / n_nbs[self._dst])
        self._W_smooth = sp.csr_matrix((w_smooth, (self._src, self._dst)), shape=(V, V))
        self._d_smooth = np.asarray(self._W_smooth.sum(axis=1)).ravel()
        self._w_smooth = w_smooth
        self._w_smooth_sum = float(w_smooth.sum())
        self._n_components, self._component = csgraph.connected_components(W, directed=False)
        self._handle_ids = np.concatenate([ids, anchors])
        self._handle_component = self._component[self._handle_ids]
        edge1, edge2 = rest[faces[:, 1]] - rest[faces[:, 0]], rest[faces[:, 2]] - rest[faces[:, 0]]
        area = 0.5 * np.linalg.norm(np.cross(edge1, edge2), axis=1).sum()
        self._smooth_scale = 2.0 * self.smoothness * area
        self._systems: dict[bytes, _System] = {}
        self._build_rest_operators()
        self._rest: np.ndarray | None = None
        self._set_rest(rest)
        self.reset()

    @property
    def n_vertices(self) -> int:
        """V, the number of surface vertices."""
        return len(self._rest)

    @property
    def rotations(self) -> np.ndarray:
        """(V, 3, 3) per-vertex rotations of the last fit."""
        return quaternions_to_rotations(self._q)

    @property
    def last_energy(self) -> float:
        """The energy (m^2) after the last fit; NaN before the first."""
        return self._last_energy

    def reset(self, vertices_m: np.ndarray | None = None) -> None:
        """Forget the warm start: start again from `vertices_m` (default: the rest shape)."""
        self._x = self._rest.copy() if vertices_m is None else np.array(vertices_m, dtype=float)
        self._q = np.zeros((self.n_vertices, 4))
        self._q[:, 0] = 1.0
        self._last_energy = float("nan")

    def fit(
        self,
        marker_positions_m: np.ndarray,
        rest_vertices_m: np.ndarray | None = None,
        iterations: int | None = None,
    ) -> np.ndarray:
        """Fit the surface to one frame's markers, warm-started from the previous fit.

        Args:
            marker_positions_m: (M, 3) observed marker positions (same frame as the template),
                NaN rows for markers not seen this frame (they drop out of the constraints).
            rest_vertices_m: (V, 3) the free (contact-free) shape for the current tendon state,
                if it differs from the template; it becomes the ARAP rest shape (edge vectors)
                from now on. The cotangent weights stay the template's, so the cached
                factorisations stay valid (tendon bending is close to isometric).
            iterations: rotation steps for this frame (default: the constructor's); use more
                on a first frame far from the warm start.

        Returns:
            (V, 3) fitted vertex positions (a copy).
        """
        targets = np.asarray(marker_positions_m, dtype=float)
        if targets.shape != (len(self.marker_vertex_ids), 3):
            raise ValueError(
                f"marker_positions_m must be ({len(self.marker_vertex_ids)}, 3), "
                f"got {targets.shape}"
            )
        if rest_vertices_m is not None:
            self._set_rest(np.asarray(rest_vertices_m, dtype=float))
        n_iter = self.iterations if iterations is None else int(iterations)
        active = ~np.isnan(targets).any(axis=1)
        system = self._system(np.concatenate([active, np.ones(len(self.anchor_vertex_ids), bool)]))
        self._x[self.marker_vertex_ids[active]] = targets[active]
        self._x[self.anchor_vertex_ids] = self._rest[self.anchor_vertex_ids]
        q = self._q
        state = self._evaluate(q, system)
        last: tuple[np.ndarray, np.ndarray] | None = None  # previous plain step and residual
        d_steps: list[np.ndarray] = []
        d_residuals: list[np.ndarray] = []
        for _ in range(n_iter):
            g = self._local(state, q)
            f = g - q
            if last is not None and self.anderson_window:
                d_steps.append(g - last[0])
                d_residuals.append(f - last[1])
                del d_steps[: -self.anderson_window], d_residuals[: -self.anderson_window]
            last = (g, f)
            if d_steps:
                q_acc = self._anderson(g, f, d_steps, d_residuals)
                state_acc = self._evaluate(q_acc, system)
                if state_acc.energy < state.energy:
                    q, state = q_acc, state_acc
                    continue
                d_steps.clear()
                d_residuals.clear()
            q, state = g, self._evaluate(g, system)
        self._q, self._x = q, state.x
        self._last_energy = state.energy
        return state.x.copy()

    def energy(self, vertices_m: np.ndarray, rotations: np.ndarray | None = None) -> float:
        """The smoothed ARAP energy (m^2) of `vertices_m` with per-vertex `rotations`.

        Computed edge by edge (independently of the solver's bookkeeping). Default rotations:
        those of the last fit.
        """
        R = self.rotations if rotations is None else rotations
        e1 = vertices_m[self._src] - vertices_m[self._dst]
        r = e1 - np.einsum("eab,eb->ea", R[self._src], self._e0)
        data = np.sum(self._c * np.sum(r * r, axis=1))
        dR = R[self._src] - R[self._dst]
        smooth = np.sum(self._w_smooth * np.sum(dR * dR, axis=(1, 2)))
        return float(data + 0.5 * self._smooth_scale * smooth)

    def _build_rest_operators(self) -> None:
        """Sparsity of the rest-shape operators Z and B; `_set_rest` fills in their values.

        Z (4V, V): rows 3k + a give S_k[a, b] = sum_l Z[3k + a, l] x_l[b]
        = sum_l c_kl e_kl[a] (x_k - x_l)[b]; rows 3V + k are L (for the energy).
        B (V, 3V), on stacked R^T (row 3l + b, column a holds R_l[a, b]):
        b_k = sum_l c_kl / 2 (R_k + R_l) e_kl.
        Both hold one entry per directed edge and coordinate, then one per vertex and
        coordinate (then Z the entries of L); `_*_order` maps their stored entries to that list.
        """
        V, src, dst, k3 = self._L.shape[0], self._src, self._dst, np.arange(3)
        edge_rows = (3 * src[:, None] + k3).ravel()
        diag = np.arange(3 * V)
        n = 3 * len(src) + 3 * V
        L = self._L.tocoo()
        Z = sp.csr_matrix(
            (
                np.arange(1, n + L.nnz + 1, dtype=float),
                (
                    np.concatenate([edge_rows, diag, 3 * V + L.row]),
                    np.concatenate([np.repeat(dst, 3), diag // 3, L.col]),
                ),
            ),
            shape=(4 * V, V),
        )
        self._L_values = L.data
        B = sp.csr_matrix(
            (
                np.arange(1, n + 1, dtype=float),
                (
                    np.concatenate([np.repeat(src, 3), diag // 3]),
                    np.concatenate([(3 * dst[:, None] + k3).ravel(), diag]),
                ),
            ),
            shape=(V, 3 * V),
        )
        self._Z_order, self._B_order = Z.data.astype(np.int64) - 1, B.data.astype(np.int64) - 1
        self._Z, self._B = Z, B

    def _set_rest(self, rest: np.ndarray) -> None:
        """Make `rest` the rest shape: edge vectors and the operators built on them."""
        if rest.shape != (self._L.shape[0], 3):
            raise ValueError(f"rest_vertices_m must be ({self._L.shape[0]}, 3), got {rest.shape}")
        if self._rest is not None and np.array_equal(rest, self._rest):
            return
        V, src = len(rest), self._src
        self._rest = rest.copy()
        self._e0 = rest[src] - rest[self._dst]
        self._rest_energy = float(np.sum(self._c * np.sum(self._e0**2, axis=1)))
        ce = self._c[:, None] * self._e0  # (E, 3): c_kl e_kl
        h = np.stack([np.bincount(src, weights=ce[:, a], minlength=V) for a in range(3)], axis=1)
        self._Z.data = np.concatenate([-ce.ravel(), h.ravel(), self._L_values])[self._Z_order]
        self._B.data = 0.5 * np.concatenate([ce.ravel(), h.ravel()])[self._B_order]

    def _system(self, active: np.ndarray) -> _System:
        """The position-step system for an active-handle mask (markers, then anchors; cached)."""
        key = active.tobytes()
        system = self._systems.pop(key, None)
        if system is None:
            observed = np.zeros(self._n_components, dtype=bool)
            observed[self._handle_component[active]] = True
            is_free = observed[self._component]
            is_free[self._handle_ids[active]] = False
            system = _System(self._L, is_free)
            if len(self._systems) >= _MAX_SYSTEMS:
                del self._systems[next(iter(self._systems))]
        self._systems[key] = system  # most recently used last
        return system

    def _evaluate(self, q: np.ndarray, system: _System) -> _State:
        """Positions that are optimal for the rotations `q`, and the energy there."""
        V = self.n_vertices
        R = _rotations_flat(q)
        Rt = R.reshape(V, 3, 3).transpose(0, 2, 1).reshape(3 * V, 3)
        x = self._x.copy()
        if not system.empty:
            b = self._B @ Rt
            x[system.free] = system.solve(b[system.free] - system.L_free_fixed @ x[system.fixed])
        Zx = self._Z @ x
        S = Zx[: 3 * V].reshape(V, 9)
        # E = sum c |e'|^2 - 2 sum_k tr(R_k S_k) + sum c |e|^2 + smoothness term.
        energy = (
            2.0 * np.einsum("ij,ij->", x, Zx[3 * V :])
            - 2.0 * np.einsum("ij,ij->", Rt.reshape(V, 9), S)
            + self._rest_energy
        )
        neighbours = None
        if self._smooth_scale > 0:
            neighbours = self._W_smooth @ R
            smooth = 6.0 * self._w_smooth_sum - 2.0 * np.einsum("ij,ij->", R, neighbours)
            energy += 0.5 * self._smooth_scale * smooth
        return _State(x, R, S, neighbours, float(energy))

    def _local(self, state: _State, q0: np.ndarray) -> np.ndarray:
        """Quaternions after one majorised rotation step from `state` (lowers the energy).

        M_k = S_k + 2 lambda A (d_k R_k + sum_l w_kl R_l)^T; Horn's matrix is linear in M.
        """
        N = state.S @ _M_TO_HORN
        if state.neighbours is not None:
            G = state.neighbours + self._d_smooth[:, None] * state.R
            N += (self._smooth_scale * G) @ _MT_TO_HORN
        # |N|_F = 2 |M|_F and the spectrum of N lies within +-sqrt(3) |M|_F: with this shift
        # N is positive definite, so power steps never vanish and never lower q^T N q.
        shift = 0.5 * np.sqrt(3.0 * np.einsum("vi,vi->v", N, N)) + 1e-300
        N[:, _DIAG4] += shift[:, None]
        N = N.reshape(-1, 4, 4)
        q = q0
        for _ in range(self.power_steps):
            q = np.einsum("vij,vj->vi", N, q)
            q /= np.sqrt(np.einsum("vi,vi->v", q, q))[:, None]
        # Components that decay towards 0 would become subnormal floats, which are very slow.
        q[np.abs(q) < 1e-100] = 0.0
        return q

    @staticmethod
    def _anderson(
        g: np.ndarray, f: np.ndarray, d_steps: list[np.ndarray], d_residuals: list[np.ndarray]
    ) -> np.ndarray:
        """Anderson-extrapolated quaternions (unit rows) from the plain step g, residual f."""
        dG = np.array(d_steps).reshape(len(d_steps), -1)
        dF = np.array(d_residuals).reshape(len(d_residuals), -1)
        A = dF @ dF.T
        A[np.diag_indices_from(A)] += 1e-12 * np.trace(A) + 1e-300
        theta = np.linalg.solve(A, dF @ f.ravel())
        q = g - (theta @ dG).reshape(g.shape)
        return q / np.sqrt(np.einsum("vi,vi->v", q, q))[:, None]
