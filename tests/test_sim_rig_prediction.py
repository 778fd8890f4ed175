"""The rig's warm start along a press: the last shape moved on by its last change reaches the
equilibria the last shape itself reaches, in fewer Newton steps. With friction (the default
0.3) the step at which the fingertips slip can differ by a few steps between the two starts
(the lagged friction's energy is not convex), so the lateral force may differ for those
steps, by about 10 mN on this press (the normal force at the slip by 8 mN); the rest of
the press agrees."""

from __future__ import annotations

import numpy as np

from moecare_tasks.rigs.sim import finger_solver
from tests.test_sim_rig import MOE, make_rig, pose, scalp_top, up


def press(monkeypatch, max_ratio: float) -> tuple[np.ndarray, int]:
    """The true net force on the fingers at each step down onto the scalp top and 4 mm on,
    and the Newton iterations it took."""
    monkeypatch.setattr(finger_solver, "PREDICTION_MAX_RATIO", max_ratio)
    rig = make_rig()
    solve, iterations = rig.solver.solve, []

    def counted(*args):
        result = solve(*args)
        iterations.append(result.iterations)
        return result

    rig.solver.solve = counted
    top = scalp_top(rig) + up(MOE.finger.length_m)
    forces = []
    for target, speed in ((top + up(0.003), 0.1), (top - up(0.004), 0.01)):
        rig.arm.move_linear(pose(target), speed, 0.5)
        while rig.arm.state().moving:
            rig.step(0.02)
            forces.append(rig._last_result.net_force_n)
    return np.array(forces), sum(iterations)


def test_the_predicted_warm_start_reaches_the_same_press_in_fewer_newton_steps(monkeypatch):
    max_ratio = finger_solver.PREDICTION_MAX_RATIO
    plain, plain_iterations = press(monkeypatch, 0.0)
    predicted, predicted_iterations = press(monkeypatch, max_ratio)
    assert len(plain) == len(predicted)
    assert np.linalg.norm(plain[-1]) > 0.2  # into the head
    np.testing.assert_allclose(predicted[:, 2], plain[:, 2], atol=0.01)
    np.testing.assert_allclose(predicted[:, :2], plain[:, :2], atol=0.02)
    # Equilibria to the solver's tolerance (1e-4 N per node): within a millinewton on most
    # steps and at the end.
    apart = np.abs(predicted - plain).max(axis=1) > 1e-3
    assert apart.mean() < 0.1 and not apart[-1]
    assert predicted_iterations < 0.9 * plain_iterations, (predicted_iterations, plain_iterations)
