tree: unknown_subtree
subtrees: {probe_cycle: ../trees_ok/subtrees/probe_cycle.yaml}
root:
  subtree: probe_cycl
