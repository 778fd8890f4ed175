tree: subtree_unknown_with
subtrees: {probe_cycle: ../trees_ok/subtrees/probe_cycle.yaml}
root:
  subtree: probe_cycle
  with: {force_limit: 2.0}
