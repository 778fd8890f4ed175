"""The fault campaign on the mock rig: every fault kind once, every promise kept."""

from __future__ import annotations

import json
import time

import pytest

from moecare_tasks.benches import faults
from moecare_tasks.cli import main


def test_every_fault_kind_on_the_mock_rig_keeps_the_promise():
    table, results = faults.run_campaign(runs=len(faults.FAULTS), sim_runs=0, seed=3)
    assert [row["fault"] for row in table] == list(faults.FAULTS)
    broken = [r for r in results if not all(faults._checks(r).values())]
    assert not broken, broken
    by_fault = {r.fault: r for r in results}
    assert by_fault["protective_stop"].retracted is None  # the arm cannot move
    assert by_fault["sigint_twice"].status == "interrupted"
    assert by_fault["servo_error"].status == "fault"
    goals = faults.goals(table, min_total=len(faults.FAULTS), min_sim=0)
    assert all(goals.values()), goals


def test_bench_faults_command_writes_its_rows(tmp_path, capsys):
    out = tmp_path / "faults.json"
    code = main(["bench", "faults", "--runs", "2", "--sim-runs", "0", "--json", str(out)])
    assert code == 1  # two injections fall short of the campaign's 200
    document = json.loads(out.read_text())
    assert document["provenance"]["command"].startswith("moecare bench faults --runs 2")
    rows = document["rows"]
    keys = {"fault", "injected", "stopped_same_tick", "retracted", "metrics_valid"}
    assert [row["fault"] for row in rows] == ["spike_approach", "spike_press"]
    assert all(keys <= set(row) and row["stopped_same_tick"] == 1.0 for row in rows)
    text = capsys.readouterr().out
    assert "2 injections (0 on the simulated rig)" in text and "NOT met" in text
    assert main(["bench", "faults", "--runs", "2", "--sim-runs", "3"]) == 2


def test_the_injected_ctrl_c_raises_even_where_the_process_ignores_it():
    import os
    import signal

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a background process
    try:
        with pytest.raises(KeyboardInterrupt), faults.ctrl_c_raises():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs at the next bytecode; never this long
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
