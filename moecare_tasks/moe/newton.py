"""The equilibrium solver of the `fem` energy terms: a projected Newton method with a
backtracking line search (scipy sparse LU)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from moecare_tasks.moe.fem import EnergyTerm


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
