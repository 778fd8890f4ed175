"""Configs that extend a base (`extends: sim.yaml`): deep merging, and errors that name the
file and line they are in."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from moecare_tasks.config import DEFAULT_CONFIG, REPO_ROOT, load_config
from moecare_tasks.errors import InputError


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text).lstrip())
    return path


def error_of(path: Path, overrides: dict[str, str] | None = None) -> InputError:
    with pytest.raises(InputError) as info:
        load_config(path, overrides)
    return info.value


def test_the_dressing_config_is_the_default_with_its_differences():
    dressing = load_config(REPO_ROOT / "configs" / "sim_dressing.yaml")
    written_out = load_config(
        DEFAULT_CONFIG,
        {
            "rig.home_position_m": "[0.45, 0.0, 0.38]",
            "subject.kind": "arm",
            "subject.cover": "gown",
            "subject.pose.rpy_rad": "[0.0, 0.0, 1.5707963]",
            "perception.task": "dressing",
            "perception.contact": "tip",
            "perception.contact_offset": "null",
            "perception.surface.selection.strategy": "arm_axis",
            "perception.surface.registration.rotation_sigma_rad": "0.15",
        },
    )
    assert dressing == written_out


def test_mappings_merge_key_by_key_and_other_values_replace(tmp_path):
    write(
        tmp_path,
        "base.yaml",
        """
        rig:
          backend: mock
          limits: {speed_mps: 0.05, accel_mps2: 0.4}
          home_position_m: [0.5, 0.0, 0.45]
        run: {max_duration_s: 100}
        """,
    )
    child = write(
        tmp_path,
        "sub/child.yaml",
        """
        extends: ../base.yaml
        rig:
          limits: {speed_mps: 0.02}
          home_position_m: [0.4, 0.1, 0.4]
        """,
    )
    config = load_config(child, {"run.max_duration_s": "50"})
    assert config.rig.backend == "mock"
    assert config.rig.limits.speed_mps == 0.02 and config.rig.limits.accel_mps2 == 0.4
    assert config.rig.home_position_m == (0.4, 0.1, 0.4)
    assert config.run.max_duration_s == 50.0


def test_a_base_may_extend_another(tmp_path):
    write(tmp_path, "a.yaml", "rig: {backend: mock, tick_hz: 20}\n")
    write(tmp_path, "b.yaml", "extends: a.yaml\nrig: {tick_hz: 30}\nrun: {max_duration_s: 9}\n")
    c = write(tmp_path, "c.yaml", "extends: b.yaml\nrun: {max_duration_s: 7}\n")
    config = load_config(c)
    assert (config.rig.backend, config.rig.tick_hz, config.run.max_duration_s) == ("mock", 30, 7)


def test_a_missing_base_is_named_at_the_extends_line(tmp_path):
    child = write(tmp_path, "child.yaml", "run: {max_duration_s: 9}\nextends: nowhere.yaml\n")
    error = error_of(child)
    assert (error.mark.file, error.mark.line) == (str(child), 2)
    assert "base config not found" in error.message and "nowhere.yaml" in error.message


def test_a_cycle_is_named_at_the_extends_line_that_closes_it(tmp_path):
    a = write(tmp_path, "a.yaml", "extends: b.yaml\n")
    b = write(tmp_path, "b.yaml", "rig: {backend: mock}\nextends: a.yaml\n")
    error = error_of(a)
    assert (error.mark.file, error.mark.line) == (str(b), 2)
    assert "cycle" in error.message and "a.yaml -> b.yaml -> a.yaml" in error.message
    itself = write(tmp_path, "self.yaml", "extends: self.yaml\n")
    assert "cycle" in error_of(itself).message


@pytest.mark.parametrize("where", ["base", "child"])
def test_a_bad_key_names_the_file_and_line_it_is_written_in(tmp_path, where):
    bad_base = where == "base"
    base = write(
        tmp_path,
        "base.yaml",
        "rig:\n  backend: mock\n" + ("  tick_hs: 50\n" if bad_base else ""),
    )
    child = write(
        tmp_path,
        "child.yaml",
        "extends: base.yaml\nrun:\n  out_root: runs\n"
        + ("  max_duration: 9\n" if not bad_base else ""),
    )
    error = error_of(child)
    expected = (str(base), 3) if bad_base else (str(child), 4)
    assert (error.mark.file, error.mark.line) == expected
    assert "unknown key" in error.message


def test_a_bad_value_in_the_base_names_the_base(tmp_path):
    base = write(tmp_path, "base.yaml", "rig:\n  limits:\n    speed_mps: fast\n")
    child = write(tmp_path, "child.yaml", "extends: base.yaml\nrig: {backend: mock}\n")
    error = error_of(child)
    assert (error.mark.file, error.mark.line) == (str(base), 3)


def test_extends_must_be_a_path(tmp_path):
    child = write(tmp_path, "child.yaml", "extends: [a.yaml]\n")
    error = error_of(child)
    assert error.mark.line == 1 and "'extends' must be the path of a config file" in error.message
