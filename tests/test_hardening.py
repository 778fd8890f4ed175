"""Safety and input hardening: each defect a new user met, refused or handled at its root."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import trimesh

from moecare_tasks import runner
from moecare_tasks.cli import main
from moecare_tasks.config import load_config
from moecare_tasks.errors import InputError
from moecare_tasks.tree_language import load_tree
from perception.dgcnn import load_checkpoint
from tests.conftest import MOCK_CONFIG, REPO

UNGUARDED = """\
tree: unguarded
root:
  sequence:
    children:
      - skill: select_probe
      - skill: probe
      - repeat:
          times: 1
          child:
            skill: press
      - skill: retract
"""

GUARDED_IN_A_DECORATOR = """\
tree: guarded
root:
  parallel:
    policy: one
    children:
      - skill: check_force
      - retry:
          times: 2
          child:
            skill: press
"""

GUARD_ON_THE_WRONG_BRANCH = """\
tree: wrong_branch
root:
  sequence:
    children:
      - parallel:
          policy: one
          children:
            - skill: check_force
            - skill: probe
      - skill: press
"""

GUARD_TRIPS = """\
tree: guard_trips
root:
  ensure:
    child:
      sequence:
        children:
          - skill: select_probe
          - parallel:
              policy: one
              children:
                - skill: check_force
                  with: {force_limit_n: 3.0}
                - skill: probe
    cleanup:
      skill: retract
"""
SPIKE = ["rig.mock.force_spike_n=5", "rig.mock.force_spike_start_s=0"]
SPIKE += ["rig.mock.force_spike_end_s=1e9"]


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture
def nothing_built(monkeypatch):
    """Fail the test if a rig is built."""

    def refuse(config):
        raise AssertionError("a rig was built")

    monkeypatch.setattr(runner, "make_rig", refuse)


# 1. A skill that moves the fingers into a person runs beside a force guard, or is refused.


def test_an_unguarded_press_is_refused_at_load_time_with_its_line(tmp_path):
    with pytest.raises(InputError) as info:
        load_tree(write(tmp_path, "t.yaml", UNGUARDED))
    error = info.value
    assert "no force guard beside it" in error.message
    assert error.mark.line == 10 and "check_force" in error.hint
    with pytest.raises(InputError, match="no force guard"):
        load_tree(write(tmp_path, "w.yaml", GUARD_ON_THE_WRONG_BRANCH))
    assert load_tree(write(tmp_path, "g.yaml", GUARDED_IN_A_DECORATOR)).name == "guarded"


def test_max_force_comes_from_the_rig_whatever_the_tree_reports(mock_session):
    session = mock_session("haircare", "n_probes=3", "max_strokes=1")
    recorder_event = session.folder.event
    session.folder.event = lambda kind, **fields: (
        None if kind == "force" else recorder_event(kind, **fields)
    )
    outcome = session.run()
    assert outcome.status == "success"
    assert 1.4 <= outcome.metrics["max_force_n"] <= 3.0
    assert all(p["max_force_n"] >= 1.4 for p in outcome.metrics["probes"])


# 2. Every rig limit has a hard maximum.


def test_rig_limits_above_their_hard_maximum_are_refused(tmp_path, capsys, nothing_built):
    with pytest.raises(InputError) as info:
        load_config(MOCK_CONFIG, {"rig.limits.force_ceiling_n": "100"})
    assert "hard maximum of 10.0 N" in info.value.message
    assert str(info.value.mark) == "--set rig.limits.force_ceiling_n=100"
    for key, value in (
        ("speed_mps", "0.5"),
        ("accel_mps2", "3"),
        ("sensor_max_age_s", "2"),
        ("workspace_max_m", "[0.5, 0.5, 2.5]"),
    ):
        with pytest.raises(InputError, match="hard maximum"):
            load_config(MOCK_CONFIG, {f"rig.limits.{key}": value})
    assert load_config(MOCK_CONFIG, {"rig.limits.force_ceiling_n": "10"}).rig.limits
    code = main(["run", "haircare", "--rig", "mock", "--set", "rig.limits.force_ceiling_n=100"])
    assert code == 2 and "hard maximum" in capsys.readouterr().err


# 3. Numbers as YAML 1.2 reads them.


def test_numbers_in_exponent_form_are_numbers_in_trees_configs_and_overrides(tmp_path):
    from moecare_tasks.yaml_source import load_text

    assert [load_text(t) for t in ("1e-7", "1.0e12", "5E3", "-2e-3", ".5", "010", "0x1F")] == [
        1e-7,
        1.0e12,
        5000.0,
        -0.002,
        0.5,
        10,
        31,
    ]
    assert load_text("1e") == "1e" and load_text("true") is True
    spec = load_tree(REPO / "trees" / "haircare.yaml", {"variance_target": "1e-7"})
    assert spec.parameters["variance_target"] == 1e-7
    config = load_config(MOCK_CONFIG, {"rig.limits.sensor_max_age_s": "5e-1"})
    assert config.rig.limits.sensor_max_age_s == 0.5
    text = (REPO / "configs" / "mock.yaml").read_text().replace("8.0  # N", "8E0  # N")
    assert load_config(write(tmp_path, "c.yaml", text)).rig.limits.force_ceiling_n == 8.0


def test_a_tree_file_reads_exponent_numbers(tmp_path):
    text = (REPO / "trees" / "haircare.yaml").read_text().replace("1.0e-6", "1e-7")
    for name in ("mapping", "stroke_cycle"):
        text = text.replace(f"subtrees/{name}.yaml", str(REPO / f"trees/subtrees/{name}.yaml"))
    assert load_tree(write(tmp_path, "h.yaml", text)).parameters["variance_target"] == 1e-7


# 4 and 9. A run that touched nothing fails, and the console says why.


def test_a_run_without_enough_contacts_fails_and_says_why(tmp_path, capsys):
    out = tmp_path / "run"
    spike = [*SPIKE, "n_probes=2"]
    args = ["run", "haircare", "--rig", "mock", "--out", str(out)]
    assert main(args + [a for s in spike for a in ("--set", s)]) == 1
    stdout = capsys.readouterr().out
    assert "haircare: failure" in stdout
    assert "cause: reconstruct_map: too few contacts" in stdout  # the node that failed
    assert "0 probe(s) with contact, 3 needed" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "failure" and "3 needed" in metrics["message"]
    assert not (out / "surface.ply").exists()


def test_a_failed_run_prints_its_cause(tmp_path, capsys):
    tree = write(tmp_path, "t.yaml", GUARD_TRIPS)
    args = ["run", str(tree), "--rig", "mock", "--out", str(tmp_path / "run")]
    assert main(args + [a for s in SPIKE for a in ("--set", s)]) == 1
    assert "cause: probe: not started: force 5.00 N (wrist sensor) above the limit" in (
        capsys.readouterr().out
    )


# 5. Ctrl-C during the clean-up of a first Ctrl-C.

SECOND_CTRL_C = """
import os, signal, sys
from moecare_tasks import run_folder
from moecare_tasks.runner import Session

presses = []
fsync = os.fsync

def fsync_with_a_second_ctrl_c(fd):
    if presses and len(presses) < 2:  # the second Ctrl-C, inside the clean-up's fsync
        presses.append(2)
        os.kill(os.getpid(), signal.SIGINT)
    fsync(fd)

def progress(line):
    if "probe 2" in line and not presses:
        presses.append(1)
        os.kill(os.getpid(), signal.SIGINT)

run_folder.os.fsync = fsync_with_a_second_ctrl_c
session = Session("haircare", sys.argv[1], ["n_probes=20"], sys.argv[2], progress)
outcome = session.run()
print("outcome", outcome.status, len(presses))
sys.exit(outcome.exit_code)
"""


def test_a_second_ctrl_c_during_clean_up_still_ends_the_metrics(tmp_path):
    out = tmp_path / "run"
    process = subprocess.run(
        [sys.executable, "-c", SECOND_CTRL_C, str(MOCK_CONFIG), str(out)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
        # A background job of a non-interactive shell starts with SIGINT ignored.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert process.returncode == 1, process.stderr[-2000:]
    assert "outcome interrupted 2" in process.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    events = [json.loads(line)["event"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert events[-1] == "run_end" and "safe_retract" in events


# 6. The run folder.


def test_an_out_that_is_a_file_is_refused_before_anything_is_built(tmp_path, capsys, nothing_built):
    afile = write(tmp_path, "afile", "x")
    assert main(["run", "haircare", "--rig", "mock", "--out", str(afile)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["run", "haircare", "--rig", "mock", "--out", str(afile / "sub")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_a_run_folder_is_not_reused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "haircare", "--rig", "mock", "--set", "n_probes=3", "--out", str(out)]
    args += ["--set", "max_strokes=1"]
    assert main(args) == 0
    (out / "surface.ply").write_text("the earlier run's")
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (out / "surface.ply").read_text() == "the earlier run's"
    spike = ["--set", "rig.mock.force_spike_n=5", "--set", "rig.mock.force_spike_start_s=0"]
    spike += ["--set", "rig.mock.force_spike_end_s=1e9"]
    assert main([*args, *spike, "--overwrite"]) == 1
    assert not (out / "surface.ply").exists(), "the earlier run's surface was left behind"
    log = (out / "log.jsonl").read_text()
    assert log.count('"run_end"') == 1


# 7. Subject meshes and `run --check`.


def test_a_subject_mesh_that_would_be_ignored_or_is_missing_is_an_error(
    tmp_path, capsys, nothing_built
):
    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(mesh)
    assert main(["run", "haircare", "--rig", "mock", "--set", f"subject.mesh={mesh}"]) == 2
    err = capsys.readouterr().err
    assert f"--set subject.mesh={mesh}" in err and "set subject.kind=mesh" in err
    missing = ["--set", "subject.kind=mesh", "--set", f"subject.mesh={tmp_path / 'no.stl'}"]
    assert main(["run", "haircare", "--rig", "mock", *missing]) == 2
    assert "subject.mesh: subject mesh file not found" in capsys.readouterr().err


def test_run_check_validates_everything_and_builds_nothing(tmp_path, capsys, nothing_built):
    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(mesh)
    good = ["--set", "subject.kind=mesh", "--set", f"subject.mesh={mesh}"]
    assert main(["run", "haircare", "--check", *good]) == 0
    assert "valid on the sim rig" in capsys.readouterr().out
    assert main(["run", "haircare", "--rig", "mock", "--check"]) == 0
    assert main(["run", str(write(tmp_path, "u.yaml", UNGUARDED)), "--check"]) == 2
    assert "no force guard" in capsys.readouterr().err
    assert main(["run", "haircare", "--check", "--set", "force_limit_n=9"]) == 2
    assert "exceeds the rig's force_ceiling_n" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    key = f"perception.contact_model.checkpoint={bad}"
    assert main(["run", "haircare", "--check", "--set", key]) == 2
    assert "perception.contact_model.checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


# 8. The run folder holds the config it ran with.


def test_the_run_folder_holds_the_resolved_config(mock_session):
    session = mock_session(
        "haircare", "n_probes=3", "max_strokes=1", "rig.tick_hz=40", "run.max_duration_s=5e3"
    )
    outcome = session.run()
    again = load_config(outcome.folder / "config.yaml")
    assert again == session.config
    assert again.rig.tick_hz == 40.0 and again.run.max_duration_s == 5000.0


# 10. Checkpoints load weights only.


class _RunsCode:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "code_ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": "moecare-contact-dgcnn-1", "metrics": _RunsCode(marker)}, path)
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    assert str(path) in str(info.value) and "run code" in str(info.value)
    assert not marker.exists(), "loading the checkpoint ran the code it pickled"


def test_the_shipped_checkpoint_loads_weights_only():
    from perception.contact_model import DEFAULT_CHECKPOINT

    model, info = load_checkpoint(DEFAULT_CHECKPOINT)
    assert info["format"] == "moecare-contact-dgcnn-1" and model.n_vertices > 0


def test_the_hard_maxima_are_documented():
    from moecare_tasks.rigs.interfaces import HARD_MAXIMA

    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Safety") :]
    for name, (maximum, unit, _) in HARD_MAXIMA.items():
        assert f"`{name}`" in section and f"{maximum:g} {unit}" in section, name
    assert "ISO/TS 15066" in section
