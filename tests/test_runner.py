"""Both trees on the mock rig, and the safety behaviour of a run, tick by tick."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from py_trees.common import Status

from moecare_tasks.errors import InputError
from moecare_tasks.runner import Session, run_task
from tests.conftest import MOCK_CONFIG, REPO, interrupt_at_line


def tick_until(session: Session, condition, max_ticks: int = 20000) -> None:
    """Tick and step the session until `condition()` holds (fails the test otherwise)."""
    for _ in range(max_ticks):
        if condition():
            return
        assert session.tick() == Status.RUNNING, session.tree.root.feedback_message
        session.step()
    pytest.fail("condition never reached")


def pressing(session: Session) -> bool:
    press = session.node("press")
    return press.status == Status.RUNNING and session.rig.raw_arm.travelled_m > 0.005


@pytest.mark.parametrize("tree", ["haircare", "dressing", "map_scalp"])
def test_tree_runs_to_success_on_the_mock_rig(mock_session, tree):
    combing = ["max_strokes=2"] if tree == "haircare" else []
    session = mock_session(tree, "n_probes=4", *combing)
    outcome = session.run()
    assert outcome.status == "success" and outcome.exit_code == 0
    metrics = json.loads((outcome.folder / "metrics.json").read_text())
    assert metrics["tree"] == tree and metrics["status"] == "success"
    assert metrics["n_probes"] == 4 and metrics["n_probes_failed"] == 0
    assert 1.4 <= metrics["max_force_n"] <= 3.0
    assert metrics["wall_time_s"] > 0
    assert metrics["real_time_factor"] == pytest.approx(
        metrics["sim_time_s"] / metrics["wall_time_s"], rel=0.01
    )
    assert metrics["cpu_time_s"] > 0
    assert metrics["cpu_real_time_factor"] == pytest.approx(
        metrics["sim_time_s"] / metrics["cpu_time_s"], rel=0.01
    )
    split = metrics["wall_split_s"]  # where the wall time went, adding up to it
    assert {"tree_ticks", "rig_steps", "other"} <= split.keys() and min(split.values()) >= 0
    assert split["tree_ticks"] > 0 and split["rig_steps"] > 0
    assert sum(split.values()) == pytest.approx(metrics["wall_time_s"], abs=0.01)
    by_phase = metrics["wall_split_by_phase_s"]  # the same per phase, less the rest
    assert {"approach", "press"} <= by_phase.keys()
    total = sum(s for parts in by_phase.values() for s in parts.values())
    assert total == pytest.approx(sum(split.values()) - split["other"], abs=0.01)
    factors = metrics["real_time_factor_by_phase"]
    assert factors.keys() <= by_phase.keys() and factors["press"] > 0
    assert all(p["ok"] and p["n_contacts"] >= 1 for p in metrics["probes"])
    for name in ("log.jsonl", "tree.yaml", "tree.dot", "contacts.ply", "surface.ply"):
        assert (outcome.folder / name).stat().st_size > 0, name
    events = [json.loads(line) for line in (outcome.folder / "log.jsonl").read_text().splitlines()]
    kinds = {e["event"] for e in events}
    assert {"status", "reading", "force", "probe_begin", "probe_end", "run_end"} <= kinds
    # the probes spread over the sphere: no two targets closer than 2 cm
    targets = np.array([p["target_m"] for p in metrics["probes"]])
    gaps = np.linalg.norm(targets[:, None] - targets[None], axis=2) + np.eye(len(targets))
    assert gaps.min() > 0.02
    if combing:  # then it combed two lanes of the plan, in contact
        assert metrics["n_strokes"] == 2 and all(r["ok"] for r in metrics["strokes"])
        assert metrics["stroke_contact_fraction"] > 0.95


def test_probe_cycle_order_tick_by_tick(mock_session):
    session = mock_session("haircare", "n_probes=1", "min_contacts=1", "max_strokes=1")
    seen = []
    for _ in range(10000):
        status = session.tick()
        running = [b.name for b in session.tree.root.iterate() if b.status == Status.RUNNING]
        leaf = next((n for n in ("probe", "press", "retract", "move_home") if n in running), None)
        if leaf and (not seen or seen[-1] != leaf):
            seen.append(leaf)
        if status != Status.RUNNING:
            break
        session.step()
    assert status == Status.SUCCESS
    assert seen == ["probe", "press", "retract", "move_home"]
    # while pressing, the guard ran beside the press every tick
    guard_ticks = [
        json.loads(line)
        for line in (session.folder.path / "log.jsonl").read_text().splitlines()
        if '"force"' in line
    ]
    assert len(guard_ticks) > 10


def test_force_spike_stops_the_arm_in_the_same_tick_and_retracts(mock_session):
    session = mock_session("haircare", "n_probes=2", "max_strokes=1", "min_contacts=1")
    tick_until(session, lambda: pressing(session))
    arm = session.rig.raw_arm
    now = session.rig.clock.now()
    arm.config = dataclasses.replace(
        arm.config, force_spike_n=5.0, force_spike_start_s=now, force_spike_end_s=now + 0.04
    )
    tip_before = arm.fingertip_m()
    n_commands = len(arm.commands)
    session.tick()
    this_tick = [name for name, _ in arm.commands[n_commands:]]
    assert session.node("check_force").status == Status.FAILURE
    assert session.node("guarded_press").status == Status.FAILURE
    assert this_tick[0] == "stop", this_tick
    # the stop came before any new motion, and the only new motion is the retract (moving away)
    assert session.node("retract").status == Status.RUNNING
    standoff = session.watcher.get("/probe/standoff_T_base_tcp")
    np.testing.assert_allclose(arm.motion[1], standoff[:3, 3])
    session.step()
    tip_after = arm.fingertip_m()
    approach = arm.T[:3, 2]
    assert (tip_after - tip_before) @ approach < 0, "the fingertip kept advancing after the trip"
    tick_until(session, lambda: session.node("retract").status == Status.SUCCESS)
    probe = session.folder.probes[0]
    assert probe["ok"] is False and "above the limit 3.0 N" in probe["reason"]
    assert session.folder.metrics["max_force_n"] > 3.0
    outcome_status = None
    for _ in range(5000):
        outcome_status = session.tick()
        if outcome_status != Status.RUNNING:
            break
        session.step()
    # one failed probe is tolerated; the second touches, so the tree reconstructs and succeeds
    assert outcome_status == Status.SUCCESS
    assert session.finish("success").metrics["n_probes_failed"] == 1


def test_stale_wrench_fails_the_guard(mock_session):
    session = mock_session("haircare", "n_probes=2", "max_strokes=1", "min_contacts=1")
    tick_until(session, lambda: pressing(session))
    arm = session.rig.raw_arm
    arm.config = dataclasses.replace(arm.config, wrench_stale_after_s=session.rig.clock.now())
    for _ in range(30):  # 0.6 s at 50 Hz: past the 0.5 s limit
        session.tick()
        if session.node("check_force").status == Status.FAILURE:
            break
        session.step()
    assert session.node("check_force").status == Status.FAILURE
    assert "stale wrench" in session.node("check_force").feedback_message
    assert arm.commands[-2][0] == "stop" or not session.node("press").moving
    tick_until(session, lambda: session.folder.probes[0]["ok"] is not None)
    assert "stale wrench" in session.folder.probes[0]["reason"]


def test_stale_camera_fails_the_guard(mock_session):
    session = mock_session("haircare", "n_probes=2", "max_strokes=1", "min_contacts=1")
    tick_until(session, lambda: pressing(session))
    session.rig.camera.stale_after_s = session.rig.clock.now()
    tick_until(session, lambda: session.folder.probes[0]["ok"] is not None)
    assert "stale camera frame" in session.folder.probes[0]["reason"]


def test_preemption_terminates_the_press_and_stops_motion(mock_session):
    session = mock_session("haircare", "n_probes=1", "max_strokes=1", "min_contacts=1")
    tick_until(session, lambda: pressing(session))
    arm = session.rig.raw_arm
    assert arm.motion is not None
    session.preempt()
    assert session.node("press").status == Status.INVALID
    assert arm.commands[-1][0] == "stop" and arm.motion is None
    position = arm.T[:3, 3].copy()
    session.step()
    np.testing.assert_array_equal(arm.T[:3, 3], position)


def test_interrupted_run_keeps_a_valid_partial_metrics(mock_session):
    session = mock_session(
        "haircare", "n_probes=10", "max_strokes=1", progress=interrupt_at_line(2)
    )
    outcome = session.run()
    assert outcome.status == "interrupted" and outcome.exit_code == 1
    metrics = json.loads((outcome.folder / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    assert metrics["n_probes"] >= 2 and metrics["probes"][0]["ok"] is True
    log = (outcome.folder / "log.jsonl").read_text()
    assert '"safe_retract"' in log and "retracted" in log
    assert not session.rig.raw_arm.state().moving


def test_ctrl_c_on_the_command_line_retracts_and_writes_metrics(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "moecare_tasks.cli",
            "run",
            "haircare",
            "--rig",
            "mock",
            "--set",
            "rig.tick_hz=5",
            "--set",  # far longer than the wait for two probes, even on a busy machine
            "n_probes=1000",
            "--set",
            "run.max_duration_s=1000000",
            "--out",
            str(out),
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A shell's background job starts with SIGINT ignored, and Python then keeps it so:
        # give the child the default disposition, as an operator's terminal would.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        metrics_file = out / "metrics.json"
        if metrics_file.exists() and json.loads(metrics_file.read_text())["n_probes"] >= 2:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    stdout, _ = process.communicate(timeout=60)
    assert process.returncode == 1, stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    assert metrics["n_probes"] >= 2
    assert "interrupted" in stdout


def test_a_tree_cannot_loosen_the_rig_force_ceiling(tmp_path):
    with pytest.raises(InputError) as info:
        run_task("haircare", MOCK_CONFIG, ["force_limit_n=9"], tmp_path / "run")
    message = info.value.format()
    assert "exceeds the rig's force_ceiling_n of 8.0 N" in message
    assert "probe_cycle.yaml:" in message
    assert not (tmp_path / "run").exists()


def test_unknown_tree_name_suggests_the_nearest():
    with pytest.raises(InputError) as info:
        run_task("haircar", MOCK_CONFIG)
    assert "did you mean 'haircare'" in info.value.format()


def test_a_refused_probe_is_closed_and_not_chosen_again(mock_session):
    from moecare_tasks.rigs.interfaces import MotionRefused

    session = mock_session("haircare", "n_probes=3", "max_strokes=1", "min_contacts=2")
    arm = session.rig.arm
    original = arm.move_linear
    refused, calls = [], []

    def refuse_first_probe(T, speed, accel):
        calls.append(T)
        if len(calls) == 2:  # move_home, then the first probe's approach
            refused.append(T[:3, 3].copy())
            raise MotionRefused("the straight line passes through a singularity")
        original(T, speed, accel)

    arm.move_linear = refuse_first_probe
    outcome = session.run()
    probes = outcome.metrics["probes"]
    assert outcome.status == "success" and len(refused) == 1
    assert probes[0]["ok"] is False and "singularity" in probes[0]["reason"]
    assert all(p["ok"] is not None for p in probes), "every probe record is closed"
    assert all(p["ok"] for p in probes[1:])
    first = np.array(probes[0]["target_m"])
    assert all(np.linalg.norm(np.array(p["target_m"]) - first) > 0.01 for p in probes[1:])


def test_move_home_rises_before_moving_across(mock_session):
    session = mock_session("haircare", "n_probes=1", "max_strokes=1", "min_contacts=1")
    arm = session.rig.raw_arm
    start = arm.T[:3, 3].copy()
    arm.T[:3, 3] = start + np.array([0.1, -0.1, -0.15])
    low = arm.T[:3, 3].copy()
    session.tick()
    first_goal = arm.motion[1]
    np.testing.assert_allclose(first_goal[:2], low[:2])
    assert first_goal[2] == pytest.approx(start[2])
    arrived = []
    for _ in range(2000):
        session.tick()
        if session.node("move_home").status == Status.SUCCESS:
            arrived.append(arm.T[:3, 3].copy())
            break
        session.step()
    assert arrived, "move_home never arrived"
    np.testing.assert_allclose(arrived[0], start, atol=1e-6)


def test_a_press_that_touches_nothing_tells_the_surface_model_its_path(mock_session):
    session = mock_session("haircare", "n_probes=2", "max_strokes=1")
    arm = session.rig.raw_arm  # the subject is smaller than the perception expects
    arm.config = dataclasses.replace(arm.config, subject_radius_m=0.03)
    outcome = session.run()
    probes = outcome.metrics["probes"]
    assert [p["ok"] for p in probes] == [False, False]
    assert all(p["reason"].startswith("no contact within 60 mm") for p in probes)
    paths = session.context.perception.free_paths
    assert len(paths) == 2
    for (start, end), probe in zip(paths, probes, strict=True):
        travel = end - start
        assert np.linalg.norm(travel) == pytest.approx(0.06, abs=1e-3)  # max_depth_m
        assert travel @ -np.asarray(probe["normal"]) == pytest.approx(0.06, abs=1e-3)


def test_a_force_on_the_way_in_stops_the_approach(mock_session):
    session = mock_session("haircare", "n_probes=1", "max_strokes=1", "min_contacts=1")
    probe = session.node("probe")
    tick_until(session, lambda: probe.status == Status.RUNNING and probe.moving)
    arm = session.rig.raw_arm
    now = session.rig.clock.now()
    arm.config = dataclasses.replace(
        arm.config, force_spike_n=5.0, force_spike_start_s=now, force_spike_end_s=now + 0.04
    )
    n_commands = len(arm.commands)
    session.tick()
    assert session.node("approach_force_guard").status == Status.FAILURE
    assert arm.commands[n_commands][0] == "stop"
    assert session.node("press").status == Status.INVALID  # never started


def test_the_way_in_slows_where_the_fingers_come_near_the_surface_estimate(mock_session):
    session = mock_session(
        "haircare", "n_probes=1", "max_strokes=1", "min_contacts=1", "standoff_m=0.015"
    )  # the stand-off inside the slow zone, so the way in crosses into it
    probe, arm = session.node("probe"), session.rig.raw_arm
    perception = session.context.perception
    near_m, near_speed = probe.params["near_clearance_m"], probe.params["near_speed_mps"]
    speeds_near, speeds_clear = [], []
    tick_until(session, lambda: probe.status == Status.RUNNING)
    while probe.status == Status.RUNNING:
        if arm.motion is not None:
            tip = arm.fingertip_m()[None]
            # The mock's clearance: the sphere less 2 of its standard deviations.
            near = perception.surface_clearance(tip, 2.0)[0] < near_m - 1e-6
            (speeds_near if near else speeds_clear).append(arm.motion[4])
        assert session.tick() in (Status.RUNNING, Status.SUCCESS)
        session.step()
    assert probe.status == Status.SUCCESS
    assert speeds_near and max(speeds_near) <= near_speed
    assert max(speeds_clear) == pytest.approx(probe.params["speed_mps"])


def test_a_candidate_whose_way_down_meets_the_surface_estimate_is_skipped(mock_session):
    session = mock_session("haircare", "n_probes=3", "max_strokes=1")
    perception = session.context.perception
    wall_x = float(perception.center[0])

    def clearance(points: np.ndarray, n_std: float = 2.0) -> np.ndarray:
        # An estimate with a wall at x = wall_x: everything beyond it is "inside".
        return np.where(np.asarray(points)[:, 0] > wall_x, -1.0, 1.0)

    perception.surface_clearance = clearance
    outcome = session.run()
    targets = np.array([p["target_m"] for p in outcome.metrics["probes"]])
    assert len(targets) == 3
    # The way down keeps the whole finger axis on this side of the wall.
    assert np.all(targets[:, 0] < wall_x)


@pytest.mark.parametrize("tree", ["haircare", "map_scalp", "head_pat", "dressing"])
def test_the_shipped_trees_load_within_the_real_rigs_limits_once_told_them(tree):
    from moecare_tasks.config import REPO_ROOT, load_config
    from moecare_tasks.errors import InputErrors
    from moecare_tasks.runner import check_against_rig
    from moecare_tasks.tree_loader import load_tree

    path = REPO_ROOT / "trees" / f"{tree}.yaml"
    config = load_config(REPO_ROOT / "configs" / "real.yaml")
    with pytest.raises(InputErrors):  # the defaults are the simulated rig's limits
        check_against_rig(load_tree(path), config)
    limits = config.rig.limits
    told = {
        "travel_speed_mps": str(limits.speed_mps),
        "travel_accel_mps2": str(limits.accel_mps2),
        "max_sensor_age_s": str(limits.sensor_max_age_s),
    }
    check_against_rig(load_tree(path, told), config)
