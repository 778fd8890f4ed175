"""A small run of the shape bench (simulated press, rendered markers, both estimators)."""

from __future__ import annotations

import pytest

from moecare_tasks.benches.shape import ShapeBenchConfig, format_table, goals, run_row
from moecare_tasks.sim.settings import CameraConfig


def test_a_short_back_press_is_estimated_better_than_the_free_shape() -> None:
    config = ShapeBenchConfig(frames=2, press_depth_m=0.01, eval_samples=3000)
    row = run_row("back", 4, False, config, CameraConfig().resized(424, 240))
    for key in ("avg_cd_mm", "max_cd_mm", "ms_per_frame", "ms_per_frame_open3d"):
        assert row[key] > 0
    assert row["frames_in_contact"] == 2
    assert row["max_deflection_mm"] > 3.0
    assert row["avg_cd_mm"] < 0.5 * row["avg_cd_mm_free_shape"]
    assert row["paper_avg_cd_mm"] == pytest.approx(1.19)
    assert "back" in format_table([row])
    assert goals([row])["avg_cd_4_markers_le_1mm"]
    assert row["avg_cd_mm"] <= 1.05 * row["avg_cd_mm_open3d"]  # about equal on two big steps
