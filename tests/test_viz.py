"""Rerun recordings: a mock run's .rrd read back with rerun's own reader; `moecare view` of its
run folder; the flags without the extra."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from moecare_tasks import viz
from moecare_tasks.cli import main

FOLDER_ENTITIES = {
    "/world",
    "/world/tcp",
    "/world/tcp_path",
    "/world/fingertips",
    "/world/probes/targets",
    "/world/contacts/conditioned",
    "/world/surface/reconstruction",
    "/force/wrist",
    "/force/limit",
    "/tree/status",
    "/tree/events",
}
"""What a mock run's folder holds enough data for."""
LIVE_ONLY = {
    "/world/tcp/moe",
    "/world/tcp/moe/fingers",
    "/world/tcp/camera",
    "/world/tcp/camera/color",
    "/world/tcp/camera/depth",
    "/world/tcp/camera/markers",
    "/world/markers",
    "/world/contacts/estimate",
    "/world/surface/estimate",
}
N_PROBES = 2


def documented_entities() -> set[str]:
    """The entity paths listed in the viz package's docstring."""
    return {"/" + m for m in re.findall(r"^    ((?:world|force|tree)\S*)", viz.__doc__, re.M)}


def schema(path: Path):
    import rerun as rr

    return rr.chunk.RrdReader(path).store().schema()


def archetypes(recorded, entity: str) -> set[str]:
    return {c.archetype for c in recorded.columns_for(entity_path=entity)}


def entities(path: Path) -> set[str]:
    return {e for e in schema(path).entity_paths() if not e.startswith("/__")}


def rows(path: Path) -> dict[str, int]:
    """Rows logged on the timeline per entity (static ones left out)."""
    import rerun as rr

    counts: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(path).store().stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


@pytest.fixture(scope="module")
def mock_run(tmp_path_factory):
    """A mock haircare run recorded with --rerun: (run folder, recording)."""
    pytest.importorskip("rerun")
    root = tmp_path_factory.mktemp("viz")
    folder, recording = root / "run", root / "run.rrd"
    argv = ["run", "haircare", "--rig", "mock", "--set", f"n_probes={N_PROBES}"]
    argv += ["--set", f"min_contacts={N_PROBES}"]
    assert main([*argv, "--out", str(folder), "--rerun", str(recording)]) == 0
    return folder, recording


def test_a_mock_runs_recording_loads_with_rerun_and_holds_the_documented_entities(mock_run):
    _, recording = mock_run
    found = entities(recording)
    assert found == FOLDER_ENTITIES | LIVE_ONLY
    assert found <= documented_entities()
    recorded = schema(recording)
    assert [c.name for c in recorded.index_columns()] == ["rig_time"]
    assert archetypes(recorded, "/world/surface/estimate") == {"rerun.archetypes.Mesh3D"}
    assert archetypes(recorded, "/tree/status") == {"rerun.archetypes.TextLog"}
    assert "rerun.archetypes.Pinhole" in archetypes(recorded, "/world/tcp/camera")
    assert recorded.column_for("/world/surface/estimate", "Mesh3D:vertex_colors") is not None
    counts = rows(recording)
    assert counts["/world/probes/targets"] == N_PROBES
    assert counts["/world/contacts/conditioned"] == N_PROBES
    assert counts["/world/surface/estimate"] == N_PROBES  # after each surface update
    assert counts["/force/wrist"] > 100
    verify = Path(sys.executable).with_name("rerun")
    if verify.is_file():
        result = subprocess.run(
            [str(verify), "rrd", "verify", str(recording)], capture_output=True, text=True
        )
        assert result.returncode == 0, result.stderr


def test_view_of_the_run_folder_gives_the_same_entities(mock_run, tmp_path):
    folder, recording = mock_run
    out = tmp_path / "view.rrd"
    assert main(["view", str(folder), "--out", str(out)]) == 0
    assert entities(out) == FOLDER_ENTITIES
    assert entities(out) <= entities(recording)
    counts = rows(out)
    assert counts["/world/probes/targets"] == N_PROBES
    assert counts["/world/contacts/conditioned"] == N_PROBES


def test_view_reads_a_trajectory_file_when_there_is_one(mock_run, tmp_path):
    folder, _ = mock_run
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    n = 50
    t_s = np.linspace(0.0, 5.0, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0.4, 0.5, n)
    tips = np.zeros((n, 2, 3))
    np.savez(
        copy / "trajectory.npz",
        t_s=t_s,
        phase=np.repeat(["approach", "press"], n // 2),
        T_base_tcp=T,
        fingertips_base_m=tips,
        force_wrist_n=np.ones((n, 3)),
        force_deformation_n=np.ones((n, 3)),
        fingertips_true_base_m=tips,
        force_true_n=np.ones((n, 3)),
    )
    out = tmp_path / "view.rrd"
    assert main(["view", str(copy), "--out", str(out)]) == 0
    extra = {"/world/fingertips", "/world/truth/fingertips", "/force/deformation", "/force/true"}
    assert entities(out) == FOLDER_ENTITIES | extra
    assert extra <= documented_entities()
    assert "Transform3D:mat3x3" in " ".join(schema(out).column_names())
    counts = rows(out)
    assert counts["/force/true"] == n
    without = tmp_path / "without"
    shutil.copytree(folder, without)
    (without / "trajectory.npz").unlink()
    plain = tmp_path / "plain.rrd"
    assert main(["view", str(without), "--out", str(plain)]) == 0
    assert counts["/tree/events"] == rows(plain)["/tree/events"] + 2  # the two phases


def test_view_of_a_folder_that_is_not_a_run_exits_2(tmp_path, capsys):
    pytest.importorskip("rerun")
    assert main(["view", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err


def test_the_flags_without_the_extra_say_what_to_install(monkeypatch, tmp_path, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "rerun" else real(name, *a)
    )
    assert main(["view", str(tmp_path)]) == 2
    assert "pip install -e .[viz]" in capsys.readouterr().err
    argv = ["run", "haircare", "--rig", "mock", "--out", str(tmp_path / "run")]
    assert main([*argv, "--rerun", str(tmp_path / "x.rrd")]) == 2
    assert "pip install -e .[viz]" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_perception_in_the_background_is_recorded_too(tmp_path):
    """With perception on a worker thread (the real rig's setting) the wrapper only queues;
    the runner's thread logs the markers, contacts and surface estimates."""
    pytest.importorskip("rerun")
    recording = tmp_path / "run.rrd"
    argv = ["run", "haircare", "--rig", "mock", "--set", f"n_probes={N_PROBES}"]
    argv += ["--set", f"min_contacts={N_PROBES}"]
    argv += ["--set", "run.background=thread", "--out", str(tmp_path / "run")]
    assert main([*argv, "--rerun", str(recording)]) == 0
    counts = rows(recording)
    assert counts["/world/contacts/conditioned"] == N_PROBES
    assert counts["/world/surface/estimate"] == N_PROBES
    assert counts["/world/markers"] > 0


@pytest.mark.slow
def test_a_simulated_runs_recording_holds_the_ground_truth(tmp_path):
    pytest.importorskip("rerun")
    recording = tmp_path / "run.rrd"
    argv = ["run", "haircare", "--set", "n_probes=1", "--out", str(tmp_path / "run")]
    assert main([*argv, "--rerun", str(recording)]) == 0
    found = entities(recording)
    truth = {"/world/truth/surface", "/world/truth/contacts", "/force/true"}
    assert truth <= found
    assert found - truth == FOLDER_ENTITIES | LIVE_ONLY | {"/force/deformation"}
    counts = rows(recording)
    assert counts["/world/truth/contacts"] > 0 and counts["/world/tcp/camera/color"] > 0
