"""bench solver: a run's finger solves are logged and replayed bit for bit, ours against a peer."""

import dataclasses

import numpy as np
import pytest

from moecare_tasks.benches.solver import (
    SolverBenchConfig,
    goals,
    record_solves,
    replay,
    run_solver_bench,
)
from moecare_tasks.errors import InputError

RUN = ("n_probes=1", "max_strokes=1", "perception.backend=mock")


@pytest.fixture(scope="module")
def requests():
    return record_solves("haircare", RUN)


def test_the_log_holds_the_runs_solves_in_contact_and_out(requests):
    assert len(requests) > 100
    assert all(r.T_base_moe.shape == (4, 4) and r.tendon_m.shape == (4,) for r in requests)
    heights = np.array([r.fingertips_moe_m[:, 2].mean() for r in requests])
    assert np.ptp(heights) > 1e-3  # the fingertips moved: the run pressed


def test_a_replay_with_other_requests_is_told_apart(requests):
    moved = [dataclasses.replace(r, tendon_m=r.tendon_m + 0.001) for r in requests[:60]]
    assert replay("haircare", RUN, moved)["max_tip_deviation_mm"] > 0.05


def test_a_rig_without_finger_solves_is_refused():
    with pytest.raises(InputError, match="simulated rig"):
        record_solves("haircare", ("n_probes=1", "rig.backend=mock", "perception.backend=mock"))


def test_the_bench_replays_the_run_bit_for_bit_and_times_the_peer_on_the_same_solves(requests):
    rows = run_solver_bench(SolverBenchConfig(assignments=RUN), requests=requests)
    ours, peer = rows
    assert ours["path"] == "ours" and peer["path"] == "peer: moe.newton.linear_solver=splu"
    assert ours["requests"] == peer["requests"] > 100
    assert ours["max_tip_deviation_mm"] == 0.0 and goals(rows) == {
        "replay identical to the run": True
    }
    # The reference linear solver reaches the same equilibria to rounding.
    assert 0.0 <= peer["max_tip_deviation_mm"] < 1e-6 and not peer.get("speedup_vs_peer")
    assert ours["speedup_vs_peer"] == pytest.approx(peer["cpu_seconds"] / ours["cpu_seconds"])
    assert ours["newton_iterations"] > 0 and ours["converged"] > 0
