tree: subtree_wrong_type
subtrees: {probe_cycle: ../trees_ok/subtrees/probe_cycle.yaml}
root:
  subtree: probe_cycle
  with: {force_limit_n: strong}
