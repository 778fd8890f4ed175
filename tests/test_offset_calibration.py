"""The contact offset calibrated on a known form: the fit, the forced overrides, the command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moecare_tasks.calibration import RESULT_FILE, calibration_assignments
from moecare_tasks.cli import main
from moecare_tasks.config import load_config
from moecare_tasks.perception_setup import task_prior
from perception.offset_calibration import fit_contact_offset
from perception.priors import PlacedPrior
from tests.conftest import MOCK_CONFIG


def sphere_sdf(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points, axis=1) - 0.09


def patches(offsets_m, n_per_probe=(20, 40, 30, 25, 35), seed=0):
    """Contacts of probes on a 9 cm sphere, each `offset` outside it with 0.3 mm noise."""
    rng = np.random.default_rng(seed)
    points, index = [], []
    for k, (offset, n) in enumerate(zip(offsets_m, n_per_probe, strict=True)):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        spread = direction + 0.1 * rng.normal(size=(n, 3))
        spread /= np.linalg.norm(spread, axis=1, keepdims=True)
        points.append(spread * (0.09 + offset + 0.0003 * rng.normal(size=(n, 1))))
        index.append(np.full(n, k + 1))
    return np.concatenate(points), np.concatenate(index)


def test_the_offset_is_the_median_probe_and_one_bad_probe_does_not_move_it():
    points, index = patches([0.003, 0.0031, 0.0029, 0.003, 0.02])  # the last probe slipped
    fit = fit_contact_offset(points, index, sphere_sdf)
    assert fit.offset_m == pytest.approx(0.003, abs=2e-4)
    assert fit.spread_m < 5e-4
    assert len(fit.per_probe_m) == 5 and fit.n_contacts == len(points)
    assert fit.per_probe_m[-1] == pytest.approx(0.02, abs=5e-4)


def test_each_probe_counts_once_however_many_contacts_it_has():
    # Two probes at 1 mm with few contacts, three at 4 mm: the median probe is at 4 mm even
    # though most contacts are not.
    points, index = patches([0.001, 0.001, 0.004, 0.004, 0.004], (200, 200, 10, 10, 10))
    assert fit_contact_offset(points, index, sphere_sdf).offset_m == pytest.approx(0.004, abs=3e-4)


def test_no_contacts_or_mismatched_indices_are_refused():
    with pytest.raises(ValueError, match="no contact points"):
        fit_contact_offset(np.zeros((0, 3)), np.zeros(0), sphere_sdf)
    with pytest.raises(ValueError, match="3 points but 2"):
        fit_contact_offset(np.zeros((3, 3)), np.zeros(2), sphere_sdf)


def test_the_run_calibrates_with_the_offset_at_zero_on_the_canonical_form():
    user = ["perception.surface.contact_offset_m=0.004", "subject.hair_thickness_m=0.005"]
    forced = calibration_assignments(user, "sim")
    assert forced[-3:] == [
        "perception.surface.contact_offset_m=0.0",
        "perception.contact_offset=null",
        "subject.head.randomize=false",
    ]
    assert calibration_assignments(user, "real")[-1] == "perception.contact_offset=null"
    config = load_config(None, dict(a.split("=", 1) for a in forced))
    assert config.perception.surface.contact_offset_m == 0.0
    assert config.perception.contact_offset is None
    assert config.subject.head.randomize is False
    assert config.subject.hair_thickness_m == 0.005


def test_the_command_writes_the_offset_of_its_run(tmp_path, capsys):
    out = tmp_path / "calibration"
    code = main(["calibrate", "contact-offset", "--config", str(MOCK_CONFIG), "--probes", "2",
                 "--out", str(out), "--save", str(tmp_path / "hair.json")])  # fmt: skip
    assert code == 0
    calibration = json.loads((out / RESULT_FILE).read_text())
    assert calibration == json.loads((tmp_path / "hair.json").read_text())
    assert (
        calibration["made_for"]["hair_thickness_m"]
        == load_config(MOCK_CONFIG).subject.hair_thickness_m
    )
    result = {**calibration["fit"], "contact_offset_m": calibration["contact_offset_m"]}
    data = np.load(out / "probe_contacts.npz")
    known = PlacedPrior(task_prior("haircare"), load_config(MOCK_CONFIG).subject.pose.matrix())
    distance = known.sdf(data["points_m"])
    per_probe = [
        np.median(distance[data["probe_index"] == k]) for k in np.unique(data["probe_index"])
    ]
    assert result["n_probes"] == 2 and result["n_contacts"] == len(distance)
    assert result["contact_offset_m"] == pytest.approx(np.median(per_probe))
    assert f"perception.contact_offset={tmp_path / 'hair.json'}" in capsys.readouterr().out


def test_the_dressing_task_is_refused(tmp_path):
    code = main(["calibrate", "contact-offset", "dressing", "--config", str(MOCK_CONFIG),
                 "--set", "perception.task=dressing", "--out", str(tmp_path / "c")])  # fmt: skip
    assert code == 2
