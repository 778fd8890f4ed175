tree: subtree_value_out_of_range
parameters: {press_speed_mps: 0.05}
subtrees: {probe_cycle: ../trees_ok/subtrees/probe_cycle.yaml}
root:
  subtree: probe_cycle
  with: {press_speed_mps: $press_speed_mps}
