"""Trees as BehaviorTree.CPP v4 XML, both ways, so that Groot2 can open and edit them.

Writing (`export_btcpp`) turns a tree file and its subtrees into one XML document::

    <root BTCPP_format="4" main_tree_to_execute="haircare">
      <BehaviorTree ID="haircare"> ... <SubTree ID="probe_cycle" force_limit_n="{force_limit_n}"/>
      <BehaviorTree ID="probe_cycle"> ... <press speed_mps="{press_speed_mps}"/>
      <TreeNodesModel> every skill and its ports; every tree's parameters as SubTree ports

Reading (`xml_document`) turns each `<BehaviorTree>` back into the YAML nodes of a tree file,
marked with the XML's lines and columns, so that an XML tree goes through the same
validation as a YAML one and its errors name the XML file, line and column.

The mapping (tree language → BT.CPP v4):

- `$param` → `{param}`: a tree's parameters are its blackboard entries (a literal `$x` is
  written `$x`); `parameters` → the tree's `<SubTree ID>` ports in `<TreeNodesModel>`, with
  their defaults;
- `subtree: S` with `with` → `<SubTree ID="S">` with port remapping (`_autoremap` is read);
- `sequence` → `Sequence` (`memory: false`: `ReactiveSequence`); `selector` → `Fallback`
  (`ReactiveFallback`); `parallel` → `Parallel` with `success_count` 1 (policy one) or -1
  (policy all) and `failure_count` 1;
- `retry` → `RetryUntilSuccessful num_attempts`; `repeat` → `Repeat num_cycles`; `invert`,
  `succeed`, `fail` → `Inverter`, `ForceSuccess`, `ForceFailure`;
- `timeout` → `RigTimeout seconds` (rig time, unlike BT.CPP's wall-clock `Timeout`),
  `ensure` → `Ensure`, `running_is_*` → `RunningIsFailure`/`RunningIsSuccess`: declared in
  `<TreeNodesModel>` as custom nodes;
- `skill: NAME` with `with` → `<NAME port="value"/>`, modelled as an Action (a Condition
  where its docstring starts so); lists → `a;b;c`, as BT.CPP writes vectors;
- `description`, `config` → attributes of the `<BehaviorTree>`.

`btcpp_writer` writes, `btcpp_reader` reads; this module holds the tables both use.
"""

import re

FRAGMENT = "#"
"""A subtree of an XML file is addressed as FILE.xml#ID."""

CONTROLS = {"Sequence", "ReactiveSequence", "Fallback", "ReactiveFallback", "Parallel", "Ensure"}
DECORATORS = {
    "RetryUntilSuccessful": ("retry", "num_attempts", "times"),
    "Repeat": ("repeat", "num_cycles", "times"),
    "RigTimeout": ("timeout", "seconds", "seconds"),
    "Inverter": ("invert", None, None),
    "ForceSuccess": ("succeed", None, None),
    "ForceFailure": ("fail", None, None),
    "RunningIsFailure": ("running_is_failure", None, None),
    "RunningIsSuccess": ("running_is_success", None, None),
}
"""BT.CPP decorator → (tree-language kind, its BT.CPP port, our setting)."""
CUSTOM_MODELS = {
    "Ensure": ("Control", {}, "runs its first child, then always its second (the cleanup)"),
    "RigTimeout": (
        "Decorator",
        {"seconds": ("double", "fails, stopping the child, after this much rig time, s")},
        "a timeout on the rig's clock (simulated rigs run faster or slower than real time)",
    ),
    "RunningIsFailure": ("Decorator", {}, "fails while the child is running"),
    "RunningIsSuccess": ("Decorator", {}, "succeeds while the child is running"),
}
"""Nodes that are not BT.CPP built-ins: (category, ports, description)."""
BTCPP_TYPES = {float: "double", int: "int", bool: "bool", str: "std::string"}
REFERENCE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")
