"""Quasi-static hyperelastic finite elements: compressible neo-Hookean tetrahedra, unilateral
cables through embedded points, signed-distance contact with lagged friction, frictionless
contact between two embedded surfaces, and gravity, solved to equilibrium by a projected
Newton method with a backtracking line search (scipy sparse LU).

Energy terms share one small protocol: ``energy(x)`` returns the energy (J) of node positions
``x`` (N, 3) in m (``inf`` where inadmissible, e.g. an inverted element), and
``energy_grad_hess(x, project, hessian)`` returns (energy, gradient (N, 3) in N, Hessian as a
scipy sparse (3N, 3N) matrix in N/m, made positive semi-definite when ``project`` is true; None
where it is zero or not asked for). Degrees of freedom
are ordered node-major (3*node + axis).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import open3d as o3d
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

SdfFunction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class EnergyTerm(Protocol):
    def energy(self, x: np.ndarray) -> float: ...

    def energy_grad_hess(
        self, x: np.ndarray, project: bool = True, hessian: bool = True
    ) -> tuple[float, np.ndarray, sp.spmatrix | None]: ...


def lame_parameters(youngs_modulus_pa: float, poisson_ratio: float) -> tuple[float, float]:
    """(mu, lambda) in Pa from Young's modulus and Poisson's ratio."""
    if not (youngs_modulus_pa > 0 and -1.0 < poisson_ratio < 0.5):
        raise ValueError("need youngs_modulus_pa > 0 and poisson_ratio in (-1, 0.5)")
    mu = youngs_modulus_pa / (2.0 * (1.0 + poisson_ratio))
    lam = youngs_modulus_pa * poisson_ratio / ((1.0 + poisson_ratio) * (1.0 - 2.0 * poisson_ratio))
    return mu, lam


def embedding_matrix(tet_ids: np.ndarray, bary: np.ndarray, tets: np.ndarray, n_nodes: int):
    """Sparse (3P, 3N) matrix mapping node positions to embedded points (barycentric)."""
    n_points = len(tet_ids)
    rows = np.repeat(np.arange(n_points), 4)
    cols = tets[tet_ids].ravel()
    W = sp.csr_matrix((bary.ravel(), (rows, cols)), shape=(n_points, n_nodes))
    return sp.kron(W, sp.identity(3), format="csr")


def _cofactor(F: np.ndarray) -> np.ndarray:
    """Cofactor matrices (E, 3, 3) of F (E, 3, 3): det(F) F^-T, rows r1 x r2, r2 x r0, r0 x r1."""
    r0, r1, r2 = F[:, 0], F[:, 1], F[:, 2]
    return np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=1)


def _det(F: np.ndarray) -> np.ndarray:
    """Determinants (E,) of F (E, 3, 3)."""
    return np.einsum("ei,ei->e", F[:, 0], np.cross(F[:, 1], F[:, 2]))


class NeoHookean:
    """Compressible neo-Hookean solid on linear tetrahedra:
    psi = mu/2 (tr(F^T F) - 3) - mu ln J + lambda/2 (ln J)^2 per unit rest volume (J/m^3)."""

    def __init__(self, rest_m: np.ndarray, tets: np.ndarray, mu_pa: float, lambda_pa: float):
        self.tets = tets
        self.mu, self.lam = mu_pa, lambda_pa
        x0 = rest_m[tets[:, 0]]
        Dm = np.stack([rest_m[tets[:, c]] - x0 for c in (1, 2, 3)], axis=-1)
        self.volume_m3 = np.linalg.det(Dm) / 6.0
        if np.any(self.volume_m3 <= 0):
            raise ValueError("rest mesh has inverted or degenerate tetrahedra")
        Dm_inv = np.linalg.inv(Dm)
        # Shape-function gradients g (E, 4, 3): F = sum_k x_k outer g_k.
        self.g = np.concatenate([-Dm_inv.sum(axis=1, keepdims=True), Dm_inv], axis=1)
        n_dof = 3 * len(rest_m)
        # B (E, 9, 12): vec(F)[3i + j] = sum_k x[k, i] g[k, j].
        E = len(tets)
        B = np.zeros((E, 3, 3, 4, 3))
        for i in range(3):
            B[:, i, :, :, i] = self.g.transpose(0, 2, 1)
        self.B = B.reshape(E, 9, 12)
        self._gg = self.g @ self.g.transpose(0, 2, 1)  # g_k . g_l, (E, 4, 4)
        dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(E, 12)
        rows = np.repeat(dofs, 12, axis=1).ravel()
        cols = np.tile(dofs, (1, 12)).ravel()
        pattern = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_dof, n_dof))
        pattern.sum_duplicates()
        pattern.sort_indices()
        self._indptr, self._indices = pattern.indptr, pattern.indices
        # Position of each element entry in the CSR data array, for bincount assembly.
        order = np.lexsort((cols, rows))
        key = rows[order] * n_dof + cols[order]
        starts = np.r_[0, np.flatnonzero(np.diff(key)) + 1]
        slot = np.zeros(len(rows), dtype=np.int64)
        slot[order] = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(key)]))
        self._slot, self._nnz, self._n_dof = slot, len(starts), n_dof
        self._dofs = dofs

    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """F (E, 3, 3) of node positions x (N, 3)."""
        return np.einsum("eki,ekj->eij", x[self.tets], self.g)

    def energy(self, x: np.ndarray) -> float:
        F = self.deformation_gradient(x)
        J = _det(F)
        if np.any(J <= 0):
            return np.inf
        lnJ = np.log(J)
        psi = 0.5 * self.mu * (np.einsum("eij,eij->e", F, F) - 3.0) - self.mu * lnJ
        psi += 0.5 * self.lam * lnJ**2
        return float(np.dot(self.volume_m3, psi))

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        F = self.deformation_gradient(x)
        J = _det(F)
        if np.any(J <= 0):
            raise FloatingPointError("inverted element in gradient evaluation")
        lnJ = np.log(J)
        mu, lam = self.mu, self.lam
        psi = 0.5 * mu * (np.einsum("eij,eij->e", F, F) - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2
        G = _cofactor(F) / J[:, None, None]  # F^-T
        P = mu * (F - G) + (lam * lnJ)[:, None, None] * G
        V = self.volume_m3
        f = V[:, None, None] * np.einsum("eij,ekj->eki", P, self.g)
        grad = np.bincount(self._dofs.ravel(), weights=f.ravel(), minlength=self._n_dof)
        if not hessian:
            return float(np.dot(V, psi)), grad.reshape(-1, 3), None
        if project:
            HF = self._stress_derivative(F, G, lnJ, project)
            He = V[:, None, None] * (self.B.transpose(0, 2, 1) @ HF @ self.B)
        else:
            # Node-pair blocks K_kl = V [mu (g_k.g_l) I + c h_l h_k^T + lam h_k h_l^T], h = G g.
            E = len(F)
            h = (self.g @ G.transpose(0, 2, 1)).reshape(E, 12)  # h[e, 3k + a] = (G g_k)_a
            outer = h[:, :, None] * h[:, None, :]
            swapped = outer.reshape(E, 4, 3, 4, 3).transpose(0, 1, 4, 3, 2).reshape(E, 12, 12)
            K = lam * outer + (mu - lam * lnJ)[:, None, None] * swapped
            blocks = K.reshape(E, 4, 3, 4, 3)
            for a in range(3):
                blocks[:, :, a, :, a] += mu * self._gg
            He = V[:, None, None] * K.reshape(-1, 12, 12)
        data = np.bincount(self._slot, weights=He.ravel(), minlength=self._nnz)
        H = sp.csr_matrix((data, self._indices, self._indptr), shape=(self._n_dof, self._n_dof))
        return float(np.dot(V, psi)), grad.reshape(-1, 3), H

    def _stress_derivative(self, F, G, lnJ, project: bool) -> np.ndarray:
        """dP/dF (E, 9, 9); with ``project`` its negative eigenvalues are clamped to zero, using
        the analytic eigensystem in the singular-vector basis of F (F = U S V^T, G = F^-T)."""
        mu, lam = self.mu, self.lam
        c = mu - lam * lnJ
        # dP_ab/dF_ij = mu d_ai d_bj + c G_aj G_ib + lam G_ab G_ij
        HF = c[:, None, None, None, None] * np.einsum("eaj,eib->eabij", G, G)
        HF += lam * np.einsum("eab,eij->eabij", G, G)
        HF = HF.reshape(-1, 9, 9) + mu * np.eye(9)
        if not project:
            return HF
        U, s, Vt = np.linalg.svd(F)
        # Twist/flip modes U (e_i e_j^T -/+ e_j e_i^T) V^T / sqrt2: eigenvalues mu -/+ c/(s_i s_j).
        for i, j in ((0, 1), (0, 2), (1, 2)):
            for sign in (1.0, -1.0):
                ev = mu - sign * c / (s[:, i] * s[:, j])
                bad = ev < 0
                if not np.any(bad):
                    continue
                Q = (
                    np.einsum("ea,eb->eab", U[bad, :, i], Vt[bad, j, :])
                    - sign * np.einsum("ea,eb->eab", U[bad, :, j], Vt[bad, i, :])
                ) / np.sqrt(2.0)
                q = Q.reshape(-1, 9)
                HF[bad] -= ev[bad, None, None] * np.einsum("ei,ej->eij", q, q)
        # Scaling modes: A = diag(mu + c/s_i^2) + lam (1/s)(1/s)^T, indefinite only when c << 0.
        weak = np.any(mu + c[:, None] / s**2 < 0, axis=1)
        if np.any(weak):
            inv_s = 1.0 / s[weak]
            A = (mu + c[weak, None] / s[weak] ** 2)[:, :, None] * np.eye(3)
            A += lam * np.einsum("ei,ej->eij", inv_s, inv_s)
            w, R = np.linalg.eigh(A)
            D = np.einsum("eai,eib->eiab", U[weak], Vt[weak]).reshape(-1, 3, 9)  # U e_i e_i^T V^T
            q = np.einsum("eki,ekn->ein", R, D)
            HF[weak] -= np.einsum("ei,ein,eim->enm", np.minimum(w, 0.0), q, q)
        return HF

    def min_det_f(self, x: np.ndarray) -> float:
        """Smallest det F over the elements (> 0 when no element is inverted)."""
        return float(_det(self.deformation_gradient(x)).min())


class Gravity:
    """Potential of lumped nodal masses in a uniform field: E = -sum m_i g . x_i."""

    def __init__(self, node_mass_kg: np.ndarray, gravity_m_s2: np.ndarray):
        self.force = node_mass_kg[:, None] * np.asarray(gravity_m_s2, dtype=float)[None, :]

    def energy(self, x: np.ndarray) -> float:
        return float(-np.sum(self.force * x))

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        return self.energy(x), -self.force, None


def lumped_masses(rest_m: np.ndarray, tets: np.ndarray, density_kg_m3: float) -> np.ndarray:
    """Node masses (N,) in kg: a quarter of each adjacent tetrahedron's mass."""
    x0 = rest_m[tets[:, 0]]
    vol = np.linalg.det(np.stack([rest_m[tets[:, c]] - x0 for c in (1, 2, 3)], axis=-1)) / 6.0
    return np.bincount(
        tets.ravel(), weights=np.repeat(density_kg_m3 * vol / 4.0, 4), minlength=len(rest_m)
    )


class Cable:
    """A cable through embedded points (its channel), frictionless, that only pulls:
    E = k/2 max(0, L(x) - L_free)^2 with L the polyline length through the points (m) and
    tension T = k max(0, L - L_free) (N).

    Args:
        tet_ids, bary, tets: the points' tetrahedra and barycentric weights (see locate_points).
        stiffness_n_m: axial stiffness k of the taut cable, N/m.
        free_length_m: length at which the cable becomes taut, m.
    """

    def __init__(
        self,
        tet_ids: np.ndarray,
        bary: np.ndarray,
        tets: np.ndarray,
        stiffness_n_m: float,
        free_length_m: float,
    ):
        node_ids = tets[tet_ids]
        self.nodes, local = np.unique(node_ids, return_inverse=True)
        self.W = np.zeros((len(tet_ids), len(self.nodes)))
        np.add.at(self.W, (np.repeat(np.arange(len(tet_ids)), 4), local.ravel()), bary.ravel())
        self.k = stiffness_n_m
        self.free_length_m = free_length_m
        self._dofs = (3 * self.nodes[:, None] + np.arange(3)).ravel()  # sorted
        self._indices = np.tile(self._dofs, len(self._dofs))
        self._W3 = np.kron(self.W, np.eye(3))

    def with_free_length(self, free_length_m: float) -> Cable:
        """The same cable with another free length (m)."""
        other = object.__new__(Cable)
        other.__dict__.update(self.__dict__)
        other.free_length_m = free_length_m
        return other

    def length(self, x: np.ndarray) -> float:
        p = self.W @ x[self.nodes]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def tension_n(self, x: np.ndarray) -> float:
        return self.k * max(0.0, self.length(x) - self.free_length_m)

    def energy(self, x: np.ndarray) -> float:
        stretch = self.length(x) - self.free_length_m
        return 0.5 * self.k * stretch**2 if stretch > 0 else 0.0

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        n_dof = x.size
        p = self.W @ x[self.nodes]
        seg = np.diff(p, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        stretch = seg_len.sum() - self.free_length_m
        grad = np.zeros_like(x)
        if stretch <= 0:
            return 0.0, grad, None
        tension = self.k * stretch
        u = seg / seg_len[:, None]
        dL = np.zeros_like(p)
        dL[:-1] -= u
        dL[1:] += u
        grad[self.nodes] = tension * (self.W.T @ dL)
        if not hessian:
            return 0.5 * self.k * stretch**2, grad, None
        m = len(p)
        A = tension * (np.eye(3) - np.einsum("si,sj->sij", u, u)) / seg_len[:, None, None]
        Hp = np.zeros((m, 3, m, 3))
        idx = np.arange(m - 1)
        Hp[idx, :, idx, :] += A
        Hp[idx + 1, :, idx + 1, :] += A
        Hp[idx, :, idx + 1, :] -= A
        Hp[idx + 1, :, idx, :] -= A
        Hp = Hp.reshape(3 * m, 3 * m) + self.k * np.outer(dL.ravel(), dL.ravel())
        Hc = self._W3.T @ Hp @ self._W3
        # A dense block on the cable's degrees of freedom, laid out directly as CSR rows.
        row_sizes = np.zeros(n_dof + 1, dtype=np.int64)
        row_sizes[self._dofs + 1] = len(self._dofs)
        H = sp.csr_matrix((Hc.ravel(), self._indices, np.cumsum(row_sizes)), shape=(n_dof, n_dof))
        return 0.5 * self.k * stretch**2, grad, H


def onset_penalty(s: np.ndarray, k: float, onset: float):
    """C2 penalty of a compression s (m): zero for s <= 0, k s^3 / (6 onset) for
    0 < s < onset, and quadratic with stiffness k beyond (value, slope and curvature continuous).
    Returns energy density (J/m^2), its derivative (Pa) and second derivative (Pa/m) in s."""
    if onset <= 0:
        on = s > 0
        return 0.5 * k * np.where(on, s, 0.0) ** 2, k * np.where(on, s, 0.0), k * on
    c = np.clip(s, 0.0, onset)
    beyond = np.maximum(s - onset, 0.0)
    e = k * c**3 / (6 * onset) + k * onset * beyond / 2 + k * beyond**2 / 2
    de = k * c**2 / (2 * onset) + k * beyond
    dde = k * c / onset
    return e, de, dde


class SdfContact:
    """Normal contact of embedded surface points with a rigid object given by its signed
    distance d (m, negative inside) and an optional compliant layer of thickness h (m) on it
    (friction on it is LaggedFriction's).

    Energy per point of area a (m^2): a [P(onset - d; k_rigid, onset) + P(h - d; k_layer, h)]
    with P the C2 ``onset_penalty`` and stiffnesses in Pa/m (pressure per metre). The rigid
    contact starts ``onset_m`` off the surface, so a pressed point rests a fraction of it away
    (about sqrt(2 onset p / k) inside the onset zone at pressure p) rather than inside; the
    layer stiffens progressively from zero at its outer surface to k_layer when fully
    compressed. The Hessian is the Gauss-Newton one (a P'' n n^T, ignoring the object's
    curvature), which is positive semi-definite.
    """

    def __init__(
        self,
        embed: sp.csr_matrix,
        area_m2: np.ndarray,
        sdf: SdfFunction,
        rigid_stiffness_pa_m: float,
        layer_thickness_m: float = 0.0,
        layer_stiffness_pa_m: float = 0.0,
        onset_m: float = 0.0,
    ):
        self.embed = embed
        self.area = area_m2
        self.sdf = sdf
        self.k_rigid = rigid_stiffness_pa_m
        self.h = layer_thickness_m
        self.k_layer = layer_stiffness_pa_m if layer_thickness_m > 0 else 0.0
        self.onset = onset_m
        self._reach = max(self.h, onset_m)
        self._ref_points: np.ndarray | None = None
        self._ref_d = np.zeros(0)

    def points(self, x: np.ndarray) -> np.ndarray:
        return (self.embed @ x.ravel()).reshape(-1, 3)

    def _distances(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances and normals at points y, evaluating the SDF only where the penalty
        can act: a point that was d_ref away at the reference positions and has moved by u is
        at least d_ref - u away (the SDF is 1-Lipschitz; a 1.5 factor covers approximate
        fields), so points further than that get d = inf and no force. Exact, and cheap for
        mesh objects far from most of the finger."""
        moved = (
            np.linalg.norm(y - self._ref_points, axis=1) if self._ref_points is not None else None
        )
        if moved is None or moved.max() > 0.005:
            d, n = self.sdf(y)
            self._ref_points, self._ref_d = y.copy(), d
            return d, n
        near = np.flatnonzero(self._ref_d - 1.5 * moved < self._reach + 0.001)
        d = np.full(len(y), np.inf)
        n = np.zeros_like(y)
        if len(near):
            d[near], n[near] = self.sdf(y[near])
        return d, n

    def _pressure_terms(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Energy density (J/m^2), dE/dd (Pa) and d2E/dd2 (Pa/m) per point."""
        e, de, dde = onset_penalty(self.onset - d, self.k_rigid, self.onset)
        if self.k_layer > 0:
            el, del_, ddel = onset_penalty(self.h - d, self.k_layer, self.h)
            e, de, dde = e + el, de + del_, dde + ddel
        return e, -de, dde

    def energy(self, x: np.ndarray) -> float:
        d, _ = self._distances(self.points(x))
        e, _, _ = self._pressure_terms(d)
        return float(np.dot(self.area, e))

    def point_forces(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (P,) and forces on the points from the object (P, 3), N."""
        d, n = self.sdf(self.points(x))
        _, de, _ = self._pressure_terms(d)
        return d, -(self.area * de)[:, None] * n

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        d, n = self._distances(self.points(x))
        e, de, dde = self._pressure_terms(d)
        g_pts = (self.area * de)[:, None] * n
        grad = self.embed.T @ g_pts.ravel()
        active = np.flatnonzero(dde > 0)
        if len(active) == 0 or not hessian:
            return float(np.dot(self.area, e)), grad.reshape(-1, 3), None
        blocks = (self.area[active] * dde[active])[:, None, None] * np.einsum(
            "pi,pj->pij", n[active], n[active]
        )
        na = len(active)
        rows = (3 * np.arange(na)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
        cols = rows.transpose(0, 2, 1)
        Hblk = sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * na, 3 * na))
        sub = self.embed[np.ravel(3 * active[:, None] + np.arange(3))]
        H = sub.T @ Hblk @ sub
        return float(np.dot(self.area, e)), grad.reshape(-1, 3), H


class LaggedFriction:
    """Coulomb friction of embedded surface points on a rigid object, lagged as in incremental
    potential contact (quasi-static): each point p carries from the previous solve its anchor
    a_p (where it was, moved with the object into this solve's frame, m), the object's normal
    n_p there and the normal force N_p it bore (N). The dissipation potential is
    sum_p mu N_p f0(|T_p (y_p - a_p)|) with T_p = I - n_p n_p^T, and f0(s) = s^2/eps -
    s^3/(3 eps^2) + eps/3 below the slip distance eps, s beyond (C1): a point sticks (a spring
    of stiffness 2 mu N_p / eps) until it has slid eps, then drags with mu N_p against its
    slip. Gradient and Hessian are exact (the Hessian is positive semi-definite).

    Args:
        embed: (3P, 3N) map of node positions to the points.
        anchor_m, normal: (P, 3) anchors and unit normals; normal_force_n (P,) N.
        coefficient: friction coefficient mu; slip_m: eps, m.
    """

    def __init__(
        self,
        embed: sp.csr_matrix,
        anchor_m: np.ndarray,
        normal: np.ndarray,
        normal_force_n: np.ndarray,
        coefficient: float,
        slip_m: float,
    ):
        if coefficient < 0 or slip_m <= 0:
            raise ValueError("need a friction coefficient >= 0 and slip_m > 0")
        ids = np.flatnonzero(np.asarray(normal_force_n) > 0)
        self.embed = embed[np.ravel(3 * ids[:, None] + np.arange(3))]
        self.point_ids = ids
        self.anchor, self.normal = anchor_m[ids], normal[ids]
        self.weight = coefficient * np.asarray(normal_force_n)[ids]
        self.eps = slip_m

    def _slip(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangential slip (K, 3) of the points from their anchors and its length (K,), m."""
        u = (self.embed @ x.ravel()).reshape(-1, 3) - self.anchor
        u -= np.einsum("pi,pi->p", u, self.normal)[:, None] * self.normal
        return u, np.linalg.norm(u, axis=1)

    def _f0(self, s: np.ndarray) -> np.ndarray:
        eps = self.eps
        return np.where(s < eps, s**2 / eps - s**3 / (3 * eps**2) + eps / 3, s)

    def energy(self, x: np.ndarray) -> float:
        _, s = self._slip(x)
        return float(np.dot(self.weight, self._f0(s)))

    def _point_gradient(self, u: np.ndarray, s: np.ndarray) -> np.ndarray:
        eps = self.eps
        f1_over_s = np.where(s < eps, 2 / eps - s / eps**2, 1.0 / np.maximum(s, eps))
        return (self.weight * f1_over_s)[:, None] * u

    def point_forces(self, x: np.ndarray) -> np.ndarray:
        """Friction force on each point (K, 3) of ``point_ids``, N."""
        u, s = self._slip(x)
        return -self._point_gradient(u, s)

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        u, s = self._slip(x)
        energy = float(np.dot(self.weight, self._f0(s)))
        grad = (self.embed.T @ self._point_gradient(u, s).ravel()).reshape(-1, 3)
        if not hessian or len(s) == 0:
            return energy, grad, None
        eps = self.eps
        sticking = s < eps
        along = np.where(sticking, -s / eps**2, -1.0 / np.maximum(s, eps))  # f1' - f1/s
        across = np.where(sticking, 2 / eps - s / eps**2, 1.0 / np.maximum(s, eps))  # f1/s
        unit = u / np.maximum(s, 1e-15)[:, None]
        tangent = np.eye(3) - np.einsum("pi,pj->pij", self.normal, self.normal)
        blocks = self.weight[:, None, None] * (
            across[:, None, None] * tangent
            + along[:, None, None] * np.einsum("pi,pj->pij", unit, unit)
        )
        k = len(s)
        rows = (3 * np.arange(k)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
        H_points = sp.csr_matrix(
            (blocks.ravel(), (rows.ravel(), rows.transpose(0, 2, 1).ravel())), shape=(3 * k, 3 * k)
        )
        return energy, grad, self.embed.T @ H_points @ self.embed


class NodeBlock:
    """An energy term of the nodes [start, start + n_nodes) of a larger system of n_total nodes
    (one finger of two solved together)."""

    def __init__(self, term: EnergyTerm, start: int, n_nodes: int, n_total: int):
        self.term, self.start, self.stop = term, start, start + n_nodes
        self._n_dof = 3 * n_total

    def energy(self, x: np.ndarray) -> float:
        return self.term.energy(x[self.start : self.stop])

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        e, g, H = self.term.energy_grad_hess(x[self.start : self.stop], project, hessian)
        grad = np.zeros_like(x)
        grad[self.start : self.stop] = g
        if H is not None:
            H, offset = H.tocoo(), 3 * self.start
            H = sp.csr_matrix(
                (H.data, (H.row + offset, H.col + offset)), shape=(self._n_dof, self._n_dof)
            )
        return e, grad, H


class SurfaceContact:
    """Frictionless contact between two embedded closed surfaces of one system (the two
    fingers): every vertex of either surface against the triangles of the other, with the
    onset penalty of SdfContact (stiffness Pa/m, onset m) on half of the vertex's area (the two
    directions share the pressure).

    A vertex's distance d is to its closest point on the other surface, negative behind that
    triangle's outward face. Its gradient moves the vertex along the unit direction d grows in
    and the triangle's corners by minus their barycentric shares of it, so each pair of forces
    is equal and opposite and the pair adds no net force to the wrist. The Hessian is the
    Gauss-Newton one. Vertices outside the other surface's bounding box grown by the onset
    and ``reach_m`` are not looked at.

    Args:
        embeds: the two surfaces' vertices as (3V, 3N) maps of the system's node positions.
        area_m2: (V,) vertex areas of each surface (both surfaces share ``faces``).
        faces: (F, 3) outward triangles of each surface.
    """

    def __init__(
        self,
        embeds: tuple[sp.csr_matrix, sp.csr_matrix],
        area_m2: np.ndarray,
        faces: np.ndarray,
        stiffness_pa_m: float,
        onset_m: float,
        reach_m: float = 0.001,
    ):
        self.embeds = embeds
        self.half_area = 0.5 * np.asarray(area_m2, dtype=float)
        self.faces = np.asarray(faces)
        self.k, self.onset = stiffness_pa_m, onset_m
        self.reach = onset_m + reach_m
        self._stacked = sp.vstack(embeds, format="csr")
        self._nv = len(self.half_area)

    def _surfaces(self, x: np.ndarray) -> list[np.ndarray]:
        return [(E @ x.ravel()).reshape(-1, 3) for E in self.embeds]

    def _pairs(self, x: np.ndarray, within_m: float):
        """Per direction (a, b): vertex ids of surface a, their signed distances d (m) to
        surface b, unit normals, the closest triangles' corner ids and barycentric weights,
        for the vertices with d < within_m that lie near b's bounding box."""
        y = self._surfaces(x)
        out = []
        for a, b in ((0, 1), (1, 0)):
            lo, hi = y[b].min(axis=0) - self.reach, y[b].max(axis=0) + self.reach
            near = np.flatnonzero(np.all((y[a] > lo) & (y[a] < hi), axis=1))
            if len(near) == 0:
                continue
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(y[b].astype(np.float32)),
                o3d.core.Tensor(self.faces.astype(np.uint32)),
            )
            query = o3d.core.Tensor(y[a][near].astype(np.float32))
            face = scene.compute_closest_points(query)["primitive_ids"].numpy().astype(np.int64)
            corners = self.faces[face]
            tri = y[b][corners]
            closest = trimesh.triangles.closest_point(tri, y[a][near])
            weights = trimesh.triangles.points_to_barycentric(tri, closest)
            diff = y[a][near] - closest
            dist = np.linalg.norm(diff, axis=1)
            face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            face_normal /= np.linalg.norm(face_normal, axis=1, keepdims=True)
            sign = np.where(np.einsum("pi,pi->p", diff, face_normal) < 0, -1.0, 1.0)
            tiny = dist < 1e-12
            unit = diff / np.where(tiny, 1.0, dist)[:, None]
            normal = np.where(tiny[:, None], face_normal, sign[:, None] * unit)
            d = sign * dist
            keep = d < within_m
            out.append((a, b, near[keep], d[keep], normal[keep], corners[keep], weights[keep]))
        return out

    def gap_m(self, x: np.ndarray) -> float:
        """Smallest signed distance between the surfaces (negative: overlapping), m; inf where
        no vertex comes within the look-up reach of the other surface."""
        gaps = [d.min() for *_, d, _, _, _ in self._pairs(x, np.inf) if len(d)]
        return float(min(gaps)) if gaps else np.inf

    def energy(self, x: np.ndarray) -> float:
        total = 0.0
        for _, _, ids, d, *_ in self._pairs(x, self.onset):
            e, _, _ = onset_penalty(self.onset - d, self.k, self.onset)
            total += float(np.dot(self.half_area[ids], e))
        return total

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        nv = self._nv
        g_surf = np.zeros((2 * nv, 3))  # gradient on the stacked surface vertices
        energy, rows, weights_all = 0.0, [], []
        for a, b, ids, d, normal, corners, weights in self._pairs(x, self.onset):
            e, de, dde = onset_penalty(self.onset - d, self.k, self.onset)
            area = self.half_area[ids]
            energy += float(np.dot(area, e))
            push = -(area * de)[:, None] * normal  # dE/dy of each vertex
            np.add.at(g_surf, a * nv + ids, push)
            for c in range(3):
                np.add.at(g_surf, b * nv + corners[:, c], -weights[:, c, None] * push)
            if hessian:
                rows.append((a * nv + ids, b * nv + corners, weights, normal))
                weights_all.append(area * dde)
        grad = (self._stacked.T @ g_surf.ravel()).reshape(-1, 3)
        if not rows:
            return energy, grad, None
        # Jacobian of each pair's d on the stacked surface coordinates, then on the nodes.
        vertex = np.concatenate([r[0] for r in rows])
        corner = np.concatenate([r[1] for r in rows])
        w = np.concatenate([r[2] for r in rows])
        n = np.concatenate([r[3] for r in rows])
        q = len(vertex)
        cols = np.concatenate([vertex[:, None], corner], axis=1)  # (Q, 4) stacked vertex ids
        coef = np.concatenate([np.ones((q, 1)), -w], axis=1)  # (Q, 4)
        data = (coef[:, :, None] * n[:, None, :]).ravel()
        col_ids = (3 * cols[:, :, None] + np.arange(3)).ravel()
        row_ids = np.repeat(np.arange(q), 12)
        J = sp.csr_matrix((data, (row_ids, col_ids)), shape=(q, 6 * nv)) @ self._stacked
        H = J.T @ sp.diags(np.concatenate(weights_all)) @ J
        return energy, grad, H


@dataclass(frozen=True)
class NewtonParams:
    """Newton solver settings.

    Attributes:
        tolerance_n: converged when the largest free nodal force imbalance is below this, N
            (well below the contact forces the dataset labels, so the surfaces stay at the
            micrometre level of a tighter tolerance while each solve ends sooner).
        stall_tolerance_n: also converged when the line search can make no more progress (the
            energy is flat to rounding, which the non-smooth contact penalty can cause) with
            the imbalance below this, N.
        max_iterations: Newton iterations before giving up.
        max_step_m: largest node displacement per iteration (steps are scaled down to it), m.
        max_backtracks: line-search halvings per iteration.
        armijo: sufficient-decrease constant of the line search.
        chord_contraction: after a full step the LU factorisation is reused while each step
            shrinks the residual below this fraction of the one before (0 disables reuse).
    """

    tolerance_n: float = 1e-4
    stall_tolerance_n: float = 1e-4
    max_iterations: int = 60
    max_step_m: float = 0.004
    max_backtracks: int = 20
    armijo: float = 1e-4
    chord_contraction: float = 0.25


@dataclass
class NewtonResult:
    """Equilibrium node positions (N, 3) m and convergence figures."""

    x: np.ndarray
    converged: bool
    iterations: int
    residual_n: float
    energy_j: float


def solve_equilibrium(
    x0: np.ndarray,
    terms: Sequence[EnergyTerm],
    free_nodes: np.ndarray,
    params: NewtonParams = NewtonParams(),
    trace: list | None = None,
) -> NewtonResult:
    """Minimise the total energy over the free nodes from x0 (fixed nodes stay where x0 has
    them). Newton with the exact Hessian (the projected, convex one where that gives no
    descent), sparse LU, a backtracking Armijo line search and a step length cap. After a
    full Newton step the factorisation is reused (chord steps, no Hessian assembly) for as
    long as each step shrinks the residual by ``params.chord_contraction``. ``trace``, if
    given, receives (residual N, step fraction, kind 'newton' | 'projected' | 'chord') per
    iteration."""
    x = np.array(x0, dtype=float)
    free_dofs = np.ravel(3 * np.flatnonzero(free_nodes)[:, None] + np.arange(3))

    def total_energy(y):
        return sum(t.energy(y) for t in terms)

    def assemble(project, hessian=True):
        energy, grad, H = 0.0, np.zeros_like(x), None
        for t in terms:
            e, g, h = t.energy_grad_hess(x, project, hessian)
            energy += e
            grad += g
            if h is not None:
                H = h if H is None else H + h
        return energy, grad.ravel()[free_dofs], H

    def factorize(H):
        try:
            H_free = sp.csc_matrix(H)[free_dofs][:, free_dofs]
            return spla.splu(H_free, permc_spec="MMD_AT_PLUS_A")
        except RuntimeError:
            return None

    def descent(lu, g_free):
        """(step, slope) from a factorisation, None if it is no descent direction."""
        if lu is None:
            return None
        step = lu.solve(-g_free)
        slope = float(np.dot(step, g_free))
        tiny = 1e-12 * np.linalg.norm(step) * np.linalg.norm(g_free)
        return (step, slope) if np.all(np.isfinite(step)) and slope < -tiny else None

    def line_search(energy, found):
        """Step fraction meeting the Armijo condition (capped step length), None if none."""
        step, slope = found
        biggest = np.linalg.norm(step.reshape(-1, 3), axis=1).max()
        alpha = min(1.0, params.max_step_m / biggest) if biggest > 0 else 1.0
        for _ in range(params.max_backtracks):
            x_try = x.copy()
            x_try.ravel()[free_dofs] += alpha * step
            if total_energy(x_try) <= energy + params.armijo * alpha * slope:
                return alpha
            alpha *= 0.5
        return None

    def gradient_step(g_free):
        return -g_free, -float(np.dot(g_free, g_free))

    residual, energy, lu, chord_from = np.inf, np.inf, None, None
    for it in range(params.max_iterations + 1):
        chord = chord_from is not None
        energy, g_free, H = assemble(project=False, hessian=not chord)
        residual = float(np.abs(g_free).max()) if len(g_free) else 0.0
        if residual < params.tolerance_n:
            return NewtonResult(x, True, it, residual, energy)
        if it == params.max_iterations:
            break
        found = (
            descent(lu, g_free)
            if chord and residual < params.chord_contraction * chord_from
            else None
        )
        alpha = line_search(energy, found) if found else None
        kind = "chord"
        if alpha is None or alpha < 1.0:
            if chord:  # the old factorisation no longer contracts: a full Newton step
                energy, g_free, H = assemble(project=False)
            kind = "newton"
            lu = factorize(H)
            found = descent(lu, g_free)
            alpha = line_search(energy, found) if found else None
            if alpha is None:
                kind = "projected"
                lu = factorize(assemble(project=True)[2])
                found = descent(lu, g_free) or gradient_step(g_free)
                alpha = line_search(energy, found)
        if alpha is None:
            if residual < params.stall_tolerance_n:
                return NewtonResult(x, True, it, residual, energy)
            break
        if trace is not None:
            trace.append((residual, alpha, kind))
        chord_from = residual if alpha == 1.0 and kind != "projected" else None
        x = x.copy()
        x.ravel()[free_dofs] += alpha * found[0]
    return NewtonResult(x, False, it, residual, energy)
