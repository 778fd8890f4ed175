"""The equilibrium solver of the `fem` energy terms: a projected Newton method with a
backtracking line search. Linear solves: a banded Cholesky factorisation with the terms' low-rank
Hessian parts added by the Woodbury identity (the finger's nodes are numbered layer by layer,
so its elastic and contact Hessian is banded; the cables' rank-one terms and the two fingers'
few touching pairs reach across), falling back to scipy's sparse LU (the reference solver)
where the band is wide or the banded part is not positive definite."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from moecare_tasks.moe.fem import EnergyTerm
from moecare_tasks.moe.memo import IdentityMemo


@dataclass(frozen=True)
class NewtonParams:
    """Newton solver settings.

    Attributes:
        tolerance_n: converged when the largest free nodal force imbalance is below this, N
            (well below the contact forces the dataset labels, so the surfaces stay at the
            micrometre level of a tighter tolerance while each solve ends sooner).
        stall_tolerance_n: also converged when the line search can make no more progress (the
            energy is flat to rounding, or has a kink near the iterate: a mesh's distance is
            not smooth everywhere) with the imbalance below this, N.
        stall_step_fraction: a line search that cuts a Newton step to this fraction or less
            makes next to no progress: it counts as stalled (for stall_tolerance_n).
        max_iterations: Newton iterations before giving up.
        max_step_m: largest node displacement per iteration (steps are scaled down to it), m.
        max_backtracks: line-search halvings per iteration.
        armijo: sufficient-decrease constant of the line search.
        chord_contraction: after a full step the LU factorisation is reused while each step
            shrinks the residual below this fraction of the one before (0 disables reuse).
        linear_solver: 'banded' (banded Cholesky and Woodbury, sparse LU where that does not
            apply) or 'splu' (always scipy's sparse LU: the reference path).
        max_band: widest half-bandwidth (free degrees of freedom) the banded path takes.
    """

    tolerance_n: float = 1e-4
    stall_tolerance_n: float = 1e-4
    stall_step_fraction: float = 1.0 / 64.0
    max_iterations: int = 60
    max_step_m: float = 0.004
    max_backtracks: int = 20
    armijo: float = 1e-4
    chord_contraction: float = 0.25
    linear_solver: str = "banded"
    max_band: int = 240

    def __post_init__(self) -> None:
        if self.linear_solver not in ("banded", "splu"):
            raise ValueError(
                f"linear_solver must be 'banded' or 'splu', not {self.linear_solver!r}"
            )


@dataclass
class NewtonResult:
    """Equilibrium node positions (N, 3) m and convergence figures."""

    x: np.ndarray
    converged: bool
    iterations: int
    residual_n: float
    energy_j: float
    factor: object | None = None
    """The last factorisation of the Hessian (for a later solve's ``factor``), if any."""


class _BandedWoodbury:
    """Solves with A + C C^T from A's banded Cholesky factor (upper form) and C (n, r)."""

    def __init__(self, factor: np.ndarray, columns: np.ndarray | None):
        self.factor, self.columns = factor, columns
        if columns is not None:
            self.z = self._banded_solve(columns)
            self.capacitance = sla.cho_factor(np.eye(columns.shape[1]) + columns.T @ self.z)

    def _banded_solve(self, b: np.ndarray) -> np.ndarray:
        return sla.cho_solve_banded((self.factor, False), b, check_finite=False)

    def solve(self, b: np.ndarray) -> np.ndarray:
        y = self._banded_solve(b)
        if self.columns is None:
            return y
        return y - self.z @ sla.cho_solve(self.capacitance, self.columns.T @ y)


def _free_upper_entries(row: np.ndarray, col: np.ndarray, free_index: np.ndarray) -> tuple:
    """Where the entries of a sparse pattern (COO rows, cols) fall among the free dofs' upper
    triangle: (which entries are there, their free rows, their free cols)."""
    r, c = free_index[row], free_index[col]
    keep = (r >= 0) & (c >= r)
    return keep, r[keep], c[keep]


# The terms with a fixed pattern (the elastic one) hand the solver the same index arrays at
# every iteration, and free_dofs_of the same free index for the same free nodes.
_free_upper = IdentityMemo(_free_upper_entries)


def _banded_upper(parts: list, free_index: np.ndarray, n_free: int, max_band: int):
    """Upper banded storage (b + 1, n_free) of the sum of the sparse matrices ``parts`` on the
    free degrees of freedom (free_index: each dof's free position, -1 where fixed), None where
    the half-bandwidth b exceeds max_band."""
    rows, cols, vals = [], [], []
    for H in parts:
        coo = H.tocoo()
        keep, r, c = _free_upper(coo.row, coo.col, free_index)
        rows.append(r)
        cols.append(c)
        vals.append(coo.data[keep])
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    band = int((c - r).max()) if len(r) else 0
    if band > max_band:
        return None
    flat = np.bincount((band + r - c) * n_free + c, weights=v, minlength=(band + 1) * n_free)
    return flat.reshape(band + 1, n_free)


def _low_rank_matrix(columns: np.ndarray) -> sp.csr_matrix:
    """C C^T as a sparse matrix on C's non-zero rows."""
    rows = np.flatnonzero(np.any(columns != 0, axis=1))
    block = columns[rows] @ columns[rows].T
    n = len(columns)
    return sp.csr_matrix(
        (block.ravel(), (np.repeat(rows, len(rows)), np.tile(rows, len(rows)))), shape=(n, n)
    )


def free_dofs_of(x: np.ndarray, free_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The free degrees of freedom of x (N, 3) and each dof's free position (-1 where fixed),
    read-only: the same arrays for the same free nodes (the banded assembly keeps its index
    work per pattern and free dofs)."""
    return _free_dofs(np.asarray(free_nodes, dtype=bool).tobytes(), x.size)


@lru_cache(maxsize=8)
def _free_dofs(free_nodes: bytes, n_dof: int) -> tuple[np.ndarray, np.ndarray]:
    free_dofs = np.ravel(
        3 * np.flatnonzero(np.frombuffer(free_nodes, bool))[:, None] + np.arange(3)
    )
    free_index = np.full(n_dof, -1, dtype=np.int64)
    free_index[free_dofs] = np.arange(len(free_dofs))
    for array in (free_dofs, free_index):
        array.setflags(write=False)
    return free_dofs, free_index


def _assemble(
    x: np.ndarray,
    terms: Sequence[EnergyTerm],
    free_dofs: np.ndarray,
    banded: bool,
    project: bool,
    hessian: bool = True,
):
    """(energy, free gradient, (the terms' sparse Hessians, low-rank columns or None)); the
    low-rank columns are kept apart only for the banded path."""
    energy, grad, parts, columns = 0.0, np.zeros_like(x), [], []
    for t in terms:
        split = getattr(t, "energy_grad_hess_split", None) if banded and hessian else None
        if split is not None:
            e, g, h, c = split(x, project)
            if c is not None:
                columns.append(c)
        else:
            e, g, h = t.energy_grad_hess(x, project, hessian)
        energy += e
        grad += g
        if h is not None:
            parts.append(h)
    low_rank = np.concatenate(columns, axis=1) if columns else None
    return energy, grad.ravel()[free_dofs], (parts, low_rank)


def _factorize(hessian: tuple, free_dofs: np.ndarray, free_index: np.ndarray, params: NewtonParams):
    """A factorisation (with a ``solve(b)``) of an assembled Hessian on the free dofs: banded
    Cholesky and Woodbury where ``params`` asks for it and it applies, else sparse LU; None
    where the matrix is singular."""
    parts, low_rank = hessian
    n = len(free_index)
    if params.linear_solver == "banded" and parts:
        ab = _banded_upper(parts, free_index, len(free_dofs), params.max_band)
        if ab is not None:
            try:
                factor = sla.cholesky_banded(ab, check_finite=False)
                cols = None if low_rank is None else low_rank[free_dofs]
                return _BandedWoodbury(factor, cols)
            except np.linalg.LinAlgError:
                pass  # not positive definite: the reference LU below
    H = sum(parts[1:], parts[0]) if parts else sp.csr_matrix((n, n))
    if low_rank is not None:
        H = H + _low_rank_matrix(low_rank)
    try:
        H_free = sp.csc_matrix(H)[free_dofs][:, free_dofs]
        return spla.splu(H_free, permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:
        return None


def factorize_hessian(
    x: np.ndarray,
    terms: Sequence[EnergyTerm],
    free_nodes: np.ndarray,
    params: NewtonParams = NewtonParams(),
) -> object | None:
    """The factorisation of the exact Hessian of ``terms`` at x on the free nodes' dofs (as
    `solve_equilibrium` makes them; None where singular): for sensitivities at an
    equilibrium, whose solve's last factorisation may be from an earlier iterate."""
    free_dofs, free_index = free_dofs_of(x, free_nodes)
    banded = params.linear_solver == "banded"
    return _factorize(
        _assemble(x, terms, free_dofs, banded, False)[2], free_dofs, free_index, params
    )


def solve_equilibrium(
    x0: np.ndarray,
    terms: Sequence[EnergyTerm],
    free_nodes: np.ndarray,
    params: NewtonParams = NewtonParams(),
    trace: list | None = None,
    factor: object | None = None,
    min_iterations: int = 0,
) -> NewtonResult:
    """Minimise the total energy over the free nodes from x0 (fixed nodes stay where x0 has
    them). Newton with the exact Hessian (the projected, convex one where that gives no
    descent), a backtracking Armijo line search and a step length cap. After a
    full Newton step the factorisation is reused (chord steps, no Hessian assembly) for as
    long as each step shrinks the residual by ``params.chord_contraction``. ``trace``, if
    given, receives (residual N, step fraction, kind 'newton' | 'projected' | 'chord') per
    iteration. The linear solver is ``params.linear_solver``; terms with an
    ``energy_grad_hess_split(x, project)`` (energy, gradient, sparse Hessian part, dense
    columns C (3N, r) or None: Hessian = sparse part + C C^T) give their Hessian that way to the
    banded path.

    ``factor`` (a NewtonResult.factor of the same terms' structure at a nearby state, e.g. the
    previous solve of a trajectory) makes the first iteration a chord step with it, taken
    while it contracts as above. ``min_iterations`` steps are taken before the tolerance is
    tested (for a start that is a neighbouring problem's equilibrium: it may meet the
    tolerance here without being this problem's)."""
    x = np.array(x0, dtype=float)
    free_dofs, free_index = free_dofs_of(x, free_nodes)
    banded = params.linear_solver == "banded"

    def total_energy(y):
        return sum(t.energy(y) for t in terms)

    def assemble(project, hessian=True):
        return _assemble(x, terms, free_dofs, banded, project, hessian)

    def factorize(hessian):
        return _factorize(hessian, free_dofs, free_index, params)

    def descent(lu, g_free):
        """(step, slope) from a factorisation, None if it is no descent direction."""
        if lu is None:
            return None
        step = lu.solve(-g_free)
        slope = float(np.dot(step, g_free))
        tiny = 1e-12 * np.linalg.norm(step) * np.linalg.norm(g_free)
        return (step, slope) if np.all(np.isfinite(step)) and slope < -tiny else None

    def line_search(energy, found, tries=params.max_backtracks):
        """Step fraction meeting the Armijo condition (capped step length) in at most
        ``tries`` halvings, None if none."""
        step, slope = found
        biggest = np.linalg.norm(step.reshape(-1, 3), axis=1).max()
        alpha = min(1.0, params.max_step_m / biggest) if biggest > 0 else 1.0
        for _ in range(tries):
            x_try = x.copy()
            x_try.ravel()[free_dofs] += alpha * step
            if total_energy(x_try) <= energy + params.armijo * alpha * slope:
                return alpha
            alpha *= 0.5
        return None

    def gradient_step(g_free):
        return -g_free, -float(np.dot(g_free, g_free))

    residual, energy, lu, chord_from = np.inf, np.inf, factor, None
    if factor is not None:
        chord_from = np.inf
    for it in range(params.max_iterations + 1):
        chord = chord_from is not None
        energy, g_free, H = assemble(project=False, hessian=not chord)
        residual = float(np.abs(g_free).max()) if len(g_free) else 0.0
        if residual < params.tolerance_n and it >= min_iterations:
            return NewtonResult(x, True, it, residual, energy, lu)
        if it == params.max_iterations:
            break
        found = (
            descent(lu, g_free)
            if chord and residual < params.chord_contraction * chord_from
            else None
        )
        # A chord step counts only when whole: its line search stops at the first failure.
        alpha = line_search(energy, found, tries=1) if found else None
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
        if alpha is None or alpha <= params.stall_step_fraction:
            # Stalled. While min_iterations steps are owed, a tiny step is still taken.
            if residual < params.stall_tolerance_n and (alpha is None or it >= min_iterations):
                return NewtonResult(x, True, it, residual, energy, lu)
            if alpha is None:
                break
        if trace is not None:
            trace.append((residual, alpha, kind))
        chord_from = residual if alpha == 1.0 and kind != "projected" else None
        x = x.copy()
        x.ravel()[free_dofs] += alpha * found[0]
    return NewtonResult(x, False, it, residual, energy, lu)
