"""The rig's continuation of an unconverged solve: each finer attempt goes on from the
furthest pose a coarser one reached, and a failed one leaves that pose as the next start."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from tests.test_sim_rig import make_rig


def test_a_failed_continuation_starts_the_next_solve_from_the_furthest_pose_reached():
    rig = make_rig()
    solver = rig.solver
    start = rig._raw_arm.T @ rig.T_tcp_moe
    target = start.copy()
    target[:3, 3] += (0.008, 0.0, 0.0)
    posed: list[np.ndarray] = []
    solved: list[float] = []
    seen_from = solver._contact_at

    def contact_at(T: np.ndarray):
        posed.append(T)
        return seen_from(T)

    def solve(tendon_m, contact, warm, gravity_m_s2, object_motion):
        # A finger stuck 0.6 of the way: no solve beyond converges.
        fraction = round(float(np.linalg.norm(posed[-1][:3, 3] - start[:3, 3])) / 0.008, 6)
        solved.append(fraction)
        return SimpleNamespace(converged=fraction <= 0.6, state=("state", fraction))

    solver._contact_at = contact_at
    solver._model = SimpleNamespace(solve=solve)
    solver._warm, solver._warm_T_base_moe = ("state", 0.0), start.copy()
    assert solver._solve_by_continuation(target, np.zeros(4), np.zeros(3)) is None
    # Halves of what is left, each attempt from the furthest pose reached: 1/2, then 1, 3/4
    # and 5/8 fail; no pose is solved twice.
    assert solved == [0.5, 1.0, 0.75, 0.625]
    assert solver._warm == ("state", 0.5)
    assert np.allclose(solver._warm_T_base_moe[:3, 3], start[:3, 3] + (0.004, 0.0, 0.0))
