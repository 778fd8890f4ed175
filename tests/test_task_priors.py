"""The task priors (perception.task_priors) and the canonical head they start from."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from moecare_tasks.perception_setup import task_prior
from moecare_tasks.sim.settings import ArmShapeConfig
from perception import task_priors
from perception.priors import ElbowArmPrior


def test_the_nominal_arm_is_the_middle_of_the_simulated_adult_ranges():
    ranges = {f.name: getattr(ArmShapeConfig(), f.name) for f in dataclasses.fields(ArmShapeConfig)}
    middle = {name: 0.5 * (lo + hi) for name, (lo, hi) in ranges.items()}
    assert middle == task_priors.NOMINAL_ARM  # exactly: the same floats


def test_the_dressing_prior_is_the_nominal_arm_and_haircare_needs_a_head():
    prior = task_prior("dressing")
    assert isinstance(prior, ElbowArmPrior)
    arm = task_priors.NOMINAL_ARM
    expected = ElbowArmPrior(
        arm["upper_length_m"],
        arm["forearm_length_m"],
        (arm["shoulder_radius_m"], arm["elbow_radius_m"], arm["wrist_radius_m"]),
        arm["elbow_flexion_rad"],
    )
    points = np.random.default_rng(0).uniform(-0.3, 0.3, (50, 3))
    np.testing.assert_array_equal(prior.sdf(points), expected.sdf(points))
    with pytest.raises(ValueError, match="canonical head"):
        task_priors.task_prior("haircare")
