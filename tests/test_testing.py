"""The user-facing test harness (moecare_tasks.testing): sessions, scripted outcomes and
faults, and the pytest plugin as a user's project would load it."""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import textwrap

import pytest

from moecare_tasks import testing
from moecare_tasks.errors import InputError
from tests.conftest import REPO

moecare_session = testing.moecare_session
"""The plugin's fixture, here without the plugin loaded (the last test loads it)."""


def test_a_session_runs_a_named_tree_and_exposes_metrics_and_events(moecare_session):
    session = moecare_session(
        "haircare", overrides={"n_probes": 2, "min_contacts": 2, "max_strokes": 1}
    )
    assert session.run() == "success"
    assert session.metrics["n_probes"] == 2 and session.metrics["n_probes_failed"] == 0
    kinds = [e["event"] for e in session.events]
    assert kinds.count("probe_end") == 2 and kinds[-1] == "run_end"


def test_scripted_outcomes_per_activation(moecare_session):
    session = moecare_session(
        "haircare",
        overrides={"n_probes": 3, "max_failed_probes": 5, "min_contacts": 2, "max_strokes": 1},
    )
    session.script("press", "real", "failure", "real")
    assert session.run() == "success"
    probes = session.metrics["probes"]
    assert [p["ok"] for p in probes] == [True, False, True]
    assert probes[1]["reason"] == "scripted failure of press"


def test_a_scripted_fault_when_a_node_starts(moecare_session):
    session = moecare_session("haircare", overrides={"n_probes": 1, "min_contacts": 1})
    session.on_start("press", lambda s: s.force_spike(5.0, duration_s=0.2))
    assert session.run() == "failure"  # the tree goes on past the probe, but has no contact
    (probe,) = session.metrics["probes"]
    assert not probe["ok"] and "above the limit" in probe["reason"]
    assert "too few contacts" in session.metrics["message"]
    assert any(e["event"] == "guard_tripped" for e in session.events)


def test_max_ticks_interrupts_and_retracts(moecare_session):
    session = moecare_session("haircare", overrides={"n_probes": 5})
    assert session.run(max_ticks=50) == "interrupted"
    assert session.metrics["status"] == "interrupted"
    assert any(e["event"] == "safe_retract" for e in session.events)
    with pytest.raises(RuntimeError):
        session.run()


def test_bad_input_is_reported_before_anything_runs(moecare_session, tmp_path):
    with pytest.raises(InputError, match="n_probes"):
        moecare_session("haircare", overrides={"n_probes": "ten"})
    session = moecare_session("haircare")
    with pytest.raises(ValueError, match="no skill called 'pres'"):
        session.script("pres", "failure")
    with pytest.raises(ValueError, match="outcomes must be"):
        session.script("press", "crash")
    with pytest.raises(ValueError, match="no node called"):
        session.on_start("nowhere", lambda s: None)


def test_the_plugin_gives_a_users_test_the_fixture(tmp_path):
    user_test = tmp_path / "test_my_tree.py"
    user_test.write_text(
        textwrap.dedent(
            """
            def test_my_tree(moecare_session):
                session = moecare_session("dressing", overrides={"n_probes": 1})
                session.script("select_probe", "failure")
                assert session.run() == "failure"  # nothing probed: no surface to give
                assert session.metrics["n_probes"] == 0
                assert "too few contacts" in session.metrics["message"]
            """
        )
    )
    registered = any(
        ep.value == "moecare_tasks.testing"
        for ep in importlib.metadata.entry_points(group="pytest11")
    )
    plugin = [] if registered else ["-p", "moecare_tasks.testing"]
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *plugin, str(user_test)],
        cwd=tmp_path,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 passed" in result.stdout
