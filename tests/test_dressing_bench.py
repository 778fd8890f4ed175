"""The dressing bench on one arm (slow: three surface models and three pulls)."""

from __future__ import annotations

import pytest

from moecare_tasks.benches.dressing import (
    METHODS,
    DressingBenchConfig,
    format_table,
    goals,
    run_dressing_bench,
)


@pytest.mark.slow
def test_the_dressing_bench_gives_a_row_per_method_and_checks_the_mapped_path():
    rows = run_dressing_bench(DressingBenchConfig(seeds=(101,), mesh_arms=(), n_probes=4))
    assert [row["method"] for row in rows] == list(METHODS)
    for row in rows:
        assert 0.0 <= row["dressed_fraction"] <= 1.0
        assert row["max_tension_n"] >= 0.0 and row["catches"] >= 0 and row["misses"] >= 0
    # The probes bend the prior's elbow away from the nominal; the prior alone keeps it.
    by_method = {row["method"]: row for row in rows}
    assert by_method["prior"]["elbow_estimate_rad"] == pytest.approx(0.5)
    assert by_method["mapped"]["elbow_estimate_rad"] != pytest.approx(0.5)
    assert set(goals(rows)) and "mapped" in format_table(rows)


@pytest.mark.slow
def test_the_mapped_path_dresses_a_sculpted_arm_mesh():
    rows = run_dressing_bench(DressingBenchConfig(seeds=(), mesh_arms=((201, 0.87),)))
    mapped = next(row for row in rows if row["method"] == "mapped")
    assert mapped["arm"] == "mesh-201"
    assert mapped["elbow_estimate_rad"] == pytest.approx(mapped["elbow_true_rad"], abs=0.15)
    assert mapped["dressed_fraction"] >= 0.95 and mapped["catches"] == 0
