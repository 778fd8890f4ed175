"""Contact energy terms (the `fem` protocol): signed-distance contact with a rigid object
through a C2 onset penalty, lagged Coulomb friction, and frictionless contact between two
embedded surfaces (the fingers' contact with each other)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import trimesh

from moecare_tasks.moe.fem import SdfFunction
from moecare_tasks.moe.memo import IdentityMemo
from perception.open3d_pool import o3d

SDF_LIPSCHITZ = 1.5
"""How much a signed distance field may change per metre of motion where an exact one changes
by at most 1: a margin for the approximate fields (ellipsoids) when bounding distances."""


def may_come_within(distances_m: np.ndarray, moved_m, within_m: float) -> np.ndarray:
    """Indices of the points that may be closer than within_m to a field after moving by
    moved_m (one for all or per point) relative to it, given their distances before: d -
    SDF_LIPSCHITZ moved < within_m (the others are surely not)."""
    return np.flatnonzero(distances_m - SDF_LIPSCHITZ * np.asarray(moved_m) < within_m)


REFERENCE_MOVE_M = 0.005
"""SdfContact's reference moves to the points once they are this far from it, m."""

MAX_SPLIT_PAIRS = 48
"""The fingers' contact gives the solver its Hessian as low-rank columns up to this many
touching vertex-triangle pairs (each a column the banded solve adds by the Woodbury identity)."""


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


def point_weights(embed: sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """Each point's nodes and weights (P, K) of an embed (3P, 3N) that moves each coordinate of
    a point alike, kron(W, I3) as fem.embedding_matrix makes it (points with fewer than K
    nodes padded with weight 0); ValueError otherwise."""
    csr = sp.csr_matrix(embed)
    csr.sort_indices()
    counts = np.diff(csr.indptr)
    per_point = counts.reshape(-1, 3)
    if not np.all(per_point == per_point[:, :1]):
        raise ValueError("the embed must move each coordinate of a point alike: kron(W, I3)")
    row = np.repeat(np.arange(len(counts)), counts)
    point, coordinate = row // 3, row % 3
    slot = np.arange(csr.nnz) - np.repeat(csr.indptr[:-1], counts)
    nodes = np.zeros((len(per_point), int(per_point.max(initial=0))), dtype=np.int64)
    weights = np.zeros(nodes.shape)
    nodes[point, slot] = csr.indices // 3
    weights[point, slot] = csr.data
    alike = (csr.indices % 3 == coordinate) & (nodes[point, slot] == csr.indices // 3)
    if not (np.all(alike) and np.all(weights[point, slot] == csr.data)):
        raise ValueError("the embed must move each coordinate of a point alike: kron(W, I3)")
    return nodes, weights


def _embedding_parts(embed: sp.spmatrix) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """An embed's transpose and its points' nodes and weights (`point_weights`)."""
    return (embed.T.tocsr(), *point_weights(embed))


# The fingers' surface embeds are made once, and their contact terms anew for every solve.
_embedding = IdentityMemo(_embedding_parts)


def _embedded_blocks(
    nodes: np.ndarray, weights: np.ndarray, blocks: np.ndarray, n_dof: int
) -> sp.coo_matrix:
    """The (n_dof, n_dof) Hessian on the nodes of points with (P, 3, 3) Hessian blocks, each
    point embedded with weights (P, K) at nodes (P, K): sum_p (w_p w_p^T) kron B_p, as COO."""
    xyz = np.arange(3)
    values = (weights[:, :, None] * weights[:, None, :])[:, :, :, None, None] * blocks[
        :, None, None
    ]
    rows = 3 * nodes[:, :, None, None, None] + xyz[:, None]
    cols = 3 * nodes[:, None, :, None, None] + xyz
    shape = values.shape
    return sp.coo_matrix(
        (
            values.ravel(),
            (np.broadcast_to(rows, shape).ravel(), np.broadcast_to(cols, shape).ravel()),
        ),
        shape=(n_dof, n_dof),
    )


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

    ``reference``: points (P, 3) and lower bounds of their distances (P,), where the field
    was looked at already: only the points that may have come within reach of the penalty
    since are queried. ``exact_within_m``: `distances` are exact up to this, m.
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
        reference: tuple[np.ndarray, np.ndarray] | None = None,
        exact_within_m: float = np.inf,
    ):
        self.embed = embed
        self._embed_T, self._point_nodes, self._point_weights = _embedding(embed)
        self.area = area_m2
        self.sdf = sdf
        self.k_rigid = rigid_stiffness_pa_m
        self.h = layer_thickness_m
        self.k_layer = layer_stiffness_pa_m if layer_thickness_m > 0 else 0.0
        self.onset = onset_m
        self._reach = max(self.h, onset_m)
        self.exact_within_m = exact_within_m
        self._ref_points, self._ref_d = reference if reference is not None else (None, None)
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def points(self, x: np.ndarray) -> np.ndarray:
        return (self.embed @ x.ravel()).reshape(-1, 3)

    def _distances(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances and normals at points y, evaluating the SDF only where the penalty
        can act: a point that was at least d_ref away at the reference positions and has moved
        by u is at least d_ref - SDF_LIPSCHITZ u away, so points further than that get d = inf
        and no force. Exact, and cheap for mesh objects far from most of the finger. Once the
        points have moved more than REFERENCE_MOVE_M, they are the reference: the distances
        looked up there and the others' bounds. The last points' answer is kept: the solver
        asks again at the step its line search accepted."""
        last = self._last
        if last is not None and np.array_equal(last[0], y):
            return last[1], last[2]
        d, n = self._evaluated(y)
        for kept in (d, n):
            kept.setflags(write=False)  # shared with the next call's answer
        self._last = (y.copy(), d, n)
        return d, n

    def _evaluated(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._ref_points is None:
            d, n = self.sdf(y)
            self._ref_points, self._ref_d = y.copy(), d
            return d, n
        moved = np.linalg.norm(y - self._ref_points, axis=1)
        near = may_come_within(self._ref_d, moved, self._reach + 0.001)
        d = np.full(len(y), np.inf)
        n = np.zeros_like(y)
        if len(near):
            d[near], n[near] = self.sdf(y[near])
        if moved.max() > REFERENCE_MOVE_M:
            bound = self._ref_d - SDF_LIPSCHITZ * moved
            bound[near] = d[near]
            self._ref_points, self._ref_d = y.copy(), bound
        return d, n

    def distances(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (P,) of the points at nodes x, exact up to ``exact_within_m`` and
        lower bounds above it beyond, and their normals (P, 3; zero where bounded)."""
        y = self.points(x)
        d, n = self._distances(y)
        far = np.flatnonzero(np.isinf(d))
        if len(far) == 0:
            return d, n
        d, n = d.copy(), n.copy()
        moved = np.linalg.norm(y[far] - self._ref_points[far], axis=1)
        d[far] = self._ref_d[far] - SDF_LIPSCHITZ * moved
        look = far[d[far] <= self.exact_within_m]
        if len(look):
            d[look], n[look] = self.sdf(y[look])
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
        """Signed distances (P,) as `distances` gives them and forces on the points from the
        object (P, 3), N."""
        d, n = self.distances(x)
        _, de, _ = self._pressure_terms(d)
        return d, -(self.area * de)[:, None] * n

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        d, n = self._distances(self.points(x))
        e, de, dde = self._pressure_terms(d)
        g_pts = (self.area * de)[:, None] * n
        grad = self._embed_T @ g_pts.ravel()
        active = np.flatnonzero(dde > 0)
        if len(active) == 0 or not hessian:
            return float(np.dot(self.area, e)), grad.reshape(-1, 3), None
        blocks = (self.area[active] * dde[active])[:, None, None] * np.einsum(
            "pi,pj->pij", n[active], n[active]
        )
        H = _embedded_blocks(
            self._point_nodes[active], self._point_weights[active], blocks, self.embed.shape[1]
        )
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
        self._embed_T = self.embed.T.tocsr()
        _, nodes, weights = _embedding(embed)
        self._point_nodes, self._point_weights = nodes[ids], weights[ids]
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
        grad = (self._embed_T @ self._point_gradient(u, s).ravel()).reshape(-1, 3)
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
        H = _embedded_blocks(self._point_nodes, self._point_weights, blocks, self.embed.shape[1])
        return energy, grad, H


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
        self._last: tuple[np.ndarray, list] | None = None
        self._faces_o3d = o3d.core.Tensor(self.faces.astype(np.uint32))

    def _surfaces(self, x: np.ndarray) -> list[np.ndarray]:
        return [(E @ x.ravel()).reshape(-1, 3) for E in self.embeds]

    def _pairs(self, x: np.ndarray, within_m: float) -> list:
        """Per direction (a, b): vertex ids of surface a, their signed distances d (m) to
        surface b, unit normals, the closest triangles' corner ids and barycentric weights,
        for the vertices with d < within_m that lie near b's bounding box. The last nodes'
        pairs are kept, all of them (the solver asks again at the step its line search
        accepted, and the fingers' gap asks at the same nodes)."""
        last = self._last
        if last is None or not np.array_equal(last[0], x):
            last = self._last = (x.copy(), self._found_pairs(x))
        if within_m == np.inf:
            return last[1]
        out = []
        for a, b, ids, d, *rest in last[1]:
            keep = d < within_m
            out.append((a, b, ids[keep], d[keep], *(r[keep] for r in rest)))
        return out

    def _found_pairs(self, x: np.ndarray) -> list:
        y = self._surfaces(x)
        out = []
        for a, b in ((0, 1), (1, 0)):
            lo, hi = y[b].min(axis=0) - self.reach, y[b].max(axis=0) + self.reach
            near = np.flatnonzero(np.all((y[a] > lo) & (y[a] < hi), axis=1))
            if len(near) == 0:
                continue
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(y[b].astype(np.float32)), self._faces_o3d)
            query = o3d.core.Tensor(y[a][near].astype(np.float32))
            # One thread: a few dozen points, where TBB's threads cost more than they gain.
            found = scene.compute_closest_points(query, nthreads=1)
            face = found["primitive_ids"].numpy().astype(np.int64)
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
            out.append((a, b, near, sign * dist, normal, corners, weights))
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

    def _parts(self, x: np.ndarray, hessian: bool):
        """(energy, gradient, J, w): the Hessian is J^T diag(w) J with J (Q, 3N) the pairs'
        distance Jacobian on the nodes and w >= 0 (J and w None without pairs or Hessian)."""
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
            return energy, grad, None, None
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
        return energy, grad, J, np.concatenate(weights_all)

    def energy_grad_hess(self, x: np.ndarray, project: bool = True, hessian: bool = True):
        energy, grad, J, w = self._parts(x, hessian)
        if J is None:
            return energy, grad, None
        return energy, grad, J.T @ sp.diags(w) @ J

    def energy_grad_hess_split(self, x: np.ndarray, project: bool = True):
        """As energy_grad_hess, with the Hessian as (None, columns C (3N, Q)): H = C C^T, one
        column per touching pair (a few where the fingers meet), which couples the two
        fingers; as a sparse matrix (C None) where there are more than MAX_SPLIT_PAIRS."""
        energy, grad, J, w = self._parts(x, True)
        if J is None:
            return energy, grad, None, None
        if J.shape[0] > MAX_SPLIT_PAIRS:
            return energy, grad, J.T @ sp.diags(w) @ J, None
        return energy, grad, None, (sp.diags(np.sqrt(w)) @ J).T.toarray()
