"""The two-finger MOE: parameters, meshes, tendons, and quasi-static solves against an object.

MOE frame: origin at the centre of the base plane (where the fingers meet the wrist), fingers
along +z to their tips, finger centre lines at x = -/+ finger_spacing_m / 2 (finger 0 at -x),
y = 0. The wrist camera looks from the -y side towards +z, so the red markers sit on each
finger's -y face. Tendon displacements are ordered [finger0 x-pair, finger0 y-pair, finger1
x-pair, finger1 y-pair]; a positive value shortens the pair's + tendon (at +x or +y of the
finger's centre line) and pays out the - tendon by as much (it goes slack as the finger bends),
so a positive x-pair displacement bends that finger towards +x.

Each finger is solved on its own while the two are apart; fingers that come within the contact
onset of each other (bent together by their tendons, or one pushed into the other by the
object) are solved as one system with frictionless contact between their surfaces, which adds
no net force at the wrist. Contact with the object may have Coulomb friction
(``ContactSpec.friction_coefficient``), lagged: each solve's friction is anchored where the
warm state's contact points were, moved with the object.

Contact labels: a fine vertex is in contact when its signed distance to the object is at most
``layer_thickness_m + label_tolerance_m`` (it touches the rigid surface or its compliant layer,
within the tolerance; default 0.5 mm). The reported wrench is the total force the object
applies to the MOE and its torque about the MOE origin (MOE frame): what a wrist sensor reads
after taring out the MOE's own weight.

Over 800 lines for a reason: the one-finger solve and the two-finger model with its free-shape
caches (the tendon grid, the reuse of the nearest gravity's shape and of the last
factorisations) and its second finger's press elsewhere are one model whose parts share its
state and its invariants (one mesh translated, uniform gravity); the parameters are in
moe.params, the finite-element terms and the solver in moe.fem, moe.contact_terms and
moe.newton.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from moecare_tasks.moe.contact_terms import LaggedFriction, SdfContact, SurfaceContact
from moecare_tasks.moe.distance_bounds import VertexGroups
from moecare_tasks.moe.fem import (
    Cable,
    Gravity,
    NeoHookean,
    NodeBlock,
    SdfFunction,
    embedding_matrix,
    lame_parameters,
    lumped_masses,
)
from moecare_tasks.moe.finger_mesh import FingerMesh, build_finger_mesh, locate_points
from moecare_tasks.moe.newton import (
    factorize_hessian,
    free_dofs_of,
    solve_equilibrium,
)
from moecare_tasks.moe.params import FingerParams, MoeParams
from perception import poses

XC330_TICKS_PER_REV = 4096


WARM_START_MAX_PENETRATION_M = 0.00025
"""A warm-started contact solve leaving a surface point deeper than this inside the object is
solved again from the free shape, m (pressed points rest tens of microns inside; a warm start
from a far-off shape can leave the finger straddling a thin part with points trapped)."""

NEIGHBOUR_GRAVITY_M_S2 = 1.0
"""A free solve missing the cache starts from the cached free shape of the same tendon state
under a gravity at most this far from its own (MOE frame), m/s^2: the wrist has turned a few
degrees since, which moves the fingers by microns to tens of microns."""

FREE_FACTORS_KEPT = 8
"""Free-solve factorisations kept, one per tendon pair (the latest pairs)."""

PRESS_FACTOR_REACH_M = 0.0005
"""A finger's press solve begins with a chord step with its last press's factorisation where
its start is within this of where that one ended (one node's largest coordinate change), m."""

JOINT_RAMP_STEP_M = 0.004
"""Two free fingers that would touch are brought together by ramping the tendons from where
they are apart in steps of at most this much tendon displacement, m."""


@dataclass(frozen=True)
class ContactSpec:
    """A rigid object to press against.

    Attributes:
        sdf: signed distance field in the MOE frame, ``sdf(points (N, 3)) -> (d (N,), n (N, 3))``.
        layer_thickness_m: compliant layer (hair) over the object; 0 for a bare surface.
        layer_stiffness_pa_m: the layer's pressure per metre of compression (much softer than
            the rigid contact), Pa/m.
        friction_coefficient: Coulomb friction of the fingers on the object (0: frictionless).
            Friction is lagged: it acts from the second solve of a contact on, against the
            slip since the warm state's solve (see MoeModel.solve's ``object_motion``).
        exact_distance_m: the solve's surface distances are exact up to this (or up to the
            contact labels' reach, if that is farther) and lower bounds beyond it, which
            spares the field's queries far from the object; inf: exact everywhere (the
            dataset's labels), m.
    """

    sdf: SdfFunction
    layer_thickness_m: float = 0.0
    layer_stiffness_pa_m: float = 2e6
    friction_coefficient: float = 0.0
    exact_distance_m: float = np.inf


@dataclass(frozen=True)
class SolveState:
    """What a quasi-static trajectory carries from one solve to the next (MOE frame).

    Attributes:
        nodes_m: coarse node positions of each finger (the warm start), m.
        tendon_displacement_m: (4,) the tendon state solved, m.
        contact_points_m: (V, 3) fine-surface vertices where the object pressed them, m, and
        normal_force_n: (V, 3) the object's normal force on each, N; both None without
            contact. The next solve's friction is anchored there.
        fingers_touching: whether the fingers were within the contact onset of each other
            (the next press solves them together at once).
    """

    nodes_m: tuple[np.ndarray, ...]
    tendon_displacement_m: np.ndarray
    contact_points_m: np.ndarray | None = None
    normal_force_n: np.ndarray | None = None
    fingers_touching: bool = False

    def extrapolated(self, previous: SolveState, ratio: float) -> SolveState:
        """A predictor for the next solve of a trajectory: this state's nodes plus ``ratio``
        times their change from ``previous`` (an inverted start is replaced by the free shape
        in solve); the friction anchors stay this state's."""
        pairs = zip(self.nodes_m, previous.nodes_m, strict=True)
        nodes = tuple(a + ratio * (a - b) for a, b in pairs)
        return dataclasses.replace(self, nodes_m=nodes)


@dataclass(frozen=True)
class SolveResult:
    """One quasi-static solve of both fingers (all positions in the MOE frame).

    Attributes:
        surface_m: (V, 3) fine-surface vertices (finger 0 first).
        contact_label: (V,) bool, see the module docstring.
        surface_distance_m: (V,) signed distance of each vertex to the object (inf without one;
            a lower bound beyond the contact's ``exact_distance_m``).
        contact_force_n: (V, 3) force the object applies at each vertex, N.
        net_force_n, net_torque_nm: (3,) total contact force on the MOE and its torque about the
            MOE origin.
        marker_m: (2 * n_markers, 3) marker positions (finger 0 first).
        converged: both fingers reached the residual tolerance.
        iterations: Newton iterations of this solve, summed over its free, contact and joint
            solves.
        residual_n: largest free nodal force imbalance left, N.
        max_penetration_m: deepest vertex inside the rigid object (0 when none).
        tendon_tension_n: (8,) cable tensions, [f0 +x, f0 -x, f0 +y, f0 -y, f1 ...], N.
        min_det_f: smallest det F over all elements (> 0: nothing inverted).
        finger_gap_m: smallest signed distance between the two fingers (negative: overlapping;
            inf while they are more than about a millimetre apart), m.
        state: warm start for the next solve.
    """

    surface_m: np.ndarray
    contact_label: np.ndarray
    surface_distance_m: np.ndarray
    contact_force_n: np.ndarray
    net_force_n: np.ndarray
    net_torque_nm: np.ndarray
    marker_m: np.ndarray
    converged: bool
    iterations: int
    residual_n: float
    max_penetration_m: float
    tendon_tension_n: np.ndarray
    min_det_f: float
    finger_gap_m: float
    state: SolveState


def _nearest_gravity(cache: OrderedDict, key: tuple):
    """The value in a free-shape cache (keys: (..., gravity tuple or None)) with the same key
    but for a gravity within NEIGHBOUR_GRAVITY_M_S2 of ``key``'s, the nearest; None if none."""
    head, g_key = key[:-1], key[-1]
    if g_key is None:
        return None
    best, best_gap = None, NEIGHBOUR_GRAVITY_M_S2
    for other, value in cache.items():
        if other[:-1] != head or other[-1] is None:
            continue
        gap = float(np.linalg.norm(np.subtract(other[-1], g_key)))
        if gap <= best_gap:
            best, best_gap = value, gap
    return best


def _grid_parent(index: tuple[int, int]) -> tuple[int, int]:
    """The free-shape grid's neighbour one step towards (0, 0) along the larger index."""
    i, j = index
    return (i - int(np.sign(i)), j) if abs(i) >= abs(j) else (i, j - int(np.sign(j)))


def servo_angle_to_displacement(angle_rad: np.ndarray, params: FingerParams) -> np.ndarray:
    """Tendon displacement (m) of servo angles (rad) from the calibrated zero."""
    return params.spool_radius_m * np.asarray(angle_rad, dtype=float)


def servo_ticks_to_displacement(ticks: np.ndarray, params: FingerParams) -> np.ndarray:
    """Tendon displacement (m) of XC330 position ticks (4096 per revolution) from zero."""
    angle = 2.0 * np.pi * np.asarray(ticks, dtype=float) / XC330_TICKS_PER_REV
    return servo_angle_to_displacement(angle, params)


@dataclass
class _FingerSolve:
    nodes: np.ndarray
    converged: bool
    iterations: int
    residual_n: float
    tensions: np.ndarray
    factor: object | None = None


class _Finger:
    """One finger body: FEM terms at a fixed place in the MOE frame."""

    def __init__(self, mesh: FingerMesh, offset_x_m: float, p: MoeParams):
        fp = p.finger
        shift = np.array([offset_x_m, 0.0, 0.0])
        self.rest = mesh.nodes_m + shift
        self.free = ~mesh.fixed_nodes
        mu, lam = lame_parameters(fp.youngs_modulus_pa, fp.poisson_ratio)
        self.elastic = NeoHookean(self.rest, mesh.tets, mu, lam)
        self.mass = lumped_masses(self.rest, mesh.tets, fp.density_kg_m3)
        self.surface_embed = embedding_matrix(
            mesh.surface_tet, mesh.surface_bary, mesh.tets, len(self.rest)
        )
        self.area = mesh.vertex_area_m2
        # The channels bend where the elements do: their points are at the node layers below
        # the anchor and at the anchor, so each segment lies in one layer of cells and a cable
        # couples the nodes of two neighbouring layers only (the elastic Hessian's band).
        layers = np.linspace(0.0, fp.length_m, fp.coarse_cells_along + 1)
        z = np.r_[layers[layers < fp.tendon_anchor_m - 1e-9], fp.tendon_anchor_m]
        self.cables = []  # order: +x, -x, +y, -y
        for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
            pts = np.zeros((len(z), 3))
            pts[:, axis] = sign * fp.tendon_offset_m
            pts[:, 2] = z
            tet, bary = locate_points(mesh.nodes_m, mesh.tets, pts)
            self.cables.append(Cable(tet, bary, mesh.tets, fp.tendon_stiffness_n_m, 0.0))
        self.rest_cable_length = [c.length(self.rest) for c in self.cables]
        self.newton = p.newton

    def surface(self, nodes: np.ndarray) -> np.ndarray:
        return (self.surface_embed @ nodes.ravel()).reshape(-1, 3)

    def terms(self, pair_m: np.ndarray, gravity: np.ndarray | None, contact_terms: list) -> list:
        """Energy terms of the finger: elasticity, its four cables (+x, -x, +y, -y), then
        gravity where given and the contact terms (object contact, friction)."""
        terms = [self.elastic]
        for i, cable in enumerate(self.cables):
            pull = pair_m[i // 2] * (1.0 if i % 2 == 0 else -1.0)
            terms.append(cable.with_free_length(self.rest_cable_length[i] - pull))
        if gravity is not None:
            terms.append(Gravity(self.mass, gravity))
        return terms + list(contact_terms)

    def solve(
        self,
        pair_m: np.ndarray,
        gravity: np.ndarray | None,
        contact_terms: list,
        x0: np.ndarray,
        factor: object | None = None,
        min_iterations: int = 0,
    ) -> _FingerSolve:
        """The finger's equilibrium from x0 (``factor``, ``min_iterations``: see
        solve_equilibrium)."""
        terms = self.terms(pair_m, gravity, contact_terms)
        res = solve_equilibrium(
            x0, terms, self.free, self.newton, factor=factor, min_iterations=min_iterations
        )
        tensions = np.array([t.tension_n(res.x) for t in terms[1:5]])
        return _FingerSolve(
            res.x, res.converged, res.iterations, res.residual_n, tensions, res.factor
        )

    def tendon_tangent(self, pair_m: np.ndarray, gravity, nodes: np.ndarray) -> np.ndarray | None:
        """How the free equilibrium ``nodes`` at tendon pair ``pair_m`` moves per metre of
        each pair (N, 3, 2), by the implicit function theorem on a fresh factorisation of its
        Hessian (None where that is singular). Contact-free: only the cables depend on the
        tendons."""
        terms = self.terms(pair_m, gravity, [])
        factor = factorize_hessian(nodes, terms, self.free, self.newton)
        if factor is None:
            return None
        free_dofs, _ = free_dofs_of(nodes, self.free)
        tangent = np.zeros((2, nodes.size))
        for i, cable in enumerate(terms[1:5]):
            # The cable's free length is its rest length -/+ the pair's displacement.
            sign = 1.0 if i % 2 == 0 else -1.0
            dgrad = -sign * cable.free_length_gradient(nodes).ravel()[free_dofs]
            tangent[i // 2, free_dofs] -= factor.solve(dgrad)
        return tangent.reshape(2, -1, 3).transpose(1, 2, 0)


class MoeModel:
    """The two-finger MOE. Attributes (MOE frame, m):

    rest_surface_m (V, 3), surface_faces (F, 3), marker_vertex_ids (2 * n_markers,),
    finger_of_vertex (V,), mesh (one finger's FingerMesh, finger frame).

    press_executor: where finger 1 presses on its own (`PressExecutor`: another process with
    a copy of this model) while this process presses finger 0; None presses both here. The
    answers are the same either way (the second finger's factorisations are kept there).
    """

    def __init__(self, params: MoeParams = MoeParams()):
        fp = params.finger
        if params.label_tolerance_m <= params.contact_onset_m:
            raise ValueError(
                "label_tolerance_m must exceed contact_onset_m (pressed vertices "
                "rest up to contact_onset_m off the surface)"
            )
        if params.finger_spacing_m <= fp.width_m:
            raise ValueError("finger_spacing_m must exceed finger.width_m (fingers would overlap)")
        self.params = params
        self.mesh = build_finger_mesh(
            width_m=fp.width_m,
            length_m=fp.length_m,
            roundness=fp.roundness,
            rounded_tip=fp.rounded_tip,
            coarse_cells_across=fp.coarse_cells_across,
            coarse_cells_along=fp.coarse_cells_along,
            fine_cells_across=fp.fine_cells_across,
            fine_cells_along=fp.fine_cells_along,
            n_markers=fp.n_markers,
            marker_span=fp.marker_span,
        )
        half = 0.5 * params.finger_spacing_m
        self.fingers = [_Finger(self.mesh, -half, params), _Finger(self.mesh, half, params)]
        nv = len(self.mesh.surface_m)
        self.vertices_per_finger = nv
        self.rest_surface_m = np.concatenate([f.surface(f.rest) for f in self.fingers])
        self.surface_faces = np.concatenate([self.mesh.faces, self.mesh.faces + nv])
        self.marker_vertex_ids = np.concatenate(
            [self.mesh.marker_vertex_ids, self.mesh.marker_vertex_ids + nv]
        )
        self.finger_of_vertex = np.repeat([0, 1], nv)
        self.vertex_area_m2 = np.concatenate([self.mesh.vertex_area_m2] * 2)
        self._free_cache: OrderedDict = OrderedDict()
        self._free_pairs: OrderedDict = OrderedDict()
        self._free_grid: dict = {}
        self._free_factors: OrderedDict = OrderedDict()
        self._press_factors: list = [None, None]
        self.press_executor: PressExecutor | None = None
        self._n_nodes = len(self.fingers[0].rest)
        zero = sp.csr_matrix((3 * nv, 3 * self._n_nodes))
        self._mutual = SurfaceContact(
            (
                sp.hstack([self.fingers[0].surface_embed, zero], format="csr"),
                sp.hstack([zero, self.fingers[1].surface_embed], format="csr"),
            ),
            self.mesh.vertex_area_m2,
            self.mesh.faces,
            params.contact_stiffness_pa_m,
            params.contact_onset_m,
        )

    def _gravity(self, gravity_m_s2) -> np.ndarray | None:
        if not self.params.gravity:
            return None
        g = self.params.gravity_m_s2 if gravity_m_s2 is None else gravity_m_s2
        g = np.asarray(g, dtype=float)
        if g.shape != (3,):
            raise ValueError("gravity_m_s2 must be a 3-vector in the MOE frame")
        return g

    def clear_cache(self) -> None:
        """Forget the cached free shapes (the grid of free shapes is kept: it is deterministic)."""
        self._free_cache.clear()
        self._free_pairs.clear()
        self._free_factors.clear()
        self._press_factors = [None, None]

    def finger_gap_m(self, nodes: tuple[np.ndarray, ...] | list[np.ndarray]) -> float:
        """Smallest signed distance between the two fingers' surfaces for their coarse nodes
        (negative: overlapping), m; inf while they are more than about a millimetre apart."""
        return self._mutual.gap_m(np.concatenate(nodes))

    def _touching(self, nodes) -> bool:
        return self.finger_gap_m(nodes) < self.params.contact_onset_m

    # The fingers are one mesh translated, and gravity is uniform, so a free shape of one is
    # the free shape of the other translated: the cache and the grid keep finger 0's nodes.

    def _shift(self, k: int) -> np.ndarray:
        return self.fingers[k].rest - self.fingers[0].rest

    def _grid_entry(self, index: tuple[int, int], gravity, g_key) -> tuple:
        """Finger 0's free nodes at the grid tendon pair ``index * free_grid_step_m`` and their
        tangent (``_Finger.tendon_tangent``, None where the solve gave no factorisation),
        solved from its parent's (one step towards zero) moved along the parent's tangent."""
        grid = self._free_grid.setdefault(g_key, {})
        chain = []
        while index not in grid and index != (0, 0):
            chain.append(index)
            index = _grid_parent(index)
        entry = grid[index] if index in grid else (self.fingers[0].rest, None)
        step = self.params.free_grid_step_m
        for index in reversed(chain):
            pair = np.asarray(index, dtype=float) * step
            x0 = self._predicted(entry, pair - np.asarray(_grid_parent(index)) * step)
            out = self.fingers[0].solve(pair, gravity, [], x0, min_iterations=1)  # as in _free
            if out.converged:
                entry = (out.nodes, self.fingers[0].tendon_tangent(pair, gravity, out.nodes))
            grid[index] = entry
        return entry

    def _predicted(self, entry: tuple, change_m: np.ndarray) -> np.ndarray:
        """A grid entry's nodes moved to first order by a tendon pair change (m), the entry's
        own nodes where it has no tangent or the move would invert an element."""
        nodes, tangent = entry
        if tangent is None:
            return nodes
        moved = nodes + tangent @ change_m
        return moved if self.fingers[0].elastic.min_det_f(moved) > 0 else nodes

    def free_grid_indices(self, max_displacement_m: float) -> list[tuple[int, int]]:
        """The free-shape grid's indices of the tendon pairs within +-max_displacement_m."""
        n = int(np.floor(max_displacement_m / self.params.free_grid_step_m + 0.5))
        return [(i, j) for i in range(-n, n + 1) for j in range(-n, n + 1)]

    def solve_free_grid(self, indices: Sequence[tuple[int, int]], gravity_m_s2=None) -> dict:
        """Solve the grid's free shapes at these indices (and those they start from) ahead of
        time instead of lazily; returns them, {index: entry}, for `add_free_grid`."""
        gravity = self._gravity(gravity_m_s2)
        g_key = None if gravity is None else tuple(gravity)
        return {tuple(index): self._grid_entry(tuple(index), gravity, g_key) for index in indices}

    def add_free_grid(self, entries: dict, gravity_m_s2=None) -> None:
        """Take grid entries that a model of the same parameters solved (`solve_free_grid`):
        the entries this model would solve itself, as each depends only on the grid."""
        gravity = self._gravity(gravity_m_s2)
        self._free_grid.setdefault(None if gravity is None else tuple(gravity), {}).update(entries)

    def prepare_free_grid(self, max_displacement_m: float, gravity_m_s2=None) -> int:
        """Solve the grid of free shapes for tendon pairs within +-max_displacement_m ahead of
        time instead of lazily; returns the number of grid shapes."""
        self.solve_free_grid(self.free_grid_indices(max_displacement_m), gravity_m_s2)
        return sum(len(grid) for grid in self._free_grid.values())

    def _free(self, k: int, pair: np.ndarray, gravity, x0: np.ndarray | None) -> _FingerSolve:
        """The contact-free equilibrium of finger k, cached per tendon pair and gravity; solved
        from the cached free shape of the same tendon pair under the nearest gravity (the
        wrist turned a little since), taking at least one step (that shape may meet the
        tolerance here, tens of microns off at the tip) and first a chord step with the last
        factorisation at these tendons (the Hessian hardly depends on gravity); else from x0,
        else from the nearest grid tendon pair's free shape moved along its tangent (at least
        one step again)."""
        g_key = None if gravity is None else tuple(gravity)
        key = (float(pair[0]), float(pair[1]), g_key)
        hit = self._free_cache.get(key)
        if hit is not None:
            self._free_cache.move_to_end(key)
            return dataclasses.replace(hit, nodes=hit.nodes + self._shift(k), iterations=0)
        near = _nearest_gravity(self._free_cache, key)
        if near is not None:
            # A chord step with the neighbour's factorisation, at least one (see the docstring).
            out = self.fingers[k].solve(
                pair, gravity, [], near.nodes + self._shift(k), self._free_factors.get(key[:2]), 1
            )
        else:
            steps = 0
            if x0 is None:
                step = self.params.free_grid_step_m
                index = tuple(int(i) for i in np.round(pair / step))
                entry = self._grid_entry(index, gravity, g_key)
                x0 = self._predicted(entry, pair - np.asarray(index) * step) + self._shift(k)
                steps = 1  # a predicted start may meet the tolerance tens of microns off
            out = self.fingers[k].solve(pair, gravity, [], x0, min_iterations=steps)
        if out.converged:
            kept = dataclasses.replace(out, nodes=out.nodes - self._shift(k), factor=None)
            self._free_cache[key] = kept
            while len(self._free_cache) > self.params.free_cache_size:
                self._free_cache.popitem(last=False)
            if out.factor is not None:
                self._free_factors[key[:2]] = out.factor
                self._free_factors.move_to_end(key[:2])
                while len(self._free_factors) > FREE_FACTORS_KEPT:
                    self._free_factors.popitem(last=False)
        return out

    def _solve_both(
        self,
        u: np.ndarray,
        gravity,
        contacts: list[list],
        start: list[np.ndarray] | tuple[np.ndarray, ...],
    ) -> list[_FingerSolve]:
        """Both fingers in one solve, with their contact with each other; ``contacts`` holds
        each finger's object contact terms (the joint solve's iterations are counted on
        finger 0)."""
        n = self._n_nodes
        terms, cables = [self._mutual], []
        for k, finger in enumerate(self.fingers):
            own = finger.terms(u[2 * k : 2 * k + 2], gravity, contacts[k])
            cables.append(own[1:5])
            terms += [NodeBlock(t, k * n, n, 2 * n) for t in own]
        free_nodes = np.concatenate([f.free for f in self.fingers])
        res = solve_equilibrium(np.concatenate(start), terms, free_nodes, self.params.newton)
        outs = []
        for k in range(2):
            nodes = res.x[k * n : (k + 1) * n]
            tensions = np.array([c.tension_n(nodes) for c in cables[k]])
            its = res.iterations if k == 0 else 0
            outs.append(_FingerSolve(nodes, res.converged, its, res.residual_n, tensions))
        return outs

    def _free_pair(self, u: np.ndarray, gravity, x0s: list) -> tuple[list[_FingerSolve], float]:
        """The contact-free equilibrium of both fingers and their gap (``finger_gap_m``): each
        finger on its own (``_free``) unless they would touch; then solved together, reached by
        ramping the tendons from the largest fraction of ``u`` at which they stay apart (cached
        per tendon state and gravity)."""
        outs = [self._free(k, u[2 * k : 2 * k + 2], gravity, x0s[k]) for k in range(2)]
        gap = self.finger_gap_m([o.nodes for o in outs])
        if gap >= self.params.contact_onset_m:
            return outs, gap
        key = (tuple(float(v) for v in u), None if gravity is None else tuple(gravity))
        hit = self._free_pairs.get(key)
        if hit is not None:
            self._free_pairs.move_to_end(key)
            outs, gap = hit
            return [dataclasses.replace(o, iterations=0) for o in outs], gap
        n_steps = max(2, int(np.ceil(np.abs(u).max() / JOINT_RAMP_STEP_M)))
        fractions = np.arange(1, n_steps + 1) / n_steps
        start, first = [f.rest for f in self.fingers], n_steps - 1
        for i, t in enumerate(fractions[:-1]):
            apart = [self._free(k, t * u[2 * k : 2 * k + 2], gravity, None) for k in range(2)]
            if self._touching([o.nodes for o in apart]):
                first = i
                break
            start = [o.nodes for o in apart]
        iterations = 0
        for t in fractions[first:]:
            outs = self._solve_both(t * u, gravity, [[], []], start)
            iterations += outs[0].iterations
            if not outs[0].converged:
                break
            start = [o.nodes for o in outs]
        outs[0] = dataclasses.replace(outs[0], iterations=iterations)
        if not outs[0].converged:
            return outs, self.finger_gap_m([o.nodes for o in outs])
        return self._cache_pair(key, outs)

    def _cache_pair(self, key: tuple, outs: list[_FingerSolve]) -> tuple[list, float]:
        """Keep a converged joint free solve and its gap under ``key``; returns both."""
        gap = self.finger_gap_m([o.nodes for o in outs])
        self._free_pairs[key] = (outs, gap)
        while len(self._free_pairs) > self.params.free_cache_size:
            self._free_pairs.popitem(last=False)
        return outs, gap

    def _friction(
        self,
        contact: ContactSpec | None,
        warm: SolveState | None,
        object_motion: np.ndarray | None,
        terms: list[SdfContact | None],
    ) -> list[tuple | None]:
        """Each finger's friction anchors on the object (`_friction_term`'s): where the warm
        state's contact points were, moved with the object; None without friction, contact
        or anchors."""
        out: list[tuple | None] = [None, None]
        if contact is None or contact.friction_coefficient <= 0:
            return out
        if warm is None or warm.normal_force_n is None:
            return out
        M = np.eye(4) if object_motion is None else np.asarray(object_motion, dtype=float)
        if M.shape != (4, 4):
            raise ValueError("object_motion must be a 4x4 rigid transform (MOE frame)")
        anchors = poses.apply(M, warm.contact_points_m)
        forces = poses.rotate(M, warm.normal_force_n)
        nv = self.vertices_per_finger
        for k in range(2):
            f = forces[k * nv : (k + 1) * nv]
            magnitude = np.linalg.norm(f, axis=1)
            if terms[k] is None or not np.any(magnitude > 0):
                continue
            normal = f / np.maximum(magnitude, 1e-300)[:, None]
            out[k] = (anchors[k * nv : (k + 1) * nv], normal, magnitude)
        return out

    def _friction_term(self, k: int, contact: ContactSpec, anchors: tuple) -> LaggedFriction:
        """Finger k's friction on the object from its anchors (points (P, 3) m, unit normals
        (P, 3), normal forces (P,) N)."""
        return LaggedFriction(
            self.fingers[k].surface_embed,
            *anchors,
            contact.friction_coefficient,
            self.params.friction_slip_m,
        )

    def solve(
        self,
        tendon_displacement_m: np.ndarray,
        contact: ContactSpec | None = None,
        warm: SolveState | None = None,
        gravity_m_s2: np.ndarray | None = None,
        object_motion: np.ndarray | None = None,
        warm_before: SolveState | None = None,
    ) -> SolveResult:
        """Quasi-static equilibrium of both fingers for a tendon state, optionally pressed
        against an object; fingers that touch each other are solved together. ``warm`` (a
        previous result's state) speeds up nearby solves and carries the friction anchors;
        ``gravity_m_s2`` overrides the configured gravity (MOE frame); ``object_motion``
        (4x4, MOE frame) is the object's rigid motion since ``warm`` was solved (identity
        when None), which moves the anchors with it. ``warm_before``, the state solved one
        step before ``warm`` on a steady trajectory (the last step's motion again now),
        makes the start a linear predictor (``_warm_starts``); the equilibrium is the same
        to the solver's tolerance, found in fewer iterations.

        In steps: the free shapes, the object's contact terms where the free fingers come
        near it, then each finger pressed on its own or, where they touch (or touched at the
        warm state), both together."""
        u = np.asarray(tendon_displacement_m, dtype=float).reshape(-1)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise ValueError(
                "tendon_displacement_m must be 4 finite values [f0 x, f0 y, f1 x, f1 y]"
            )
        gravity = self._gravity(gravity_m_s2)
        x0s = self._warm_starts(warm, warm_before)
        free, gap = self._free_pair(u, gravity, x0s)
        outs = list(free)
        iterations = sum(o.iterations for o in outs)
        terms, dists, references = self._object_terms(contact, free)
        anchors = self._friction(contact, warm, object_motion, terms)
        friction = [
            None if a is None else self._friction_term(k, contact, a) for k, a in enumerate(anchors)
        ]
        extras = [[t for t in (terms[k], friction[k]) if t is not None] for k in (0, 1)]
        forces = _ObjectForces(terms)
        if any(t is not None for t in terms):
            press = _Press(u, gravity, free, x0s, extras, forces, contact, references, anchors)
            # Fingers that touched at the warm state are solved together from the start (on
            # their own they would only find that they touch again).
            touched = warm is not None and warm.fingers_touching
            together = gap < self.params.contact_onset_m or touched
            if not together:
                outs, iterations = self._press_apart(press, outs, iterations)
                # The object may push one finger against the other.
                gap = self.finger_gap_m([o.nodes for o in outs])
                together = gap < self.params.contact_onset_m
            if together:
                outs, iterations = self._press_together(press, iterations)
                gap = self.finger_gap_m([o.nodes for o in outs])
        return self._result(u, contact, outs, dists, forces, friction, iterations, gap)

    def _warm_starts(
        self, warm: SolveState | None, before: SolveState | None = None
    ) -> list[np.ndarray | None]:
        """Each finger's warm start: with `before`, its nodes at `warm` moved on by their
        change since `before`; else, or where that inverts an element, its nodes at `warm`;
        None where there are none or they are inverted too."""
        x0s: list[np.ndarray | None] = []
        for k, finger in enumerate(self.fingers):
            x0 = None if warm is None else warm.nodes_m[k]
            tries = [] if x0 is None else [x0]
            if tries and before is not None and before.nodes_m[k] is not None:
                tries.insert(0, 2 * x0 - before.nodes_m[k])  # the prediction first
            x0s.append(next((x for x in tries if finger.elastic.min_det_f(x) > 0), None))
        return x0s

    def _object_terms(
        self, contact: ContactSpec | None, free: list[_FingerSolve]
    ) -> tuple[list[SdfContact | None], list[np.ndarray], list[tuple | None]]:
        """Each finger's contact term with the object (None unless its free surface comes
        within the layer or the contact onset of it), its free surface's distances, and the
        term's reference (that surface and its distances; None without a term)."""
        nv = self.vertices_per_finger
        h = contact.layer_thickness_m if contact is not None else 0.0
        terms: list[SdfContact | None] = [None, None]
        references: list[tuple | None] = [None, None]
        dists = [np.full(nv, np.inf), np.full(nv, np.inf)]
        if contact is None:
            return terms, dists, references
        exact_m = self._exact_m(contact)
        for k, finger in enumerate(self.fingers):
            surface = finger.surface(free[k].nodes)
            dists[k] = VertexGroups.distances_of(contact.sdf, surface, exact_m)
            if np.min(dists[k]) < max(h, self.params.contact_onset_m):
                references[k] = (surface, dists[k])
                terms[k] = self._contact_term(k, contact, references[k])
        return terms, dists, references

    def _exact_m(self, contact: ContactSpec) -> float:
        """How far the object's distances are exact (the labels' reach at least), m."""
        return max(
            contact.exact_distance_m, contact.layer_thickness_m + self.params.label_tolerance_m
        )

    def _contact_term(
        self, k: int, contact: ContactSpec, reference: tuple[np.ndarray, np.ndarray]
    ) -> SdfContact:
        """Finger k's contact with the object, its distances known at `reference` (surface
        points (P, 3) m, lower bounds of their distances (P,) m)."""
        finger = self.fingers[k]
        return SdfContact(
            finger.surface_embed,
            finger.area,
            contact.sdf,
            self.params.contact_stiffness_pa_m,
            contact.layer_thickness_m,
            contact.layer_stiffness_pa_m,
            self.params.contact_onset_m,
            reference=reference,
            exact_within_m=self._exact_m(contact),
        )

    def _press_apart(
        self, press: _Press, outs: list[_FingerSolve], iterations: int
    ) -> tuple[list[_FingerSolve], int]:
        """Each finger with an object term pressed on its own (`_press_one`); finger 1 by
        the press executor, where there is one, while finger 0 presses here (always there, so
        that its last factorisation is where its next press looks for it)."""
        pressed = [k for k in (0, 1) if press.forces.terms[k] is not None]
        away = 1 if self.press_executor is not None and 1 in pressed else None
        if away is not None:
            self.press_executor.start(
                PressJob(
                    away,
                    press.u[2 * away : 2 * away + 2],
                    press.gravity,
                    press.contact,
                    press.references[away],
                    press.anchors[away],
                    press.x0s[away],
                    press.free[away].nodes,
                )
            )
        for k in pressed:
            if k != away:
                outs[k], its = self._press_one(
                    k,
                    press.u[2 * k : 2 * k + 2],
                    press.gravity,
                    press.extras[k],
                    press.x0s[k],
                    press.free[k].nodes,
                    press.forces,
                )
                iterations += its
        if away is not None:
            outs[away], its = self.press_executor.result()
            iterations += its
        return outs, iterations

    def press_finger(self, job: PressJob) -> tuple[_FingerSolve, int]:
        """A press executor's work: `job`'s finger pressed on its own (`_press_one`), its
        factorisation kept here (not in the answer)."""
        contact_term = self._contact_term(job.k, job.contact, job.reference)
        extras: list = [contact_term]
        if job.anchors is not None:
            extras.append(self._friction_term(job.k, job.contact, job.anchors))
        terms: list[SdfContact | None] = [None, None]
        terms[job.k] = contact_term
        out, iterations = self._press_one(
            job.k, job.pair_m, job.gravity, extras, job.x0, job.free_nodes, _ObjectForces(terms)
        )
        return dataclasses.replace(out, factor=None), iterations

    def _press_one(
        self,
        k: int,
        pair: np.ndarray,
        gravity: np.ndarray | None,
        extras: list,
        x0: np.ndarray | None,
        free_nodes: np.ndarray,
        forces: _ObjectForces,
    ) -> tuple[_FingerSolve, int]:
        """Finger k pressed on its own with its object terms `extras`: from its warm start
        x0, else (or when that fails or is trapped) from its free shape; its Newton
        iterations."""
        finger = self.fingers[k]
        if x0 is None:
            out = finger.solve(pair, gravity, extras, free_nodes)
        else:
            out = finger.solve(pair, gravity, extras, x0, self._press_factor(k, x0))
        self._press_factors[k] = (out.nodes, out.factor)
        iterations = out.iterations
        if (not out.converged or forces.trapped(k, out.nodes)) and x0 is not None:
            out = finger.solve(pair, gravity, extras, free_nodes)
            iterations += out.iterations
        return out, iterations

    def _press_factor(self, k: int, x0: np.ndarray) -> object | None:
        """The last press factorisation of finger k where its start x0 is within
        PRESS_FACTOR_REACH_M of the shape it was factored at (the next step of one press),
        else None."""
        if self._press_factors[k] is None:
            return None
        nodes, factor = self._press_factors[k]
        return factor if np.abs(x0 - nodes).max() <= PRESS_FACTOR_REACH_M else None

    def _press_together(self, press: _Press, iterations: int) -> tuple[list[_FingerSolve], int]:
        """Both fingers pressed in one solve: from the warm starts unless they overlap, else
        (or when that fails or is trapped) from the free shapes."""
        x0s, free = press.x0s, press.free
        warm_ok = all(x is not None for x in x0s) and (
            self.finger_gap_m(x0s) > -WARM_START_MAX_PENETRATION_M
        )
        start = x0s if warm_ok else [o.nodes for o in free]
        outs = self._solve_both(press.u, press.gravity, press.extras, start)
        iterations += outs[0].iterations
        forces = press.forces
        stuck = any(
            forces.terms[k] is not None and forces.trapped(k, outs[k].nodes) for k in (0, 1)
        )
        if (not outs[0].converged or stuck) and warm_ok:
            outs = self._solve_both(press.u, press.gravity, press.extras, [o.nodes for o in free])
            iterations += outs[0].iterations
        return outs, iterations

    def _result(
        self,
        u: np.ndarray,
        contact: ContactSpec | None,
        outs: list[_FingerSolve],
        dists: list[np.ndarray],
        forces: _ObjectForces,
        friction: list[LaggedFriction | None],
        iterations: int,
        gap: float,
    ) -> SolveResult:
        """The result of the solved fingers: surfaces, labels, forces, wrench and state."""
        nv = self.vertices_per_finger
        h = contact.layer_thickness_m if contact is not None else 0.0
        surfaces, normal_forces, point_forces = [], [], []
        for k, finger in enumerate(self.fingers):
            f = np.zeros((nv, 3))
            if forces.terms[k] is not None:
                dists[k], f = forces.at(k, outs[k].nodes)
            normal_forces.append(f)
            if friction[k] is not None:
                f = f.copy()
                f[friction[k].point_ids] += friction[k].point_forces(outs[k].nodes)
            surfaces.append(finger.surface(outs[k].nodes))
            point_forces.append(f)
        surface = np.concatenate(surfaces)
        dist = np.concatenate(dists)
        force = np.concatenate(point_forces)
        normal_force = np.concatenate(normal_forces)
        pressed = contact is not None and bool(np.any(normal_force))
        net_force = force.sum(axis=0)
        net_torque = np.cross(surface, force).sum(axis=0)
        nodes = tuple(o.nodes for o in outs)
        return SolveResult(
            surface_m=surface,
            contact_label=dist <= h + self.params.label_tolerance_m,
            surface_distance_m=dist,
            contact_force_n=force,
            net_force_n=net_force,
            net_torque_nm=net_torque,
            marker_m=surface[self.marker_vertex_ids],
            converged=all(o.converged for o in outs),
            iterations=iterations,
            residual_n=max(o.residual_n for o in outs),
            max_penetration_m=float(max(0.0, -np.min(dist))),
            tendon_tension_n=np.concatenate([o.tensions for o in outs]),
            min_det_f=min(f.elastic.min_det_f(n) for f, n in zip(self.fingers, nodes, strict=True)),
            finger_gap_m=gap,
            state=SolveState(
                nodes_m=nodes,
                tendon_displacement_m=u.copy(),
                contact_points_m=surface if pressed else None,
                normal_force_n=normal_force if pressed else None,
                fingers_touching=gap < self.params.contact_onset_m,
            ),
        )


class _ObjectForces:
    """Each finger's signed distances and normal forces on the object at its nodes, evaluated
    once per node array (the last one asked for)."""

    def __init__(self, terms: list[SdfContact | None]):
        self.terms = terms
        self._evaluated: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]] = {}

    def at(self, k: int, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._evaluated or self._evaluated[k][0] is not nodes:
            self._evaluated[k] = (nodes, self.terms[k].point_forces(nodes))
        return self._evaluated[k][1]

    def trapped(self, k: int, nodes: np.ndarray) -> bool:
        """Whether finger k's surface is trapped inside the object: a warm start from far away
        can give an equilibrium of the penalty with huge forces (then solve from free)."""
        return np.min(self.at(k, nodes)[0]) < -WARM_START_MAX_PENETRATION_M


@dataclass(frozen=True)
class _Press:
    """What the press steps of one solve share: the tendon state (4,), gravity, the free
    shapes, the warm starts, each finger's object terms (contact, friction) and forces, and
    what the terms were made from (the object, each finger's reference distances and
    friction anchors) for a press executor to make them again."""

    u: np.ndarray
    gravity: np.ndarray | None
    free: list[_FingerSolve]
    x0s: list[np.ndarray | None]
    extras: list[list]
    forces: _ObjectForces
    contact: ContactSpec | None
    references: list[tuple | None]
    anchors: list[tuple | None]


@dataclass(frozen=True)
class PressJob:
    """One finger's press on its own, for a press executor (picklable: arrays and the
    object's field, which a MeshSdf sends by reference to a forked process).

    Attributes:
        k: the finger (0 or 1).
        pair_m: its tendon pair (2,), m.
        gravity: gravity in the MOE frame (3,), m/s^2, or None.
        contact: the object.
        reference: the finger's free surface (P, 3) and its distances' lower bounds (P,), m.
        anchors: its friction anchors (points, unit normals, normal forces), or None.
        x0: its warm start nodes (N, 3), m, or None.
        free_nodes: its free shape's nodes (N, 3), m.
    """

    k: int
    pair_m: np.ndarray
    gravity: np.ndarray | None
    contact: ContactSpec
    reference: tuple[np.ndarray, np.ndarray]
    anchors: tuple | None
    x0: np.ndarray | None
    free_nodes: np.ndarray


class PressExecutor(Protocol):
    """Presses one finger elsewhere: `start(job)` returns at once, `result()` gives
    `MoeModel.press_finger(job)`'s answer (and raises its error); `cpu_time_s` is its
    process's CPU time as of its last answer, s."""

    cpu_time_s: float

    def start(self, job: PressJob) -> None: ...

    def result(self) -> tuple[_FingerSolve, int]: ...
