"""The finger solver's fast paths against their reference paths: the cables' split Hessian,
the banded Cholesky and Woodbury solve against scipy's sparse LU, and whole dataset presses
solved both ways; the free-shape grid's tangent predictor against cold solves and finite
differences; presses of fingers that touched, solved together at once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from moecare_tasks.moe.fem import NodeBlock
from moecare_tasks.moe.moe_model import MoeModel, _nearest_gravity
from moecare_tasks.moe.newton import NewtonParams, _banded_upper, _BandedWoodbury
from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.sim.dataset import GRID_STEP_M, DatasetParams
from moecare_tasks.sim.press_sampler import PressSampler

GRAVITY = np.array([0.0, 0.0, 9.81])
COARSE = FingerParams(coarse_cells_across=2, coarse_cells_along=8)


@pytest.fixture(scope="module")
def model() -> MoeModel:
    return MoeModel()


def _bent(model: MoeModel) -> tuple[list, np.ndarray]:
    """Finger 0's terms at a bending tendon state and its equilibrium there."""
    finger = model.fingers[0]
    pair = np.array([0.003, -0.002])
    nodes = finger.solve(pair, GRAVITY, [], finger.rest.copy()).nodes
    return finger.terms(pair, GRAVITY, []), nodes


def _dense(H) -> np.ndarray:
    return H.toarray() if sp.issparse(H) else np.asarray(H)


def test_cable_split_hessian_is_the_hessian(model: MoeModel):
    terms, x = _bent(model)
    taut = [t for t in terms[1:5] if t.tension_n(x) > 0]
    assert taut
    n = len(x)
    for cable in taut:
        e, g, H = cable.energy_grad_hess(x, False)
        e2, g2, H_sparse, columns = cable.energy_grad_hess_split(x, False)
        assert e2 == e and np.array_equal(g2, g) and columns.shape == (x.size, 1)
        np.testing.assert_allclose(
            _dense(H_sparse) + columns @ columns.T, _dense(H), rtol=1e-12, atol=1e-9
        )
        block = NodeBlock(cable, n, n, 2 * n)
        x2 = np.concatenate([x, x])
        _, _, H_block = block.energy_grad_hess(x2, False)
        _, _, Hs_block, c_block = block.energy_grad_hess_split(x2, False)
        np.testing.assert_allclose(
            _dense(Hs_block) + c_block @ c_block.T, _dense(H_block), rtol=1e-12, atol=1e-9
        )


def test_finger_contact_split_hessian_is_the_hessian(model: MoeModel):
    """The fingers' mutual contact as low-rank columns: C C^T is its Hessian."""
    u = np.array([0.004, 0.0, -0.004, 0.0])  # bent into each other
    result = model.solve(u, gravity_m_s2=GRAVITY)
    x = np.concatenate(result.state.nodes_m)
    x[: len(x) // 2, 0] += 0.0001  # pressed 0.1 mm further together
    _, g, H = model._mutual.energy_grad_hess(x, False)
    _, g2, H_sparse, columns = model._mutual.energy_grad_hess_split(x, False)
    assert H is not None and H_sparse is None and 0 < columns.shape[1] <= 48
    np.testing.assert_array_equal(g2, g)
    np.testing.assert_allclose(columns @ columns.T, _dense(H), rtol=1e-10, atol=1e-6)


def test_banded_woodbury_solve_matches_sparse_lu(model: MoeModel):
    terms, x = _bent(model)
    finger = model.fingers[0]
    free_dofs = np.ravel(3 * np.flatnonzero(finger.free)[:, None] + np.arange(3))
    free_index = np.full(x.size, -1)
    free_index[free_dofs] = np.arange(len(free_dofs))
    parts, columns, full = [], [], None
    for t in terms:
        split = getattr(t, "energy_grad_hess_split", None)
        _, _, H = t.energy_grad_hess(x, False)
        if H is not None:
            full = H if full is None else full + H
        if split is not None:
            _, _, H, c = split(x, False)
            if c is not None:
                columns.append(c)
        if H is not None:
            parts.append(H)
    ab = _banded_upper(parts, free_index, len(free_dofs), max_band=240)
    assert ab is not None and len(ab) - 1 < 240  # the finger's band, not the cables' reach
    import scipy.linalg as sla

    fast = _BandedWoodbury(sla.cholesky_banded(ab), np.concatenate(columns, axis=1)[free_dofs])
    reference = spla.splu(sp.csc_matrix(full)[free_dofs][:, free_dofs])
    b = np.random.default_rng(0).normal(size=len(free_dofs))
    expected = reference.solve(b)
    np.testing.assert_allclose(fast.solve(b), expected, rtol=1e-8, atol=1e-10 * abs(expected).max())


def test_dataset_presses_agree_with_the_reference_solver():
    """A few presses (free shapes, contact steps, and the two fingers solved together where
    they touch) give the same samples with the banded solver as with sparse LU."""
    out = {}
    for solver in ("banded", "splu"):
        newton = NewtonParams(linear_solver=solver)
        params = DatasetParams(
            model=MoeParams(finger=COARSE, newton=newton),
            object_weights=(1.0, 1.0, 1.0, 1.0, 0.0, 0.0),  # primitives: quick to build
        )
        sampler = PressSampler(MoeModel(params.model), params)
        rng = np.random.default_rng(5)
        out[solver] = [sampler.press(rng) for _ in range(4)]
    n = 0
    for fast, ref in zip(out["banded"], out["splu"], strict=True):
        assert len(fast.samples) == len(ref.samples)
        for (a, _), (b, _) in zip(fast.samples, ref.samples, strict=True):
            np.testing.assert_allclose(a.surface_m, b.surface_m, atol=1e-9)
            np.testing.assert_allclose(a.net_force_n, b.net_force_n, atol=1e-8)
            np.testing.assert_array_equal(a.contact_label, b.contact_label)
            n += 1
    assert n >= 5


def test_unknown_linear_solver_is_refused():
    with pytest.raises(ValueError, match="linear_solver"):
        NewtonParams(linear_solver="cg")


def test_grid_free_shapes_match_cold_solves_within_the_tolerance():
    """The grid's extrapolated starts and the dataset's coarser step change where a free solve
    begins, not where it ends: free shapes agree with solves from the rest shape and with the
    rig's finer grid."""
    fine_grid = MoeModel(MoeParams(finger=COARSE, free_grid_step_m=0.0005))
    grid = MoeModel(MoeParams(finger=COARSE, free_grid_step_m=GRID_STEP_M))
    finger = grid.fingers[0]
    for u in ([0.004, -0.003, 0.0, 0.0], [-0.0045, 0.002, 0.001, 0.0]):
        u = np.array(u)
        a = grid.solve(u, gravity_m_s2=GRAVITY)
        b = fine_grid.solve(u, gravity_m_s2=GRAVITY)
        cold = finger.solve(u[:2], GRAVITY, [], finger.rest.copy())
        assert a.converged and b.converged and cold.converged
        np.testing.assert_allclose(a.surface_m, b.surface_m, atol=2e-5)
        np.testing.assert_allclose(a.state.nodes_m[0], cold.nodes, atol=2e-5)


def test_free_shapes_under_a_turned_wrist_start_from_the_nearest_gravity():
    """A free solve missing the cache for a new gravity starts from the cached free shape of
    the same tendons under the nearest gravity, with a chord step: it ends where a solve from
    scratch does."""
    u = np.array([0.003, -0.001, 0.002, 0.0])
    model = MoeModel(MoeParams(finger=COARSE))
    first = model.solve(u, gravity_m_s2=GRAVITY)
    assert first.converged and first.finger_gap_m > 0.001
    for angle in (0.003, 0.006, 0.03):  # radians of wrist turn about x
        g = 9.81 * np.array([0.0, np.sin(angle), np.cos(angle)])
        assert _nearest_gravity(model._free_cache, (float(u[0]), float(u[1]), tuple(g)))
        result = model.solve(u, gravity_m_s2=g)
        reference = MoeModel(MoeParams(finger=COARSE)).solve(u, gravity_m_s2=g)
        assert result.converged and 2 <= result.iterations <= 4  # a step or two per finger
        np.testing.assert_allclose(result.surface_m, reference.surface_m, atol=2e-5)
        np.testing.assert_allclose(result.net_force_n, 0.0)
    sideways = (float(u[0]), float(u[1]), (0.0, 9.81, 0.0))
    assert _nearest_gravity(model._free_cache, sideways) is None


def test_press_steps_with_the_last_factorisation_match_fresh_newton_solves():
    """A press in small steps, each beginning with a chord step on the last step's
    factorisation, gives the surfaces and forces of the same steps solved with fresh Newton
    steps only, within the solver's tolerance."""
    from moecare_tasks.moe.moe_model import ContactSpec
    from moecare_tasks.sim import shapes

    fast, reference = MoeModel(MoeParams(finger=COARSE)), MoeModel(MoeParams(finger=COARSE))
    reference._press_factor = lambda k, x0: None
    warm = {id(fast): None, id(reference): None}
    chords = 0
    for step in range(8):
        pose = np.eye(4)
        pose[:3, 3] = (-0.015 - 0.009 - 0.02 + 0.001 + 0.0002 * step, 0.0005 * step, 0.06)
        contact = ContactSpec(shapes.Sphere(pose=pose, radius_m=0.02))
        out = {}
        for model in (fast, reference):
            chords += model is fast and model._press_factor(0, _nodes(warm[id(model)])) is not None
            out[model] = model.solve(np.zeros(4), contact, warm[id(model)], GRAVITY)
            warm[id(model)] = out[model].state
        a, b = out[fast], out[reference]
        assert a.converged and b.converged and np.linalg.norm(b.net_force_n) > 0.01
        np.testing.assert_allclose(a.surface_m, b.surface_m, atol=2e-5)
        np.testing.assert_allclose(a.net_force_n, b.net_force_n, atol=2e-3)
        np.testing.assert_array_equal(a.contact_label, b.contact_label)
    assert chords >= 5


def _nodes(state) -> np.ndarray:
    return np.full((1, 3), np.inf) if state is None else state.nodes_m[0]


def test_the_tendon_tangent_is_the_free_shapes_derivative():
    """dx/d(tendon pair) at a free equilibrium matches central differences of tight solves,
    and a grid step's prediction along it is far closer than the grid shape itself."""
    model = MoeModel(MoeParams(finger=COARSE))
    finger = model.fingers[0]
    tight = NewtonParams(tolerance_n=1e-7, stall_tolerance_n=1e-7, max_iterations=100)
    finger.newton = tight
    pair = np.array([0.002, -0.001])
    x = finger.solve(pair, GRAVITY, [], finger.rest.copy()).nodes
    tangent = finger.tendon_tangent(pair, GRAVITY, x)
    assert tangent.shape == (*x.shape, 2)
    h = 2e-5
    for i in range(2):
        ends = []
        for sign in (1.0, -1.0):
            moved = pair + sign * h * np.eye(2)[i]
            out = finger.solve(moved, GRAVITY, [], x.copy())
            assert out.converged
            ends.append(out.nodes)
        central = (ends[0] - ends[1]) / (2 * h)
        assert np.abs(central).max() > 1.0  # a metre of pull moves the tip by metres
        np.testing.assert_allclose(tangent[..., i], central, atol=1e-3 * np.abs(central).max())
    change = np.array([0.0005, 0.0])  # half the dataset's grid step
    far = finger.solve(pair + change, GRAVITY, [], x.copy()).nodes
    predicted = x + tangent @ change
    assert np.abs(predicted - far).max() < 0.5 * np.abs(x - far).max()


def test_fingers_that_touched_are_pressed_together_at_once_with_the_same_answer():
    """A press step whose warm state had the fingers touching is solved together from the
    start; it ends where the way through the separate solves ends."""
    from moecare_tasks.moe.moe_model import ContactSpec
    from moecare_tasks.sim import shapes

    model = MoeModel(MoeParams(finger=COARSE))
    half_width = COARSE.width_m / 2
    warm = None
    for depth in (0.004, 0.008, 0.012):
        pose = np.eye(4)
        pose[:3, 3] = (-0.015 - half_width - 0.02 + depth, 0.0, 0.06)
        spec = ContactSpec(shapes.Sphere(pose=pose, radius_m=0.02))
        result = model.solve(np.zeros(4), spec, warm=warm)
        warm = result.state
    assert result.converged and warm.fingers_touching
    pose[:3, 3] += (0.0015, 0.0, 0.0)
    spec = ContactSpec(shapes.Sphere(pose=pose, radius_m=0.02))
    at_once = model.solve(np.zeros(4), spec, warm=warm)
    separately = model.solve(
        np.zeros(4), spec, warm=dataclasses.replace(warm, fingers_touching=False)
    )
    assert at_once.converged and separately.converged and at_once.state.fingers_touching
    np.testing.assert_allclose(at_once.surface_m, separately.surface_m, atol=2e-5)
    np.testing.assert_allclose(at_once.net_force_n, separately.net_force_n, atol=2e-3)
