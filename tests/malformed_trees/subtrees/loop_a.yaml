tree: loop_a
subtrees: {loop_b: loop_b.yaml}
root:
  sequence:
    children:
      - skill: probe
      - subtree: loop_b
