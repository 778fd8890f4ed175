"""The run's trajectory.npz: one row per control step, the documented arrays and shapes."""

import numpy as np

from moecare_tasks.trajectory import FILE_NAME, current_phase, fingertip_ids
from tests.conftest import interrupt_at_line

ARRAYS = {
    "t_s": (),
    "phase": (),
    "T_base_tcp": (4, 4),
    "fingertips_base_m": (2, 3),
    "force_wrist_n": (3,),
    "force_deformation_n": (3,),
}


def load(folder):
    with np.load(folder / FILE_NAME, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def test_every_control_step_has_a_row_with_the_documented_arrays(mock_session):
    session = mock_session("haircare", "n_probes=3", "max_strokes=1")
    outcome = session.run()
    assert outcome.status == "success"
    arrays = load(outcome.folder)
    assert set(ARRAYS) <= set(arrays)
    n_rows = session.ticks + 1  # the start, then one row per control step
    for name, shape in ARRAYS.items():
        assert arrays[name].shape == (n_rows, *shape), name
    assert arrays["phase"].dtype.kind == "U"
    assert np.all(np.diff(arrays["t_s"]) > 0)
    # the mock rig knows no truth: no truth arrays
    assert "force_true_n" not in arrays and "fingertips_true_base_m" not in arrays


def test_the_phases_follow_the_probe_cycle(mock_session):
    outcome = mock_session("haircare", "n_probes=3", "max_strokes=1").run()
    arrays = load(outcome.folder)
    phase = arrays["phase"]
    changes = phase[np.flatnonzero(np.r_[True, phase[1:] != phase[:-1]])]
    order = [p for p in changes if p in ("travel", "approach", "press", "retract")]
    assert order[:4] == ["travel", "approach", "press", "retract"]
    assert order.count("press") == 3
    # then one comb stroke: travel to the lane, descend to contact, stroke, lift
    after = list(changes[np.flatnonzero(changes == "press")[-1] + 1 :])
    care = [p for p in after if p in ("travel", "approach", "stroke", "retract")]
    assert care[1:6] == ["travel", "approach", "stroke", "retract", "travel"], care
    assert (phase == "stroke").sum() > 100
    pressing = phase == "press"
    # the fingers were fitted while pressing; the mock's perception estimates no force: NaN
    assert np.isfinite(arrays["fingertips_base_m"][pressing]).all()
    assert np.isnan(arrays["force_deformation_n"]).all()
    # the fitted fingertips ride with the TCP: within a finger's length of it
    tcp = arrays["T_base_tcp"][pressing][:, None, :3, 3]
    assert np.linalg.norm(arrays["fingertips_base_m"][pressing] - tcp, axis=2).max() < 0.3


def test_an_interrupted_run_keeps_its_trajectory_and_the_safe_retract(mock_session):
    session = mock_session("haircare", "n_probes=10", progress=interrupt_at_line(2))
    outcome = session.run()
    assert outcome.status == "interrupted"
    arrays = load(outcome.folder)
    assert len(arrays["t_s"]) == session.ticks + 1
    assert arrays["phase"][-1] == "retract"


def test_current_phase_is_idle_when_nothing_moves():
    import py_trees

    assert current_phase(py_trees.behaviours.Running(name="busy")) == "idle"


def test_fingertips_are_each_fingers_highest_vertex():
    vertices = np.array([[-1, 0, 0.0], [-1, 0, 5.0], [1, 0, 7.0], [1, 0, 2.0]])
    assert fingertip_ids(vertices).tolist() == [1, 2]
