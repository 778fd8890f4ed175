"""The report sheet: written for mock and simulated runs; its simulated-rig panels (error
against the truth) drawn from synthetic data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from matplotlib.image import imread

from moecare_tasks.mock_perception import MockPerception
from moecare_tasks.report import (
    ReportData,
    draw_report,
    error_to_truth_m,
    load_report_data,
    surface_std_m,
)
from moecare_tasks.runner import Session
from moecare_tasks.sim.subject_types import GroundTruth


def synthetic(error: bool) -> ReportData:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.09)
    vertices = np.asarray(sphere.vertices) + np.array([0.5, 0.0, 0.2])
    t_s = np.linspace(0.0, 30.0, 300)
    return ReportData(
        vertices_m=vertices,
        faces=np.asarray(sphere.faces),
        contacts_m=vertices[:5],
        targets_m=vertices[5:8],
        target_ok=np.array([True, True, False]),
        force_t_s=t_s,
        force_n=np.abs(np.sin(t_s)),
        metrics={"tree": "haircare", "status": "success", "n_probes": 3, "chamfer_mean_mm": 1.2},
        force_limit_n=3.0,
        std_m=np.linspace(0.0, 0.01, len(vertices)),
        error_m=np.linspace(0.0, 0.005, len(vertices)) if error else None,
    )


def test_the_sheet_of_a_simulated_run_adds_the_error_panels(tmp_path):
    draw_report(synthetic(error=True), tmp_path / "sim.png")
    draw_report(synthetic(error=False), tmp_path / "any.png")
    sim, other = imread(tmp_path / "sim.png"), imread(tmp_path / "any.png")
    assert sim.shape[1] == other.shape[1]
    assert sim.shape[0] > other.shape[0] * 1.3  # one more row of surface views


def test_error_and_uncertainty_of_the_surface():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    truth = GroundTruth("arm", np.eye(4), sphere, np.ones(len(sphere.vertices), bool), {})
    points = trimesh.creation.icosphere(subdivisions=2, radius=0.102).vertices
    np.testing.assert_allclose(error_to_truth_m(truth, points), 0.002, atol=3e-4)
    perception = MockPerception([0.0, 0.0, 0.0], 0.1, 0.08, distance_std_m=0.004)
    np.testing.assert_allclose(surface_std_m(perception, points), 0.004)


def test_a_mock_run_writes_its_report_sheet(mock_session):
    session = mock_session("haircare", "n_probes=2", "max_strokes=1", "min_contacts=2")
    session.run()
    folder = session.folder.path
    picture = imread(folder / "report.png")
    assert picture.shape[0] > 300 and picture.shape[1] > 600
    data = load_report_data(folder)
    assert len(data.targets_m) == 2 and data.target_ok.all()
    assert data.force_limit_n == 3.0
    assert len(data.force_t_s) > 100 and data.force_n.max() > 0.5
    assert data.vertices_m is not None and len(data.faces)


@pytest.mark.slow
def test_a_simulated_run_writes_its_report_sheet(tmp_path):
    session = Session("haircare", None, ["n_probes=1", "run.progress=false"], tmp_path / "run")
    outcome = session.run()
    assert outcome.status == "success"
    metrics = json.loads((outcome.folder / "metrics.json").read_text())
    assert "chamfer_mean_mm" in metrics
    picture = imread(outcome.folder / "report.png")
    assert picture.shape[0] > 800  # the error row and the uncertainty row
