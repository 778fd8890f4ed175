"""Where a run's wall time goes: exclusive seconds per part of the control loop."""

from __future__ import annotations

import pytest

from moecare_tasks.wall_split import WallSplit


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_part_timed_inside_another_is_not_counted_in_the_outer_one():
    clock = FakeClock()
    split = WallSplit(clock)
    with split.timing("rig_steps"):
        clock.now += 0.010
        inner = split.timed("background_work", lambda: setattr(clock, "now", clock.now + 0.030))
        inner()
        clock.now += 0.005
    clock.now += 0.100  # untimed
    with split.timing("tree_ticks"):
        clock.now += 0.002
    assert split.seconds == pytest.approx(
        {"rig_steps": 0.015, "background_work": 0.030, "tree_ticks": 0.002}
    )
    assert split.labelled() == {"": pytest.approx(split.seconds)}
    rest = split.with_rest(0.2)
    assert rest["other"] == pytest.approx(0.2 - 0.047)
    assert sum(rest.values()) == pytest.approx(0.2)


def test_a_part_that_raises_is_still_timed():
    clock = FakeClock()
    split = WallSplit(clock)
    with pytest.raises(RuntimeError), split.timing("tree_ticks"):
        clock.now += 0.004
        raise RuntimeError("a skill failed")
    assert split.seconds == pytest.approx({"tree_ticks": 0.004})
    assert split.with_rest(0.001)["other"] == 0.0  # never negative


def test_time_is_kept_per_label_as_well():
    clock = FakeClock()
    split = WallSplit(clock)
    split.label = "press"
    with split.timing("rig_steps"):
        clock.now += 0.010
        split.label = "stroke"  # from here on
        with split.timing("background_work"):
            clock.now += 0.004
        clock.now += 0.001
    assert split.labelled() == {
        "press": {"rig_steps": pytest.approx(0.010)},
        "stroke": {"background_work": pytest.approx(0.004), "rig_steps": pytest.approx(0.001)},
    }
    assert split.seconds == pytest.approx({"rig_steps": 0.011, "background_work": 0.004})
