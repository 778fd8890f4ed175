"""Config loading: typed values, overrides, and malformed configs that name file and line."""

from __future__ import annotations

import textwrap

import pytest

from moecare_tasks import runner
from moecare_tasks.config import load_config
from moecare_tasks.errors import InputError
from tests.conftest import MOCK_CONFIG


def test_shipped_configs_load():
    config = load_config(MOCK_CONFIG)
    assert config.rig.backend == "mock"
    assert config.rig.limits.force_ceiling_n == 8.0
    assert config.rig.home_T_base_tcp.shape == (4, 4)


def test_overrides_are_typed_and_validated():
    config = load_config(MOCK_CONFIG, {"rig.limits.speed_mps": "0.05", "run.progress": "false"})
    assert config.rig.limits.speed_mps == 0.05 and config.run.progress is False
    with pytest.raises(InputError) as info:
        load_config(MOCK_CONFIG, {"rig.tick_hzz": "10"})
    assert "--set rig.tick_hzz=10" in info.value.format()
    assert "did you mean 'tick_hz'" in info.value.format()


MALFORMED = [
    (
        "unknown key with a suggestion",
        """
        rig:
          backend: mock
          tick_hs: 50
        """,
        3,
        "unknown key 'tick_hs' in 'rig'",
        "did you mean 'tick_hz'",
    ),
    (
        "wrong type",
        """
        rig:
          backend: mock
          limits:
            speed_mps: fast
        """,
        4,
        "'rig.limits.speed_mps' must be a number, got str 'fast'",
        None,
    ),
    (
        "choice not among the valid ones",
        """
        rig:
          backend: ur5
        """,
        2,
        "'rig.backend' must be one of sim, mock, real",
        "valid: mock, real, sim",
    ),
    (
        "wrong length of a vector",
        """
        rig:
          backend: mock
          home_position_m: [0.5, 0.0]
        """,
        3,
        "'rig.home_position_m' must have 3 numbers, got 2",
        None,
    ),
    (
        "inconsistent workspace",
        """
        rig:
          backend: mock
          limits:
            workspace_min_m: [0.0, 0.0, 0.5]
            workspace_max_m: [0.8, 0.8, 0.2]
        """,
        4,
        "workspace_min_m must be below workspace_max_m",
        None,
    ),
    (
        "out of range",
        """
        rig:
          backend: mock
          tick_hz: 5000
        """,
        3,
        "tick_hz must be within [1, 1000] Hz",
        None,
    ),
    (
        "a solve tolerance that is no force",
        """
        sim:
          solve_tolerance_n: 0
        """,
        2,
        "solve_tolerance_n must be > 0 N",
        None,
    ),
    (
        "a stall tolerance that is no force",
        """
        sim:
          stall_tolerance_n: -1e-3
        """,
        2,
        "stall_tolerance_n must be > 0 N",
        None,
    ),
    (
        "a pipeline latency of no control step",
        """
        run:
          background: pipelined
          pipeline_latency_steps: 0
        """,
        3,
        "pipeline_latency_steps must be within [1, 50], not 0",
        None,
    ),
    (
        "a section that is not a mapping",
        """
        rig: mock
        """,
        1,
        "'rig' must be a mapping, got str 'mock'",
        None,
    ),
    (
        "duplicate key",
        """
        run:
          progress: true
          progress: false
        """,
        3,
        "duplicate key 'progress'",
        "first given at line 2",
    ),
    (
        "invalid YAML",
        """
        rig:
          backend: [mock
        """,
        3,
        "invalid YAML",
        None,
    ),
]


@pytest.mark.parametrize(
    ("case", "text", "line", "message", "hint"), MALFORMED, ids=[m[0] for m in MALFORMED]
)
def test_malformed_config_names_file_line_and_nothing_moves(
    tmp_path, monkeypatch, case, text, line, message, hint
):
    path = tmp_path / "bad.yaml"
    path.write_text(textwrap.dedent(text).lstrip())

    def no_rig(config):
        raise AssertionError("a rig was built from an invalid config")

    monkeypatch.setattr(runner, "make_rig", no_rig)
    with pytest.raises(InputError) as info:
        runner.run_task("haircare", path, [], tmp_path / "run")
    error = info.value
    assert error.mark is not None and error.mark.file == str(path)
    assert error.mark.line == line, error.format()
    assert message in error.message, error.format()
    if hint:
        assert hint in (error.hint or ""), error.format()
    assert not (tmp_path / "run").exists()
