"""The care motions on the mock rig: comb lanes planned on the estimate, the stroke's force
loop over a true surface that rises and falls under the estimate, a force spike mid-stroke,
contact lost for good, the hair's drag (friction, a caught tangle) beside the pressing
force, and pats."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks.rigs.interfaces import MotionRefused
from moecare_tasks.sim.hair_strands import HairTangles
from moecare_tasks.testing import TreeSession
from perception.care_paths import (
    advancing,
    covered_fraction,
    lane_paths,
    smoothed_normals,
    spread_points,
)
from skills.care import BACK_ALONG_M, fingertip
from skills.care_plans import Lane

CENTRE = np.array([0.5, 0.0, 0.2])  # the mock rig's sphere (configs/mock.yaml)
RADIUS = 0.09
STIFFNESS = 200.0
# Lanes 6 cm apart: the first (nearest the arm) then runs 19 cm, long enough for the loop's
# tests; at 4 cm the outermost plane grazes the sphere's side and its lane is 11 cm long.
QUICK = {
    "n_probes": 1,
    "min_contacts": 1,
    "max_strokes": 1,
    "stroke_force_n": 0.5,
    "lane_spacing_m": 0.06,
}


def sphere_cap(n: int = 3000, min_z: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(n) + 0.5
    z = 1.0 - i / n * (1.0 - min_z)
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z**2)
    normals = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return CENTRE + RADIUS * normals, normals


def test_lanes_run_front_to_back_side_by_side_and_cover_the_region():
    points, normals = sphere_cap()
    lanes = lane_paths(points, normals, np.array([-1.0, 0.0, 0.0]), 0.02, 0.005)
    assert len(lanes) >= 5
    offsets = [lane.offset_m for lane in lanes]
    assert np.allclose(np.diff(offsets), 0.02)
    for lane in lanes:
        xs = lane.points_m[:, 0]
        assert xs[0] > xs[-1]  # from the front (+x) towards the back
        steps = np.linalg.norm(np.diff(lane.points_m, axis=0), axis=1)
        assert steps.max() < 0.02
    paths = [lane.points_m for lane in lanes]
    assert covered_fraction(points, paths, 0.02) > 0.9
    assert covered_fraction(points, paths[:1], 0.02) < 0.4


def test_a_lane_whose_plane_grazes_the_side_runs_along_it_not_up_and_down():
    # A sphere down to its equator: the outermost planes graze its sides, where each band
    # holds a patch of samples.
    points, normals = sphere_cap(6000, min_z=0.0)
    direction = np.array([-1.0, 0.0, 0.0])

    def reversals(path: np.ndarray) -> int:
        """How often the path turns between climbing and descending."""
        climbs = np.sign(np.diff(path[:, 2]))
        climbs = climbs[climbs != 0]
        return int(np.sum(climbs[1:] != climbs[:-1]))

    for smooth_m, most in ((0.0, None), (0.04, 1)):
        lanes = lane_paths(points, normals, direction, 0.04, 0.005, smooth_m=smooth_m)
        side = max(lanes, key=lambda lane: abs(lane.offset_m))
        if most is None:
            assert reversals(side.points_m) > 2  # unsmoothed, it goes up and down the side
        else:
            assert reversals(side.points_m) <= most
    # Smoothing keeps the lanes' ends where they were.
    for plain, smooth in zip(
        lane_paths(points, normals, direction, 0.04, 0.005, smooth_m=0.0),
        lane_paths(points, normals, direction, 0.04, 0.005),
        strict=True,
    ):
        np.testing.assert_allclose(smooth.points_m[[0, -1]], plain.points_m[[0, -1]], atol=1e-9)


def test_a_hole_in_the_samples_is_bridged_and_a_wide_gap_cuts_the_lane():
    points, normals = sphere_cap()
    top = CENTRE + RADIUS * np.array([0.0, 0.0, 1.0])
    for hole_m, bridged in ((0.03, True), (0.09, False)):
        keep = np.linalg.norm(points - top, axis=1) > hole_m / 2
        lanes = lane_paths(points[keep], normals[keep], np.array([-1.0, 0.0, 0.0]), 0.02, 0.005)
        middle = min(lanes, key=lambda lane: abs(lane.offset_m))
        xs = middle.points_m[:, 0] - CENTRE[0]
        steps = np.linalg.norm(np.diff(middle.points_m, axis=0), axis=1)
        assert steps.max() < 0.02
        # Bridged: one lane over the top from the front to the back; cut: one side of it.
        assert (xs.max() > 0.05 and xs.min() < -0.05) == bridged


def test_smoothed_normals_turn_smoothly_over_a_bumpy_path():
    x = np.linspace(0.0, 0.1, 21)
    rng = np.random.default_rng(0)
    noisy = np.column_stack([rng.normal(0, 0.3, 21), rng.normal(0, 0.3, 21), np.ones(21)])
    smooth = smoothed_normals(np.column_stack([x, 0 * x, 0 * x]), noisy, 0.03)
    assert np.allclose(np.linalg.norm(smooth, axis=1), 1.0)

    def turn(n: np.ndarray) -> float:
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        return float(np.arccos(np.clip((n[1:] * n[:-1]).sum(1), -1.0, 1.0)).max())

    assert turn(smooth) < 0.5 * turn(noisy)


def test_a_lane_keeps_only_points_that_advance_over_the_surface():
    x = np.array([0.0, 0.005, 0.005, 0.0052, 0.01, 0.015])
    z = np.array([0.0, 0.0, 0.004, 0.008, 0.0, 0.0])  # points 2, 3 stack along the normal
    points = np.column_stack([x, 0 * x, z])
    kept = advancing(points, np.tile([0.0, 0.0, 1.0], (6, 1)), 0.0025)
    assert kept.tolist() == [0, 1, 4, 5]


def test_spread_points_start_near_and_spread():
    points, _ = sphere_cap()
    chosen = spread_points(points, 6, start_m=points[100])
    assert chosen[0] == 100 and len(set(chosen)) == 6
    gaps = np.linalg.norm(points[chosen][:, None] - points[chosen][None], axis=2)
    assert gaps[~np.eye(6, dtype=bool)].min() > 0.03


def test_a_lane_interpolates_and_finds_the_progress_of_a_point():
    x = np.linspace(0.0, 0.1, 11)
    lane = Lane(1, np.column_stack([x, 0 * x, 0 * x]), np.tile([0.0, 0.0, 1.0], (11, 1)))
    assert lane.length_m == pytest.approx(0.1)
    point, normal = lane.at(0.055)
    assert point == pytest.approx([0.055, 0.0, 0.0]) and normal == pytest.approx([0, 0, 1])
    assert lane.progress(np.array([0.031, 0.002, 0.01]), 0.03) == pytest.approx(0.031)


def scripted_surface(session: TreeSession, radius_of) -> None:
    """The mock rig's true subject: a sphere around CENTRE whose radius `radius_of(tip)`
    varies, so the estimate (the plain sphere) is wrong by as much."""
    arm = session.runner.rig.raw_arm
    plain = arm.contact_force_n

    def force() -> np.ndarray:
        offset = arm.fingertip_m() - CENTRE
        distance = float(np.linalg.norm(offset))
        spike = plain() - _sphere_force(arm.fingertip_m())
        depth = radius_of(arm.fingertip_m()) - distance
        return spike + (STIFFNESS * depth * offset / distance if depth > 0 else 0.0)

    arm.contact_force_n = force


def _sphere_force(tip: np.ndarray) -> np.ndarray:
    offset = tip - CENTRE
    distance = float(np.linalg.norm(offset))
    depth = RADIUS - distance
    return STIFFNESS * depth * offset / distance if depth > 0 else np.zeros(3)


def quick_session(tmp_path, tree: str = "haircare", **overrides) -> TreeSession:
    quick = QUICK if tree == "haircare" else {"n_probes": 1}
    return TreeSession(tree, tmp_path / "run", overrides={**quick, **overrides})


def forces_while(session: TreeSession, node: str) -> list[float]:
    """The guard's force events while `node` ran (from its start to its end)."""
    events, out, running = session.events, [], False
    for e in events:
        if e["event"] == "status" and e["node"] == node:
            running = e["status"] == "RUNNING"
        elif running and e["event"] == "force":
            out.append(e["force_n"])
    return out


def test_the_stroke_holds_the_force_over_a_surface_that_rises_and_falls(tmp_path):
    session = quick_session(tmp_path, comb_updates_map=True)
    # 3 mm above and below the estimate, every 12 cm along the lanes (base x).
    scripted_surface(session, lambda tip: RADIUS + 0.003 * np.sin(2 * np.pi * tip[0] / 0.12))
    assert session.run() == "success"
    metrics = session.metrics
    (stroke,) = metrics["strokes"]
    assert stroke["ok"], stroke["reason"]
    assert stroke["length_m"] > 0.15
    assert metrics["n_strokes"] == 1
    assert metrics["stroke_contact_fraction"] >= 0.95
    assert metrics["stroke_force_in_band_fraction"] >= 0.9
    assert metrics["stroke_max_force_n"] < 1.0
    # The fingertips followed the true surface, not the estimate: their distance to the
    # centre went up and down with it.
    path = np.asarray(stroke["contact_path_m"])
    truth = RADIUS + 0.003 * np.sin(2 * np.pi * path[:, 0] / 0.12)
    distance = np.linalg.norm(path - CENTRE, axis=1)
    assert np.ptp(distance) > 0.004
    assert np.abs(distance - (truth - 0.5 / STIFFNESS)).max() < 0.002
    # The strokes' contacts conditioned the surface model (the mock's contacts grew).
    assert len(session.runner.context.perception.points) > 1
    assert metrics["scalp_coverage_fraction"] > 0.0


def test_a_force_spike_mid_stroke_stops_the_arm_in_the_same_tick_and_lifts(tmp_path):
    session = quick_session(tmp_path)
    spikes = []

    def spike_later(s: TreeSession) -> None:
        start = s.runner.rig.clock.now() + 9.0  # descend ~6 s, then sliding
        spikes.append(start)
        s.force_spike(5.0, duration_s=0.2, start_s=start)

    session.on_start("stroke", spike_later)
    session.run()
    metrics = session.metrics
    (stroke,) = metrics["strokes"]
    assert not stroke["ok"] and "above the limit" in stroke["reason"]
    assert 0.01 < stroke["progress_m"] < stroke["length_m"]
    trip = next(e for e in session.events if e["event"] == "guard_tripped")
    assert trip["t_s"] == pytest.approx(spikes[0], abs=0.021)
    commands = session.runner.rig.raw_arm.commands
    assert ("stop", pytest.approx(trip["t_s"], abs=1e-6)) in commands
    # The lift ran after it, and ended clear of the subject.
    lifts = [e for e in session.events if e["event"] == "status" and e["node"] == "lift"]
    assert [e["status"] for e in lifts if e["t_s"] >= trip["t_s"]][:2] == ["RUNNING", "SUCCESS"]
    tip = session.runner.rig.raw_arm.fingertip_m()
    assert np.linalg.norm(tip - CENTRE) - RADIUS > 0.02


def test_contact_lost_for_a_short_dip_is_reacquired(tmp_path):
    session = quick_session(tmp_path)
    # A 6 mm dip 2 cm long across the lanes' way.
    dip = lambda tip: RADIUS - (0.006 if 0.49 < tip[0] < 0.51 else 0.0)  # noqa: E731
    scripted_surface(session, dip)
    assert session.run() == "success"
    (stroke,) = session.metrics["strokes"]
    assert stroke["ok"], stroke["reason"]
    assert stroke["n_contact_steps"] < stroke["n_steps"]  # it was out of contact for a while
    assert session.metrics["stroke_contact_fraction"] > 0.8


def test_contact_lost_for_good_ends_the_stroke_with_the_reason_and_lifts(tmp_path):
    session = quick_session(tmp_path)
    # Past x = 0.5 the subject falls 5 cm away (beyond the stroke's 2 cm depth limit).
    scripted_surface(session, lambda tip: RADIUS - (0.05 if tip[0] < 0.5 else 0.0))
    session.run()
    (stroke,) = session.metrics["strokes"]
    assert not stroke["ok"]
    assert "lost contact" in stroke["reason"] and "found none within 20 mm" in stroke["reason"]
    assert 0.0 < stroke["progress_m"] < stroke["length_m"]
    assert session.runner.rig.raw_arm.fingertip_m()[2] > CENTRE[2] + RADIUS - 0.05


def test_a_lane_the_arm_refuses_part_way_is_combed_on_from_where_it_stopped(tmp_path):
    session = quick_session(tmp_path, max_strokes=2)
    arm = session.runner.rig.raw_arm
    servo = arm.servo_linear
    refused: list[float] = []

    def once_past_the_top(T, speed_mps, accel_mps2):
        # From the configuration it is in, the arm refuses the line past the top, once.
        if not refused and T[0, 3] < CENTRE[0]:
            refused.append(T[0, 3])
            raise MotionRefused("the straight line passes through a singularity (scripted)")
        servo(T, speed_mps, accel_mps2)

    arm.servo_linear = once_past_the_top
    assert session.run() == "success"
    first, rest = session.metrics["strokes"]
    assert not first["ok"] and "singularity (scripted)" in first["reason"]
    assert 0.03 < first["progress_m"] < first["length_m"] - 0.03
    assert rest["index"] == first["index"]
    assert rest["ok"], rest["reason"]
    assert rest["length_m"] == pytest.approx(first["length_m"] - first["progress_m"], abs=0.01)
    (resumed,) = [e for e in session.events if e["event"] == "lane_resumed"]
    assert resumed["from_m"] == pytest.approx(first["progress_m"])
    # The rest began where the first part stopped, not back at the lane's start.
    start = np.asarray(rest["contact_path_m"])[0]
    end = np.asarray(first["contact_path_m"])[-1]
    assert np.linalg.norm(start - end) < 0.015


def test_where_the_stand_off_above_a_refused_stroke_is_out_of_reach_it_lifts_back_along(tmp_path):
    session = quick_session(tmp_path, max_strokes=2)
    arm, rig_arm = session.runner.rig.raw_arm, session.runner.rig.arm
    servo, can_reach = arm.servo_linear, rig_arm.can_reach
    stopped: list[float] = []
    strokes: list[float] = []
    session.on_start("stroke", lambda s: strokes.append(s.runner.rig.clock.now()))

    def once_past_the_top(T, speed_mps, accel_mps2):
        if not stopped and T[0, 3] < CENTRE[0]:
            stopped.append(arm.T[0, 3])
            raise MotionRefused("the straight line passes through a singularity (scripted)")
        servo(T, speed_mps, accel_mps2)

    def not_beside_the_base(T, joint=False, via=()):
        # Once the first stroke stopped, until the next begins, stand-offs (fingertips 2 cm
        # or more clear) less than 6 cm back along the lane (it runs to -x) are out of reach.
        clear = np.linalg.norm(fingertip(session.runner.context, T) - CENTRE) - RADIUS
        if stopped and len(strokes) == 1 and clear > 0.02 and T[0, 3] < stopped[0] + 0.06:
            return False
        return can_reach(T, joint, via)

    arm.servo_linear = once_past_the_top
    rig_arm.can_reach = not_beside_the_base
    assert session.run() == "success"
    (back,) = [e for e in session.events if e["event"] == "standoff_back_along"]
    assert back["back_m"] in BACK_ALONG_M and back["along_m"] == pytest.approx(
        session.metrics["strokes"][0]["progress_m"]
    )
    first, rest = session.metrics["strokes"]
    assert not first["ok"] and rest["ok"] and rest["index"] == first["index"]
    assert not [e for e in session.events if e["event"] in ("leave_subject", "retract_backs_off")]
    lifts = [e["status"] for e in session.events if e["event"] == "status" and e["node"] == "lift"]
    assert "FAILURE" not in lifts
    # The way back followed the lane up off the sphere (a straight line to a stand-off back
    # along it would cut into the sphere): the wrist felt no more than the stroke's force.
    with np.load(tmp_path / "run" / "trajectory.npz") as trajectory:
        t, phase = trajectory["t_s"], trajectory["phase"]
        force = np.linalg.norm(trajectory["force_wrist_n"], axis=1)
    after = (t >= back["t_s"]) & (t < back["t_s"] + 5.0) & (phase == "retract")
    assert after.sum() > 20 and force[after].max() < 0.75


def test_a_lane_combed_to_its_end_whose_lift_is_refused_succeeds_and_the_retract_lifts(tmp_path):
    session = quick_session(tmp_path)
    arm = session.runner.rig.raw_arm
    move = arm.move_linear
    refused: list[float] = []
    sliding = {}
    session.on_start("stroke", lambda s: sliding.setdefault("yes", True))

    def refuse_the_first_lift(T, speed_mps, accel_mps2):
        # Once the stroke has begun, the first line that takes the fingertips out to the
        # stand-off (3 cm above the sphere) is refused.
        tip = fingertip(session.runner.context, T)
        clear = np.linalg.norm(tip - CENTRE) - RADIUS
        if sliding and not refused and clear > 0.02:
            refused.append(clear)
            raise MotionRefused("out of reach (scripted)")
        move(T, speed_mps, accel_mps2)

    arm.move_linear = refuse_the_first_lift
    assert session.run() == "success"
    (stroke,) = session.metrics["strokes"]
    assert refused
    assert stroke["ok"] and "lift left to the retract" in stroke["reason"]
    assert stroke["progress_m"] == pytest.approx(stroke["length_m"], abs=1e-3)
    assert np.linalg.norm(arm.fingertip_m() - CENTRE) - RADIUS > 0.02  # lifted out


HAIR_M = 0.005  # the mock's sphere taken as 5 mm of hair over a scalp


def hair_drag(session: TreeSession, tangle=None, friction: float = 0.0, after_s: float = 9.0):
    """Add to the mock's sphere the hair's friction (`friction` times the pressing force,
    against the motion, along the sphere) and, `after_s` into the stroke (sliding), a tangle
    at the fingertip: `tangle` (top above the scalp m, stiffness N/m, strength N). Returns
    the dict that holds the tangles once made."""
    arm = session.runner.rig.raw_arm
    plain = arm.contact_force_n
    held: dict = {}
    session.on_start("stroke", lambda s: held.setdefault("at", s.runner.rig.clock.now() + after_s))

    def force() -> np.ndarray:
        tip = arm.fingertip_m()
        offset = tip - CENTRE
        normal = offset / np.linalg.norm(offset)
        height = np.linalg.norm(offset) - (RADIUS - HAIR_M)
        total = plain()
        if friction and arm.motion is not None and total @ normal > 0:
            along = arm.motion[1] - arm.motion[0]
            along -= (along @ normal) * normal
            if np.linalg.norm(along) > 1e-9:
                total = total - friction * (total @ normal) * along / np.linalg.norm(along)
        if tangle is not None and "at" in held and arm.clock.now() >= held["at"]:
            if "tangles" not in held:
                top, stiffness, strength = tangle
                held["tangles"] = HairTangles([tip], [normal], [0.006], [top], [stiffness],
                                              [strength])  # fmt: skip
            total = total + held["tangles"].step(tip[None], [height], normal[None])[0]
        return total

    arm.contact_force_n = force
    return held


def test_the_loop_holds_the_pressing_force_and_reports_the_drag_apart(tmp_path):
    session = quick_session(tmp_path)
    hair_drag(session, friction=0.4)
    assert session.run() == "success"
    metrics = session.metrics
    (stroke,) = metrics["strokes"]
    assert stroke["ok"], stroke["reason"]
    assert metrics["stroke_force_in_band_fraction"] >= 0.9
    assert metrics["n_catches"] == 0
    assert 0.15 < metrics["stroke_max_drag_n"] < 0.3  # 0.4 of the 0.5 N pressed
    # Pressed to 0.5 N along the normal (2.5 mm into the sphere), not to 0.5 N in all.
    path = np.asarray(stroke["contact_path_m"])
    depth = RADIUS - np.linalg.norm(path - CENTRE, axis=1)
    assert np.median(depth) == pytest.approx(0.5 / STIFFNESS, abs=2e-4)


def test_a_caught_tangle_is_noticed_and_the_stroke_lifts_over_it_and_goes_on(tmp_path):
    session = quick_session(tmp_path)
    held = hair_drag(session, tangle=(0.004, 60.0, 0.8))
    assert session.run() == "success"
    metrics = session.metrics
    (stroke,) = metrics["strokes"]
    assert stroke["ok"], stroke["reason"]
    assert metrics["n_catches"] == stroke["n_catches"] >= 1
    assert 0.3 <= metrics["stroke_max_drag_n"] < 1.0
    assert held["tangles"].n_catches >= 1 and held["tangles"].max_pull_n < 1.0
    names = [e["event"] for e in session.events]
    assert names.index("stroke_catch") < names.index("stroke_freed")
    assert metrics["stroke_contact_fraction"] > 0.8


def test_a_tangle_that_holds_stops_the_stroke_at_the_drag_limit_and_lifts(tmp_path):
    session = quick_session(tmp_path)
    held = hair_drag(session, tangle=(0.02, 60.0, 5.0))  # 20 mm tall, 5 N strong: it holds
    session.run()
    (stroke,) = session.metrics["strokes"]
    assert not stroke["ok"] and "caught: drag" in stroke["reason"]
    assert "the limit 1.0 N" in stroke["reason"]
    # Never pulled harder than the limit (but by one tick's growth).
    assert 0.95 < held["tangles"].max_pull_n <= 1.0 + 0.02
    ended = next(e for e in session.events if e["event"] == "stroke_end")
    commands = session.runner.rig.raw_arm.commands
    assert ("stop", pytest.approx(ended["t_s"], abs=0.021)) in commands
    tip = session.runner.rig.raw_arm.fingertip_m()
    assert np.linalg.norm(tip - CENTRE) - RADIUS > 0.02  # lifted out


def test_head_pat_pats_each_point_to_its_force(tmp_path):
    session = quick_session(tmp_path, "head_pat", n_pats=3)
    assert session.run() == "success"
    metrics = session.metrics
    assert metrics["n_pats"] == 3
    assert all(p["ok"] for p in metrics["pats"])
    assert 0.5 <= metrics["pat_max_force_n"] < 0.75
    assert metrics["pat_force_in_band_fraction"] > 0.9


def test_lanes_the_arm_cannot_take_are_dropped_with_the_reason(tmp_path):
    # The arm reaches no TCP pose beyond x = 0.5 m: the front half of the head.
    session = quick_session(tmp_path, max_strokes=30)
    session.runner.rig.raw_arm.can_reach = lambda T, joint=False, via=(): bool(T[0, 3] < 0.5)
    session.run()
    metrics = session.metrics
    dropped = metrics["strokes_dropped"]
    kept = metrics["strokes_planned"] - len(dropped)
    assert kept >= 1
    assert all("the arm refuses the stroke" in d["reason"] for d in dropped)
    # Every kept lane was cut to where the arm can take it: the back half.
    for stroke in metrics["strokes"]:
        assert np.asarray(stroke["contact_path_m"])[:, 0].max() < 0.5 + 0.01
        assert stroke["length_m"] > 0.03


def test_the_haircare_bench_checks_its_input_and_prints_its_rows(capsys):
    from moecare_tasks.benches.haircare import HaircareBenchConfig, format_table
    from moecare_tasks.cli import main

    with pytest.raises(ValueError, match="unknown variants"):
        HaircareBenchConfig(variants=("mapped", "painted"))
    assert main(["bench", "haircare", "--variants", "mapped,painted"]) == 2
    assert "unknown variants ['painted']" in capsys.readouterr().err
    row = {"head_seed": 101, "variant": "mapped", "n_strokes": 2, "stroke_contact_fraction": 0.97}
    table = format_table([row, {"head_seed": 101, "variant": "prior"}])
    header, first, second = table.splitlines()
    assert "contact %" in header and "97%" in first and "mapped" in first
    assert second.split()[:3] == ["101", "prior", "-"]


def test_the_haircare_bench_goals_hold_the_mapped_rows_and_the_whole_session_only():
    from moecare_tasks.benches.goals import GOALS
    from moecare_tasks.benches.haircare import goals

    good = {
        "variant": "mapped",
        "stroke_true_contact_fraction": 0.99,
        "stroke_true_force_in_band_fraction": 0.93,
        "stroke_true_max_force_n": 0.6,
        "stroke_scalp_within_3mm_fraction": 0.97,
        "scalp_coverage_true_fraction": 0.85,
        "rig_time_s": 250.0,
        "strokes_left": 0,
    }
    prior = {**good, "variant": "prior", "stroke_true_contact_fraction": 0.2}
    assert all(goals([good, prior]).values())
    slow = {**good, "rig_time_s": 320.0}
    session, coverage = (
        f"{g.what}: {g.bound}" for g in (GOALS["haircare.session"], GOALS["haircare.coverage"])
    )
    assert [k for k, ok in goals([good, slow]).items() if not ok] == [session]
    # A run cut short by --strokes says nothing about the session or the coverage.
    partial = {**good, "rig_time_s": 90.0, "strokes_left": 3, "scalp_coverage_true_fraction": 0.3}
    assert [k for k, ok in goals([partial]).items() if not ok] == [coverage, session]
    # Rows without the map judge no goal: they are the baselines.
    assert goals([prior]) == {}


def test_the_haircare_benchs_hair_surface_projects_onto_the_hair():
    import trimesh

    from moecare_tasks.benches.haircare import HairSurfaceView

    view = HairSurfaceView.__new__(HairSurfaceView)  # the projection alone, on a sphere
    view._hair, view._scene = trimesh.creation.icosphere(subdivisions=4, radius=0.1), None
    points, normals = view.project_to_surface(np.array([[0.2, 0.0, 0.0], [0.0, 0.03, 0.0]]))
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 0.1, atol=1e-3)
    np.testing.assert_allclose(normals, [[1, 0, 0], [0, 1, 0]], atol=0.05)


def test_the_stroke_slows_with_the_force_error_down_to_its_floor():
    from skills.care import speed_fraction

    assert speed_fraction(0.5, 0.5, 0.5) == 1.0
    assert speed_fraction(0.25, 0.5, 0.5) == pytest.approx(0.75)  # half the target off
    assert speed_fraction(0.75, 0.5, 0.5) == pytest.approx(0.75)  # either way
    assert speed_fraction(2.0, 0.5, 0.5) == pytest.approx(0.5)  # no slower than the floor
    assert speed_fraction(0.0, 0.5, 0.25) == pytest.approx(0.25)


def test_the_strokes_pressing_force_comes_from_the_source_it_is_told():
    from types import SimpleNamespace

    from skills.care import pressing_and_drag

    wrist = SimpleNamespace(force_n=np.array([0.1, 0.0, 0.4]))  # 0.4 N pressing, 0.1 N drag
    rig = SimpleNamespace(
        arm=SimpleNamespace(wrench=lambda: wrist), clock=SimpleNamespace(now=lambda: 10.0)
    )
    estimates = {"fresh": (np.array([0.3, 0.0, 0.7]), 9.9), "stale": (np.array([0, 0, 0.9]), 1.0)}

    def skill(estimate: str) -> SimpleNamespace:
        return SimpleNamespace(
            context=SimpleNamespace(rig=rig), read=lambda key: estimates[estimate]
        )

    up = np.array([0.0, 0.0, 1.0])
    assert pressing_and_drag(skill("fresh"), up, 0.5, "wrist") == pytest.approx((0.4, 0.1))
    assert pressing_and_drag(skill("fresh"), up, 0.5, "deformation") == pytest.approx((0.7, 0.1))
    assert pressing_and_drag(skill("fresh"), up, 0.5, "larger") == pytest.approx((0.7, 0.1))
    # A stale estimate is not used: the wrist sensor's force stands in.
    assert pressing_and_drag(skill("stale"), up, 0.5, "deformation") == pytest.approx((0.4, 0.1))


def test_lanes_that_would_end_the_session_past_its_budget_are_dropped(tmp_path):
    """With a budget, a lane expected to end later than the reserve before it (its length at
    the stroke speed plus the largest overhead of the lanes timed so far) is dropped and the
    next one tried; without one, every lane is handed out."""
    import py_trees

    from skills import keys
    from skills.care_plans import CarePlan, NextLane

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context

    def lane(index: int, half_angle: float) -> Lane:
        angles = np.linspace(-half_angle, half_angle, 12)
        normals = np.column_stack([np.sin(angles), np.zeros(12), np.cos(angles)])
        return Lane(index, CENTRE + RADIUS * normals, normals)

    def plan_of(*lanes: Lane) -> CarePlan:
        plan = CarePlan("stroke", list(lanes), [], lanes[0].points_m, 0.02)
        py_trees.blackboard.Blackboard.set(keys.CARE_PLAN, plan)
        return plan

    success, failure = py_trees.common.Status.SUCCESS, py_trees.common.Status.FAILURE
    plan = plan_of(lane(1, 0.8), lane(2, 0.8), lane(3, 0.15))  # about 144, 144 and 27 mm
    budget = {"budget_s": 300.0, "reserve_s": 10.0, "speed_mps": 0.02, "lane_overhead_s": 20.0}
    next_lane = NextLane("next_lane", context, **budget)
    context.rig.clock.t_s = 250.0  # 250 + 7.2 + 20 s (no lane timed yet) <= 290 s: it fits
    assert next_lane.update() == success and plan.current.index == 1
    assert plan.handed == (250.0, plan.current.length_m)
    plan.current = None  # its stroke recorded it
    context.rig.clock.t_s = 272.0  # lane 1 took 22 s: 14.8 s beyond its length at speed
    assert next_lane.update() == success and plan.current.index == 3
    assert plan.dropped == [{"index": 2, "reason": "no time left in the budget"}]  # 294 s
    assert [round(s, 6) for _, s in plan.timed] == [22.0]
    plan.current = None
    assert next_lane.update() == failure and plan.lanes == []

    plan = plan_of(lane(1, 0.8))
    context.rig.clock.t_s = 1000.0
    assert NextLane("next_lane", context).update() == success and plan.dropped == []
    session.close()
