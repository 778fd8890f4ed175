"""Quasi-static hyperelastic finite elements: the energy terms' protocol, compressible
neo-Hookean tetrahedra, unilateral cables through embedded points and gravity. Contact terms
are in `contact_terms`, the solver in `newton`.

Energy terms share one small protocol: ``energy(x)`` returns the energy (J) of node positions
``x`` (N, 3) in m (``inf`` where inadmissible, e.g. an inverted element), and
``energy_grad_hess(x, project, hessian)`` returns (energy, gradient (N, 3) in N, Hessian as a
scipy sparse (3N, 3N) matrix in N/m, made positive semi-definite when ``project`` is true; None
where it is zero or not asked for). Degrees of freedom are ordered node-major (3*node + axis).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.sparse as sp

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
    """Cofactor matrices (E, 3, 3) of F (E, 3, 3): det(F) F^-T, its rows r1 x r2, r2 x r0 and
    r0 x r1 of F's rows r0, r1, r2, written out on F's nine components (a few whole-array
    products instead of np.cross's axis handling)."""
    f0, f1, f2, f3, f4, f5, f6, f7, f8 = F.reshape(-1, 9).T
    out = np.empty((9, len(F)))
    out[0], out[1], out[2] = f4 * f8 - f5 * f7, f5 * f6 - f3 * f8, f3 * f7 - f4 * f6
    out[3], out[4], out[5] = f7 * f2 - f8 * f1, f8 * f0 - f6 * f2, f6 * f1 - f7 * f0
    out[6], out[7], out[8] = f1 * f5 - f2 * f4, f2 * f3 - f0 * f5, f0 * f4 - f1 * f3
    return out.T.reshape(-1, 3, 3)


def _det(F: np.ndarray, cofactor: np.ndarray | None = None) -> np.ndarray:
    """Determinants (E,) of F (E, 3, 3): its first row dotted with its cofactor's
    (``cofactor``: F's, where the caller has it)."""
    if cofactor is None:
        f = F.reshape(-1, 9).T
        first = np.stack(
            [f[4] * f[8] - f[5] * f[7], f[5] * f[6] - f[3] * f[8], f[3] * f[7] - f[4] * f[6]],
            axis=1,
        )
    else:
        first = np.ascontiguousarray(cofactor[:, 0])  # einsum sums as it does for the stack
    return np.einsum("ei,ei->e", F[:, 0], first)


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
        coo = pattern.tocoo()
        self._rows, self._cols = coo.row, coo.col
        # Position of each element entry among the pattern's sorted entries, for the assembly.
        order = np.lexsort((cols, rows))
        key = rows[order] * n_dof + cols[order]
        starts = np.r_[0, np.flatnonzero(np.diff(key)) + 1]
        slot = np.zeros(len(rows), dtype=np.int64)
        slot[order] = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(key)]))
        self._n_dof = n_dof
        self._assembly = sp.csr_matrix(
            (np.ones(len(slot)), (slot, np.arange(len(slot)))), shape=(len(starts), len(slot))
        )  # element Hessian entries -> CSR data (sums the shared entries)
        # The same for entries laid out with the two nodes swapped, [e, l, p, k, q] for the
        # element entry [e, k, p, l, q]: the Hessian's c-term comes in that layout.
        swap = np.arange(E * 144).reshape(E, 4, 3, 4, 3).transpose(0, 3, 2, 1, 4).ravel()
        self._assembly_swapped = self._assembly[:, swap].tocsr()
        # The mu-term, V mu (g_k . g_l) I per node pair, does not depend on the nodes.
        mu_blocks = np.zeros((E, 4, 3, 4, 3))
        for a in range(3):
            mu_blocks[:, :, a, :, a] = (self.volume_m3 * mu_pa)[:, None, None] * self._gg
        self._mu_data = self._assembly @ mu_blocks.ravel()
        # vec(F) of every element as one sparse map of the nodes (its transpose maps vec(P)
        # back to nodal forces): F[e, i, j] = sum_k x[tets[e, k], i] g[e, k, j].
        e_i_j = 9 * np.arange(E)[:, None, None] + 3 * np.arange(3)[:, None] + np.arange(3)
        rows = np.broadcast_to(e_i_j[:, None], (E, 4, 3, 3))
        cols = np.broadcast_to((3 * tets)[:, :, None, None] + np.arange(3)[:, None], (E, 4, 3, 3))
        vals = np.broadcast_to(self.g[:, :, None, :], (E, 4, 3, 3))
        self._F_map = sp.csr_matrix(
            (vals.ravel(), (rows.ravel(), cols.ravel())), shape=(9 * E, n_dof)
        )
        self._F_map_T = self._F_map.T.tocsr()

    def deformation_gradient(self, x: np.ndarray) -> np.ndarray:
        """F (E, 3, 3) of node positions x (N, 3)."""
        return (self._F_map @ x.ravel()).reshape(-1, 3, 3)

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
        C = _cofactor(F)
        J = _det(F, C)
        if np.any(J <= 0):
            raise FloatingPointError("inverted element in gradient evaluation")
        lnJ = np.log(J)
        mu, lam = self.mu, self.lam
        psi = 0.5 * mu * (np.einsum("eij,eij->e", F, F) - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2
        G = C / J[:, None, None]  # F^-T
        P = mu * (F - G) + (lam * lnJ)[:, None, None] * G
        V = self.volume_m3
        grad = self._F_map_T @ (V[:, None, None] * P).ravel()
        if not hessian:
            return float(np.dot(V, psi)), grad.reshape(-1, 3), None
        if project:
            HF = self._stress_derivative(F, G, lnJ, project)
            He = V[:, None, None] * (self.B.transpose(0, 2, 1) @ HF @ self.B)
            data = self._assembly @ He.ravel()
        else:
            # Node-pair blocks K_kl = V [mu (g_k.g_l) I + c h_l h_k^T + lam h_k h_l^T], h = G g:
            # the mu-term is constant; the c-term's entry [k, p, l, q] is c' h_lp h_kq, the
            # outer product h_c h^T laid out with k and l swapped (its own assembly map).
            h = self.g @ G.transpose(0, 2, 1)  # (E, 4, 3): h[e, k, a] = (G g_k)_a
            h_lam = (V * lam)[:, None, None] * h
            h_c = (V * (mu - lam * lnJ))[:, None, None] * h
            lam_term = np.einsum("ekp,elq->ekplq", h_lam, h).ravel()
            c_term = np.einsum("ekp,elq->ekplq", h_c, h).ravel()
            data = self._assembly @ lam_term + self._assembly_swapped @ c_term + self._mu_data
        # COO in the pattern's sorted order: what the solver's banded assembly reads.
        H = sp.coo_matrix((data, (self._rows, self._cols)), shape=(self._n_dof, self._n_dof))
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
        # A point on an element's face or edge has weights within rounding of zero on the
        # other corners: zero, so it couples only the nodes it lies between.
        bary = np.where(np.abs(bary) < 1e-9, 0.0, bary)
        bary = bary / bary.sum(axis=1, keepdims=True)
        points = np.repeat(np.arange(len(tet_ids)), 4)
        on = bary.ravel() != 0
        node_ids = tets[tet_ids].ravel()[on]
        self.nodes, local = np.unique(node_ids, return_inverse=True)
        self.W = np.zeros((len(tet_ids), len(self.nodes)))
        np.add.at(self.W, (points[on], local), bary.ravel()[on])
        self.k = stiffness_n_m
        self.free_length_m = free_length_m
        self._dofs = (3 * self.nodes[:, None] + np.arange(3)).ravel()  # sorted
        self._indices = np.tile(self._dofs, len(self._dofs))
        # The Hessian less its rank-one part is sum_s D_s^T A_s D_s over the segments, with D_s
        # the weights of segment s's end less those of its start: it couples the node pairs
        # (a, b) that share a segment, with coefficients D[s, a] D[s, b].
        D = np.diff(self.W, axis=0)
        a, b = np.nonzero(np.abs(D).T @ np.abs(D))
        self._pair_coef = D[:, a] * D[:, b]  # (segments, pairs)
        xyz = np.arange(3)
        # Flat and int32, as COO keeps them: the same arrays at every evaluation.
        rows = (3 * self.nodes[a][:, None, None] + xyz[:, None]).repeat(3, axis=2)
        cols = (3 * self.nodes[b][:, None, None] + xyz[None, :]).repeat(3, axis=1)
        self._pair_rows, self._pair_cols = (
            rows.ravel().astype(np.int32),
            cols.ravel().astype(np.int32),
        )
        self._pair_local = (a, b)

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

    def free_length_gradient(self, x: np.ndarray) -> np.ndarray:
        """How the energy gradient changes per metre of free length (N, 3), N/m: -k dL/dx
        while the cable is taut, zero while slack."""
        _, grad, _, _ = self._parts(x, False)
        stretch = self.length(x) - self.free_length_m
        return -grad / stretch if stretch > 0 else grad

    def _parts(self, x: np.ndarray, hessian: bool):
        """(energy, gradient, the segments' 3x3 Hessian blocks A_s (S, 3, 3) (the Hessian less
        its rank-one part on the points), that part's column on the cable's dofs: sqrt(k)
        dL/dx); the last two None when slack or not asked for."""
        p = self.W @ x[self.nodes]
        seg = np.diff(p, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        stretch = seg_len.sum() - self.free_length_m
        grad = np.zeros_like(x)
        if stretch <= 0:
            return 0.0, grad, None, None
        tension = self.k * stretch
        u = seg / seg_len[:, None]
        dL = np.zeros_like(p)
        dL[:-1] -= u
        dL[1:] += u
        dL_nodes = self.W.T @ dL
        grad[self.nodes] = tension * dL_nodes
        if not hessian:
            return 0.5 * self.k * stretch**2, grad, None, None
        A = tension * (np.eye(3) - np.einsum("si,sj->sij", u, u)) / seg_len[:, None, None]
        column = np.sqrt(self.k) * dL_nodes.ravel()
        return 0.5 * self.k * stretch**2, grad, A, column

    def _pair_blocks(self, A: np.ndarray) -> np.ndarray:
        """The 3x3 blocks (pairs, 3, 3) of the coupled node pairs from the segments' A_s."""
        return (self._pair_coef.T @ A.reshape(len(A), 9)).reshape(-1, 3, 3)

    def _csr(self, block: np.ndarray, n_dof: int) -> sp.csr_matrix:
        """A dense block on the cable's degrees of freedom, laid out directly as CSR rows."""
        row_sizes = np.zeros(n_dof + 1, dtype=np.int64)
        row_sizes[self._dofs + 1] = len(self._dofs)
        return sp.csr_matrix(
            (block.ravel(), self._indices, np.cumsum(row_sizes)), shape=(n_dof, n_dof)
        )

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        energy, grad, A, column = self._parts(x, hessian)
        if A is None:
            return energy, grad, None
        n = len(self.nodes)
        block = np.zeros((n, 3, n, 3))
        a, b = self._pair_local
        block[a, :, b, :] = self._pair_blocks(A)
        return (
            energy,
            grad,
            self._csr(block.reshape(3 * n, 3 * n) + np.outer(column, column), x.size),
        )

    def energy_grad_hess_split(self, x: np.ndarray, project: bool = True):
        """As energy_grad_hess, with the Hessian as (sparse part, column (3N, 1)): the
        rank-one part k dL dL^T, which couples the whole cable, kept apart for the solver; the
        rest as COO on the node pairs that share a segment."""
        energy, grad, A, column = self._parts(x, True)
        if A is None:
            return energy, grad, None, None
        full = np.zeros((x.size, 1))
        full[self._dofs, 0] = column
        coupled = sp.coo_matrix(
            (self._pair_blocks(A).ravel(), (self._pair_rows, self._pair_cols)),
            shape=(x.size, x.size),
        )
        return energy, grad, coupled, full


class NodeBlock:
    """An energy term of the nodes [start, start + n_nodes) of a larger system of n_total nodes
    (one finger of two solved together)."""

    def __init__(self, term: EnergyTerm, start: int, n_nodes: int, n_total: int):
        self.term, self.start, self.stop = term, start, start + n_nodes
        self._n_dof = 3 * n_total
        self._placed: tuple = (None, None, None, None)  # the term's last COO indices, placed

    def energy(self, x: np.ndarray) -> float:
        return self.term.energy(x[self.start : self.stop])

    def _place(self, x: np.ndarray, g: np.ndarray, H: sp.spmatrix | None):
        """The term's gradient and Hessian placed in the whole system."""
        grad = np.zeros_like(x)
        grad[self.start : self.stop] = g
        if H is not None:  # COO: placed without sorting, and the banded assembly reads COO
            H = H.tocoo()
            row, col, placed_row, placed_col = self._placed
            if row is not H.row or col is not H.col:  # a term of fixed pattern: placed once
                offset = 3 * self.start
                placed_row, placed_col = H.row + offset, H.col + offset
                self._placed = (H.row, H.col, placed_row, placed_col)
            H = sp.coo_matrix((H.data, (placed_row, placed_col)), shape=(self._n_dof, self._n_dof))
        return grad, H

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        e, g, H = self.term.energy_grad_hess(x[self.start : self.stop], project, hessian)
        return (e, *self._place(x, g, H))

    def energy_grad_hess_split(self, x: np.ndarray, project: bool = True):
        """The term's split Hessian (see Cable) where it has one, placed in the system."""
        split = getattr(self.term, "energy_grad_hess_split", None)
        if split is None:
            return (*self.energy_grad_hess(x, project), None)
        e, g, H, columns = split(x[self.start : self.stop], project)
        grad, H = self._place(x, g, H)
        if columns is not None:
            placed = np.zeros((self._n_dof, columns.shape[1]))
            placed[3 * self.start : 3 * self.stop] = columns
            columns = placed
        return e, grad, H, columns
