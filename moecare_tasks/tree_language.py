"""The YAML behaviour-tree language: load and validate a tree file, then build py_trees.

A tree file is a mapping (or BT.CPP v4 XML, read into the same nodes by
moecare_tasks.btcpp_reader)::

    tree: haircare                                    # the tree's name
    description: one line                             # optional
    parameters: {n_probes: 30, force_limit_n: 3.0}    # defaults; `--set n_probes=10`
    subtrees: {probe_cycle: subtrees/probe_cycle.yaml}  # optional, relative to this file
    config: ../configs/sim_dressing.yaml              # optional: the config it runs with
                                                      # when none is given (relative path)
    root: <node>

A node is a mapping with exactly one kind key. Composites and decorators carry their
settings in a mapping under the kind key; skills and subtrees name what they run:

    - sequence: {name: n, memory: true, children: [<node>, ...]}
    - selector: {name: n, memory: true, children: [<node>, ...]}
    - parallel: {name: n, policy: all | one, synchronise: true, children: [<node>, ...]}
    - retry: {times: 3, child: <node>}       (and repeat, timeout, invert, succeed, ...)
    - ensure: {child: <node>, cleanup: <node>}
    - skill: press
      with: {speed_mps: $press_speed_mps}
      name: press gently
    - subtree: probe_cycle
      with: {force_limit_n: $force_limit_n}

Any value may be `$param`, a parameter of the file it is written in (`$$` writes a literal
`$`). Loading checks everything (kinds, keys, skills and their parameter types and ranges,
subtrees, references, overrides), then the whole tree (moecare_tasks.tree_checks: blackboard
data flow, guards, and that every skill moving the fingers into a person runs beside a force
guard) and reports every error with its file, line and column before anything is built, so a
bad tree never moves the arm.

The language is written in three modules, re-exported here: moecare_tasks.tree_spec (node
tables and specs), moecare_tasks.tree_loader (parse, resolve, validate) and
moecare_tasks.tree_builder (py_trees).
"""

from moecare_tasks.tree_builder import build_tree
from moecare_tasks.tree_loader import load_tree, validate_files
from moecare_tasks.tree_spec import (
    COMPOSITES,
    DECORATORS,
    KIND_DOCS,
    KINDS,
    LEAVES,
    TOP_KEYS,
    NodeSpec,
    TreeSpec,
    dump_resolved,
    iter_nodes,
    iter_skills,
)

__all__ = [
    "COMPOSITES",
    "DECORATORS",
    "KINDS",
    "KIND_DOCS",
    "LEAVES",
    "TOP_KEYS",
    "NodeSpec",
    "TreeSpec",
    "build_tree",
    "dump_resolved",
    "iter_nodes",
    "iter_skills",
    "load_tree",
    "validate_files",
]
