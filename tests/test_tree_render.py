"""Pictures of a tree: the unicode outline, graphviz source and PNG."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from moecare_tasks import tree_render
from moecare_tasks.tree_language import load_tree
from moecare_tasks.tree_render import render_dot, render_png, render_text

OK = Path(__file__).parent / "trees_ok"


@pytest.fixture
def spec():
    return load_tree(OK / "probe_loop.yaml")


def test_text_outline(spec):
    lines = render_text(spec).splitlines()
    assert lines[0] == f"probe_loop  ({OK / 'probe_loop.yaml'})"
    assert lines[1].startswith("parameters: n_probes=3 force_limit_n=3 press_speed_mps=0.005")
    assert lines[2] == "{-} probe_loop (sequence)"
    assert lines[3] == (
        "├── --> move_home  speed_mps=0.05 accel_mps2=0.25 lift_first=true leave_m=0.03"
        " leave_speed_mps=0.01"
    )
    assert (
        lines[4] == "├── --> set_fingers  displacement_m=[0, 0.001, 0, -0.001] tolerance_m=0.0002"
    )
    assert lines[5] == "├── -^- probes (repeat)  times=3"
    assert lines[6] == "│   └── -^- retry  times=2"
    assert lines[7] == "│       └── -!- probe_cycle (ensure)  ⟨subtree probe_cycle⟩"
    assert lines[8] == "│           ├── {-} sequence"
    assert lines[11] == "│           │   └── /_/ guarded press (parallel)  policy=one"
    assert lines[12].startswith("│           │       ├── --> check_force  force_limit_n=3 ")
    assert lines[13].startswith("│           │       └── --> press  speed_mps=0.005 ")
    assert lines[14].startswith("│           └── cleanup: --> retract  speed_mps=0.05")
    assert lines[15] == "├── [o] selector"  # without memory
    assert lines[-1] == "└── --> save_results"
    assert len(lines) == 21
    assert sum("⟨subtree" in line for line in lines) == 1  # marked where the subtree starts


def test_dot_source(spec):
    dot = render_dot(spec)
    assert dot.startswith("digraph probe_loop {")
    assert 'label="{-} probe_loop\\n(sequence)", shape=box, style=filled, fillcolor=orange' in dot
    assert "shape=octagon" in dot and "fillcolor=cyan" in dot  # selector
    assert 'label="/_/ guarded press\\n(parallel)\\npolicy=one", shape=parallelogram' in dot
    assert "shape=house" in dot  # ensure
    assert 'label="--> press\\nspeed_mps=0.005\\n' in dot
    assert "subgraph cluster_" in dot and 'label="subtree probe_cycle"' in dot
    assert dot.count("subgraph cluster_") == 1
    assert "[style=dashed, label=cleanup]" in dot
    n_nodes = sum(1 for line in dot.splitlines() if line.startswith("n") and "[label=" in line)
    n_edges = sum(1 for line in dot.splitlines() if " -> " in line)
    assert n_nodes == 19 and n_edges == n_nodes - 1


def test_dot_has_one_cluster_per_subtree_use(tmp_path: Path):
    (tmp_path / "leaf.yaml").write_text("tree: leaf\nroot: {skill: capture}\n")
    path = tmp_path / "twice.yaml"
    path.write_text(
        "tree: twice\nsubtrees: {leaf: leaf.yaml}\n"
        "root: {sequence: {children: [{subtree: leaf}, {subtree: leaf}]}}\n"
    )
    assert render_dot(load_tree(path)).count("subgraph cluster_") == 2


@pytest.mark.skipif(shutil.which("dot") is None, reason="graphviz's dot is not installed")
def test_png(spec, tmp_path: Path):
    out = tmp_path / "tree.png"
    render_png(spec, out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width = int.from_bytes(data[16:20], "big")
    height = int.from_bytes(data[20:24], "big")
    assert width > 200 and height > 200


def test_png_without_graphviz_says_what_to_install(spec, tmp_path: Path, monkeypatch):
    monkeypatch.setattr(tree_render.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="apt-get install graphviz"):
        render_png(spec, tmp_path / "tree.png")
    assert not (tmp_path / "tree.png").exists()
