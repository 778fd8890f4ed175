tree: missing_subtree_file
subtrees:
  probe_cycle: subtrees/no_such_file.yaml
root:
  subtree: probe_cycle
