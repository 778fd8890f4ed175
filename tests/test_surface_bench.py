"""The surface bench: replaying recorded contacts into the three methods, the table, the goals,
resuming; and (slow) one real probing run whose replay reproduces the run's own model."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from moecare_tasks.benches import surface
from moecare_tasks.config import load_config
from moecare_tasks.run_folder import RunFolder
from moecare_tasks.sim.subjects import build_subject
from perception.probe_selection import fixed_grid
from perception.service import ProbeTarget

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _fake_run(folder, spec, n_probes: int, rng) -> None:
    """A run folder whose probes touched the true bald scalp exactly (spread evenly)."""
    app = load_config(spec.config_path, surface._config_overrides(spec))
    truth = build_subject(app.subject).ground_truth
    mesh = truth.surface_base()
    scalp = np.flatnonzero(truth.region_mask)
    centres = scalp[fixed_grid(mesh.vertices[scalp], n_probes)]
    recorder = RunFolder(folder, spec.tree, lambda: 0.0)
    for centre in centres:
        near = np.linalg.norm(mesh.vertices - mesh.vertices[centre], axis=1) < 0.012
        points = mesh.vertices[near] + rng.normal(0.0, 3e-4, (int(near.sum()), 3))
        recorder.begin_probe(ProbeTarget(mesh.vertices[centre], mesh.vertex_normals[centre], 0.0))
        recorder.end_probe(True, "", points)
    recorder.finish("success")


def test_replay_compares_the_methods_on_the_same_contacts(tmp_path):
    config = surface.SurfaceBenchConfig(subjects=("bald",), n_probes=12, curve_every=6)
    spec = surface.run_spec("bald", "active", config)
    _fake_run(tmp_path, spec, 12, np.random.default_rng(0))
    contacts = surface.ProbeContacts.load(tmp_path)
    assert len(contacts) == 12 and all(len(p) > 5 for p in contacts.points_m)

    rows = surface.evaluate_run(spec, tmp_path, config)
    table = {(r["method"], r["region"]): r for r in surface.table_rows(rows)}
    assert {m for m, _ in table} == set(surface.METHODS)
    prior, sphere = table[("gp_prior", "whole")], table[("sphere", "whole")]
    # Exact contacts on the scalp: the registered head prior beats a sphere by far.
    assert prior["avg_cd_mm"] < 3.0 and prior["avg_cd_mm"] < 0.5 * sphere["avg_cd_mm"]
    assert table[("gp_prior", "scalp")]["avg_cd_mm"] < 1.5
    assert prior["paper_avg_cd_mm"] == 3.64
    assert table[("gp_prior", "scalp")]["paper_avg_cd_mm"] is None
    curve = [r["n_probes"] for r in rows if r["method"] == "gp_prior" and r["region"] == "whole"]
    assert curve == [6, 12]
    assert (tmp_path / "error_gp_prior.png").stat().st_size > 1000
    assert "gp_prior" in surface.format_table(rows)


def _row(subject, region, strategy, n, avg, max_mm=10.0):
    return {
        "subject": subject,
        "method": "gp_prior",
        "strategy": strategy,
        "region": region,
        "n_probes": n,
        "avg_cd_mm": avg,
        "max_cd_mm": max_mm,
        "paper_avg_cd_mm": None,
        "paper_max_cd_mm": None,
    }


def test_goals_read_the_right_rows_and_can_fail():
    rows = [
        _row("bald", "whole", "active", 10, 3.5),
        _row("bald", "whole", "active", 30, 2.4),
        _row("bald", "scalp", "active", 30, 1.4),
        _row("bald", "whole", "fixed", 10, 1.0),  # fixed probing does not count
        _row("wig", "whole", "active", 10, 3.9),
        _row("wig", "whole", "active", 30, 2.6, max_mm=13.0),
        _row("wig", "scalp", "active", 30, 1.2),
    ]
    goals = surface.goals(rows)
    assert goals["bald whole avg <= 2.5 mm (30 probes)"]
    assert goals["bald <= 3.6 mm within 10 probes"]
    assert not goals["wig whole avg <= 2.5 mm (30 probes)"]
    assert not goals["wig whole max <= 12 mm (30 probes)"]
    assert not goals["wig <= 3.6 mm within 10 probes"]
    assert goals["wig scalp avg <= 1.5 mm (30 probes)"]
    assert surface.goals([r for r in rows if r["subject"] == "wig"]).keys() == {
        k for k in goals if k.startswith("wig")
    }
    assert surface.goals([]) == {}


def test_a_finished_run_is_kept_and_not_run_again(tmp_path):
    config = surface.SurfaceBenchConfig(subjects=("bald",), n_probes=2)
    spec = surface.run_spec("bald", "fixed", config)
    folder = tmp_path / spec.name
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"status": "success"}))
    (folder / "bench_run.json").write_text(json.dumps(surface.dataclasses.asdict(spec)))
    assert surface.probe_subject(spec, folder) == folder  # returns at once, nothing run
    assert sorted(p.name for p in folder.iterdir()) == ["bench_run.json", "metrics.json"]
    with pytest.raises(ValueError, match="strategies"):
        surface.SurfaceBenchConfig(strategies=("random",))


@pytest.mark.slow
def test_a_real_probing_run_replays_to_the_runs_own_model(tmp_path):
    config = surface.SurfaceBenchConfig(subjects=("bald",), strategies=("active",), n_probes=4)
    rows = surface.run_surface_bench(config, tmp_path)
    metrics = json.loads((tmp_path / "bald-active" / "metrics.json").read_text())
    ok = sum(bool(p["ok"]) for p in metrics["probes"])
    table = surface.table_rows(rows)
    mine = [r for r in table if (r["method"], r["region"]) == ("gp_prior", "whole")]
    assert ok >= 3 and mine[0]["n_probes"] == ok
    assert mine[0]["avg_cd_mm"] == pytest.approx(metrics["chamfer_mean_mm"], abs=0.05)
    assert (tmp_path / "rows.json").is_file() and (tmp_path / "error_vs_probes.png").is_file()


def test_runs_carry_the_variation_template_and_each_subjects_offset():
    base = surface.SurfaceBenchConfig(variation=4, factor="mount")
    wig = surface.run_spec("wig", "active", base)
    assert "sim.variation.seed=4" in wig.assignments
    assert "sim.variation.factor=mount" in wig.assignments
    assert f"perception.contact_offset={base.wig_offset}" in wig.assignments
    assert "perception.contact_offset=null" in surface.run_spec("bald", "active", base).assignments
    assert "perception.contact_offset=null" in surface.run_spec("arm", "fixed", base).assignments
    with pytest.raises(ValueError, match="calibration first"):
        surface.run_spec("wig", "active", dataclasses.replace(base, calibrated=True))
    calibrated = dataclasses.replace(base, calibrated=True, template="t.json")
    assert (
        "perception.template=t.json" in surface.run_spec("bald", "active", calibrated).assignments
    )
