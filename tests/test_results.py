"""docs/RESULTS.md: generated from the results JSON, and checked against it."""

import json

import pytest

from moecare_tasks import results
from moecare_tasks.benches.goals import GOALS, Goal
from moecare_tasks.cli import main
from moecare_tasks.errors import InputError

PROVENANCE = {
    "command": "moecare bench shape --json shape.json",
    "date": "2026-12-13",
    "machine": "test machine",
    "source": "the bench's --json file",
}


def _write(folder, name, **data):
    folder.mkdir(exist_ok=True)
    (folder / f"{name}.json").write_text(json.dumps(data))


def test_a_results_file_becomes_its_table(tmp_path):
    rows = [
        {"condition": "side", "avg_cd_mm": 0.14250043671707635, "hair": False, "paper": 1.16},
        {"condition": "back", "avg_cd_mm": 2739.4, "hair": True, "paper": None},
    ]
    _write(tmp_path, "b", title="Shape", provenance=PROVENANCE, rows=rows, notes="a note")
    _write(tmp_path, "a", title="Later", order=200, provenance=PROVENANCE, rows=[{"x": 1}])
    page = results.render_page(tmp_path, goals={})
    assert (
        "## Shape\n\n"
        "`moecare bench shape --json shape.json` · 2026-12-13 · test machine · "
        "source: the bench's --json file\n\n"
        "| condition | avg cd mm | hair | paper |\n"
        "|---|---|---|---|\n"
        "| side | 0.1425 | no | 1.16 |\n"
        "| back | 2739 | yes | — |\n\n"
        "a note"
    ) in page
    assert page.index("## Shape") < page.index("## Later")  # `order` sorts the sections


def test_columns_pick_and_order_the_keys(tmp_path):
    rows = [{"a": 1, "b": 2.5, "c": "x"}]
    _write(tmp_path, "t", title="T", provenance=PROVENANCE, rows=rows, columns=["c", "a"])
    assert "| c | a |\n|---|---|\n| x | 1 |" in results.render_page(tmp_path, goals={})


def test_the_goals_close_the_page(tmp_path):
    _write(tmp_path, "t", title="T", provenance=PROVENANCE, rows=[{"a": 1}])
    goal = Goal("shape", "time per frame", "<=", 10.0, "ms", "a source")
    page = results.render_page(tmp_path, goals={"shape.ms": goal})
    assert page.endswith("| shape | time per frame | <= 10 ms | a source |\n")


@pytest.mark.parametrize(
    "data, message",
    [
        ({"provenance": PROVENANCE, "rows": [{"a": 1}]}, "`title`"),
        ({"title": "T", "provenance": {"command": "c"}, "rows": [{"a": 1}]}, "date, machine"),
        ({"title": "T", "provenance": PROVENANCE, "rows": []}, "`rows`"),
    ],
)
def test_a_bad_results_file_is_named(tmp_path, data, message):
    _write(tmp_path, "bad", **data)
    with pytest.raises(InputError, match=message) as error:
        results.render_page(tmp_path)
    assert "bad.json" in str(error.value)


def test_check_fails_when_the_page_is_stale(tmp_path, capsys):
    source, page = tmp_path / "results", tmp_path / "RESULTS.md"
    _write(source, "t", title="T", provenance=PROVENANCE, rows=[{"a": 1}])
    args = ["results", "--from", str(source), "--out", str(page)]
    assert main([*args, "--check"]) == 1  # no page yet
    assert main(args) == 0
    assert main([*args, "--check"]) == 0
    _write(source, "t", title="T", provenance=PROVENANCE, rows=[{"a": 2}])
    assert main([*args, "--check"]) == 1
    assert "stale" in capsys.readouterr().out


def test_the_repository_page_is_current():
    assert results.RESULTS_PAGE.read_text() == results.render_page(results.RESULTS_DIR, GOALS)


def test_every_goal_names_its_bound_and_source():
    for name, goal in GOALS.items():
        assert name.split(".")[0] == goal.bench and goal.op in ("<=", ">=") and goal.source


def test_a_bench_writes_a_results_document_that_keeps_the_old_sections_settings(tmp_path):
    _write(
        tmp_path,
        "shape",
        title="Old title",
        order=7,
        notes="kept",
        provenance=PROVENANCE,
        rows=[{"a": 1}],
    )
    path = tmp_path / "shape.json"
    document = results.results_document("New title", "moecare bench x", [{"a": 2}], path)
    assert document["title"] == "Old title" and document["order"] == 7
    assert document["notes"] == "kept" and document["rows"] == [{"a": 2}]
    provenance = document["provenance"]
    assert provenance["command"] == "moecare bench x" and "CPU cores" in provenance["machine"]
    path.write_text(json.dumps(document))
    assert results.load(path) == document  # a valid results file as it is
    fresh = results.results_document("New title", "moecare bench x", [{"a": 2}], tmp_path / "n")
    assert fresh["title"] == "New title" and "order" not in fresh
