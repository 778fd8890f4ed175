"""The hair's tangles: a caught fingertip is pulled back harder the farther it is dragged,
until the tangle gives way or the tip lifts over it; tangles are seeded and denser towards
the nape; on the simulated rig their pull reaches the wrist sensor."""

import numpy as np
import pytest

from moecare_tasks.rigs.interfaces import SafetyLimits
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.rig import SimRig
from moecare_tasks.sim.hair_strands import HairTangles, draw_tangles
from moecare_tasks.sim.settings import CameraConfig, HairTangleConfig, SubjectConfig, SubjectPose
from tests.test_sim_rig import HOME, MOE, pose, run_until_still, up

UP = np.array([[0.0, 0.0, 1.0]])


def one_tangle(top_m: float = 0.003, stiffness: float = 100.0, strength: float = 0.5):
    return HairTangles([[0.0, 0.0, 0.0]], UP, [0.006], [top_m], [stiffness], [strength])


def test_a_caught_tip_is_pulled_back_harder_as_it_is_dragged_until_the_tangle_gives_way():
    tangles = one_tangle()
    pulls = []
    for x in np.arange(0.0, 0.008, 0.001):
        tip = np.array([[x - 0.004, 0.0, 0.001]])
        pulls.append(tangles.step(tip, np.array([0.001]), UP)[0])
    pulls = np.array(pulls)
    assert tangles.n_catches == 1
    # Along the scalp, against the drag, 100 N/m times the drag: 0.1, 0.2, ... N.
    assert pulls[1:6, 0] == pytest.approx([-0.1, -0.2, -0.3, -0.4, -0.5])
    assert np.all(pulls[:, 1:] == 0.0)
    # Past its strength (0.5 N) it gave way, for good: no pull, no new catch.
    assert np.all(pulls[6:] == 0.0) and tangles.combed[0] and tangles.n_combed == 1
    assert tangles.max_pull_n == pytest.approx(0.5)
    tangles.step(np.array([[0.0, 0.0, 0.001]]), np.array([0.001]), UP)
    assert tangles.n_catches == 1


def test_a_tip_lifted_over_the_tangle_slips_free_and_can_be_caught_again():
    tangles = one_tangle()
    low, high = np.array([0.001]), np.array([0.0035])
    tangles.step(np.array([[0.0, 0.0, 0.001]]), low, UP)
    assert tangles.step(np.array([[0.002, 0.0, 0.001]]), low, UP)[0, 0] == pytest.approx(-0.2)
    assert np.all(tangles.step(np.array([[0.003, 0.0, 0.0035]]), high, UP) == 0.0)
    assert not tangles.held and not tangles.combed[0]
    tangles.step(np.array([[0.003, 0.0, 0.001]]), low, UP)  # down into it again
    assert tangles.n_catches == 2
    # Outside its radius, or over its top, nothing catches.
    other = one_tangle()
    other.step(np.array([[0.007, 0.0, 0.001]]), low, UP)
    other.step(np.array([[0.0, 0.0, 0.0035]]), high, UP)
    assert other.n_catches == 0


def test_tangles_are_seeded_and_denser_towards_the_nape():
    rng = np.random.default_rng(0)
    vertices = np.c_[rng.uniform(-0.1, 0.1, (4000, 2)), rng.uniform(0.0, 0.16, 4000)]
    normals = np.tile([0.0, 0.0, 1.0], (4000, 1))
    config = HairTangleConfig(n_tangles=200)
    tangles = draw_tangles(config, vertices, normals, 0.005, seed=3)
    again = draw_tangles(config, vertices, normals, 0.005, seed=3)
    assert np.array_equal(tangles.centre_m, again.centre_m)
    z = tangles.centre_m[:, 2]
    assert np.sum(z < 0.04) > 2 * np.sum(z > 0.08)
    assert np.all((tangles.top_m >= 0.002) & (tangles.top_m <= 0.004))  # 0.4-0.8 of 5 mm
    assert draw_tangles(HairTangleConfig(), vertices, normals, 0.005, seed=3) is None
    assert draw_tangles(config, vertices, normals, 0.0, seed=3) is None
    with pytest.raises(ValueError, match="strength_n"):
        HairTangleConfig(strength_n=(1.0, 0.5))


def test_on_the_simulated_rig_the_pull_reaches_the_wrist_sensor_and_releases(tmp_path):
    """Fingers pressed 2 mm into 5 mm of hair on a slab, one on a tangle, then slid along x: the
    wrist reads the pull growing against the slide, then nothing once the tangle gives way;
    the truth's normal force leaves the pull out."""
    import trimesh

    slab = tmp_path / "slab.ply"
    trimesh.creation.box(extents=(0.2, 0.2, 0.1)).export(slab)
    subject = SubjectConfig(
        kind="mesh", mesh=str(slab), pose=SubjectPose((0.5, 0.0, 0.15)), n_hair_strands=0
    )
    config = SimRigConfig(camera=CameraConfig().resized(106, 60))
    rig = SimRig(config, SafetyLimits(), pose(HOME), subject=subject, moe=MOE)
    assert rig.tangles is None  # none by default
    rig.tangles = HairTangles([[-0.015, 0.0, 0.05]], UP, [0.01], [0.004], [100.0], [0.3])
    top = np.array([0.5, 0.0, 0.2 + 0.005 + MOE.finger.length_m])
    rig.arm.move_linear(pose(top + up(0.002)), 0.1, 0.5)
    run_until_still(rig, 0.1)
    rig.arm.zero_wrench()
    rig.arm.move_linear(pose(top - up(0.002)), 0.02, 0.5)
    run_until_still(rig, 0.1)
    assert rig.tangles.n_catches >= 1
    rig.arm.move_linear(pose(top - up(0.002) + [0.006, 0.0, 0.0]), 0.01, 0.5)
    pulls = []
    for _ in range(40):
        rig.step(0.02)
        pulls.append(rig.arm.wrench().force_n[0])
        if not rig.arm.state().moving:
            break
    pulls = np.array(pulls)
    assert pulls.min() < -0.2  # pulled back against the slide
    assert rig.tangles.combed[0] and rig.tangles.max_pull_n <= 0.3
    assert abs(pulls[-1]) < 0.15  # gone once it gave way
    truth = rig.ground_truth.tool
    assert truth.normal_force_n[2] > 0.01  # pressed into the hair
    assert truth.force_n == pytest.approx(truth.normal_force_n, abs=1e-9)  # no friction here
