"""The simulated rig's finger solver in a process of its own, the second finger's presses in
another: the same solves as in this process, step for step; the work handed to a step runs
while it solves; errors and a dead process surface as errors here; close ends the processes."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from moecare_tasks.rigs.interfaces import RigFault, SafetyLimits
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.rig import SimRig
from moecare_tasks.rigs.sim.solver_process import SolverProcess
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig
from tests.test_sim_rig import HOME, MOE, pose, scalp_top, up


def rig_pair() -> tuple[SimRig, SimRig]:
    config = SimRigConfig(camera=CameraConfig().resized(106, 60))
    bald = SubjectConfig(hair_thickness_m=0.0)
    return tuple(
        SimRig(config, SafetyLimits(), pose(HOME), subject=bald, moe=MOE, solver_process=p)
        for p in (False, True)
    )


def press(rig: SimRig, beside=None) -> list[np.ndarray]:
    """Down onto the scalp top and a little into it; the true wrench at every step."""
    top = scalp_top(rig) + up(MOE.finger.length_m)
    wrenches = []
    for target, speed in ((top + up(0.004), 0.1), (top - up(0.003), 0.01)):
        rig.arm.move_linear(pose(target), speed, 0.5)
        for _ in range(1500):
            rig.step(0.02, beside)
            wrenches.append(np.concatenate([rig.arm.wrench().force_n, rig.arm.wrench().torque_nm]))
            if not rig.arm.state().moving:
                break
    return wrenches


def test_the_solver_process_gives_the_solves_of_this_process_step_for_step():
    here, there = rig_pair()
    try:
        assert isinstance(there.solver, SolverProcess) and there.solver.alive
        calls = []
        wrenches_here = press(here)
        wrenches_there = press(there, beside=lambda: calls.append(there.clock.now()))
        assert len(wrenches_here) == len(wrenches_there) == len(calls)
        np.testing.assert_array_equal(np.array(wrenches_here), np.array(wrenches_there))
        assert np.linalg.norm(wrenches_here[-1][:3]) > 0.2  # it did press the head
        np.testing.assert_array_equal(here._last_result.surface_m, there._last_result.surface_m)
        assert here.last_solve == there.last_solve and there.last_solve["in_contact_range"]
        assert there.solver._helper_cpu_s > 0  # the second finger pressed in its own process
        assert there.helper_cpu_s > there.solver._server.cpu_time_s
    finally:
        here.close()
        there.close()
    assert not there.solver.alive and not there._press_server.alive


def test_a_solver_error_is_raised_in_the_rig_and_a_dead_process_is_a_rig_fault():
    _, rig = rig_pair()
    try:
        rig.solver.start(np.eye(4), np.full(4, np.nan))  # the model refuses these tendons
        with pytest.raises(ValueError, match="tendon_displacement_m"):
            rig.solver.result()
        process = rig.solver._server._process
        os.kill(process.pid, signal.SIGKILL)
        process.join(5.0)
        with pytest.raises(RigFault, match="solver process has ended"):
            rig.step(0.02)
    finally:
        rig.close()
