"""The `moecare` command line: exit codes and what it prints."""

from __future__ import annotations

import json

import pytest

from moecare_tasks.cli import main
from tests.conftest import MOCK_CONFIG, REPO


def test_tree_validate_exit_codes(tmp_path, capsys):
    assert (
        main(
            [
                "tree",
                "validate",
                str(REPO / "trees/haircare.yaml"),
                str(REPO / "trees/dressing.yaml"),
            ]
        )
        == 0
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("tree: bad\nroot:\n  skill: pres\n")
    assert main(["tree", "validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:3:" in err and "did you mean 'press'" in err


def test_skills_catalogue_lists_every_skill_with_units(capsys):
    assert main(["skills", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    entries = {e["name"]: e for e in listing["skills"]}
    kinds = {k["kind"]: k for k in listing["node_kinds"]}
    assert {"sequence", "parallel", "ensure", "repeat", "skill", "subtree"} <= set(kinds)
    assert kinds["timeout"]["settings"][0]["unit"] == "s"
    assert {"press", "check_force", "retract", "select_probe", "reconstruct_surface"} <= set(
        entries
    )
    limit = next(p for p in entries["check_force"]["parameters"] if p["name"] == "force_limit_n")
    assert limit["unit"] == "N" and limit["default"] == 3.0 and limit["range"] == "[0.1, 20]"
    assert "/contact/force_base_n" in entries["check_force"]["reads"]
    assert main(["skills"]) == 0
    assert "force_limit_n (float N; default 3.0 N, range [0.1, 20])" in capsys.readouterr().out


def test_tree_show_text_and_dot(capsys):
    assert main(["tree", "show", "haircare"]) == 0
    text = capsys.readouterr().out
    assert "check_force" in text and "subtree mapping/probe_cycle" in text
    assert main(["tree", "show", "dressing", "--format", "dot"]) == 0
    assert capsys.readouterr().out.lstrip().startswith("digraph")


def test_run_on_the_mock_rig_and_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "run",
            "haircare",
            "--config",
            str(MOCK_CONFIG),
            "--set",
            "n_probes=2",
            "--set",
            "min_contacts=2",
            "--set",
            "max_strokes=1",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert "haircare: success — 2 probes (0 failed)" in capsys.readouterr().out
    assert json.loads((out / "metrics.json").read_text())["status"] == "success"
    assert main(["run", "haircare", "--rig", "mock", "--set", "n_probes=ten"]) == 2
    assert "n_probes" in capsys.readouterr().err


@pytest.mark.parametrize("counts", ["30,30", "3,x,1", "1,-1,1"])
def test_bench_contact_refuses_bad_condition_counts(counts, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["bench", "contact", "--conditions", counts])
    assert stop.value.code == 2
    assert "needs three counts >= 0 for bald,wig,arm" in capsys.readouterr().err


@pytest.mark.parametrize("friction", ["-0.1", "0.8,0.3", "a", "0.1,0.2,0.3"])
def test_sim_dataset_refuses_a_bad_friction_range(friction, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["sim", "dataset", "--n", "1", "--out", str(tmp_path), "--friction", friction])
    assert stop.value.code == 2
    assert "0 <= LOW <= HIGH" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_tree_validate_takes_names_like_run(capsys):
    assert main(["tree", "validate", "haircare", "dressing"]) == 0
    assert "2 tree file(s) valid" in capsys.readouterr().out
    assert main(["tree", "validate", "haircar"]) == 2
    assert "did you mean 'haircare'" in capsys.readouterr().err


def test_skills_descriptions_are_whole(capsys):
    assert main(["skills", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    entries = {e["name"]: e for e in listing["skills"]}
    # check_force's second paragraph (which force it takes) is kept
    assert "more cautious (larger)" in entries["check_force"]["doc"]
    kinds = {k["kind"]: k["doc"] for k in listing["node_kinds"]}
    assert kinds["ensure"].endswith("failure if the cleanup failed")


def test_readme_writing_trees_names_every_skill_and_node_kind():
    from moecare_tasks.tree_language import KIND_DOCS, TOP_KEYS
    from skills import REGISTRY

    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Writing trees", 1)[1].split("\n## ", 1)[0]
    for name in (*REGISTRY, *KIND_DOCS, *TOP_KEYS, "name", "with"):
        assert f"`{name}" in section, name
