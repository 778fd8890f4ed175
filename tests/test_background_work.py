"""Where skills' background work runs: inline at once; pipelined during a later control step
(the next, or `latency_steps` on), in order, cancelled work skipped, errors kept."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks.background import PipelinedWork, inline_submit
from moecare_tasks.rigs.interfaces import MountConfig, SafetyLimits
from moecare_tasks.rigs.mock import MockRig, MockRigConfig


def test_inline_work_is_settled_on_return():
    assert inline_submit(lambda a, b: a + b, 2, 3).result(timeout=0) == 5
    failed = inline_submit(lambda: 1 / 0)
    assert isinstance(failed.exception(timeout=0), ZeroDivisionError)


def test_pipelined_work_runs_in_order_at_the_next_step_and_work_it_submits_waits_again():
    work = PipelinedWork()
    ran: list[str] = []
    first = work.submit(lambda: ran.append("first") or 1)
    skipped = work.submit(lambda: ran.append("cancelled"))
    failed = work.submit(lambda: 1 / 0)
    later = []
    work.submit(lambda: later.append(work.submit(lambda: ran.append("later"))))
    assert not first.done() and skipped.cancel()
    work.run()
    assert ran == ["first"] and first.result(timeout=0) == 1
    assert skipped.cancelled() and isinstance(failed.exception(timeout=0), ZeroDivisionError)
    assert not later[0].done()
    work.run()
    assert ran == ["first", "later"] and later[0].done()


def test_pipelined_work_with_a_latency_runs_that_many_steps_after_it_was_asked_for():
    work = PipelinedWork(latency_steps=3)
    ran: list[str] = []
    first = work.submit(lambda: ran.append("first"))
    work.run()
    second = work.submit(lambda: ran.append("second"))
    work.run()
    assert ran == [] and not first.done()
    work.run()
    assert ran == ["first"] and first.done() and not second.done()
    work.run()
    assert ran == ["first", "second"]
    with pytest.raises(ValueError, match="latency_steps must be >= 1"):
        PipelinedWork(latency_steps=0)


@pytest.mark.parametrize("latency_steps", [1, 2])
def test_work_left_when_the_run_ends_is_cancelled(latency_steps):
    work = PipelinedWork(latency_steps)
    left = [work.submit(lambda: pytest.fail("ran after the run ended"))]
    for _ in range(latency_steps - 1):  # work due at different steps
        work.run()
        left.append(work.submit(lambda: pytest.fail("ran after the run ended")))
    work.cancel()
    for _ in range(latency_steps + 1):
        work.run()
    assert all(future.cancelled() for future in left)


def test_a_rig_without_a_solver_process_runs_the_work_in_its_step():
    rig = MockRig(MockRigConfig(), MountConfig(), SafetyLimits(), np.eye(4))
    work = PipelinedWork()
    seen = []
    done = work.submit(lambda: seen.append(rig.clock.now()))
    rig.step(0.02, work.run)
    assert done.done() and seen == [0.0]  # before the step's time advanced
