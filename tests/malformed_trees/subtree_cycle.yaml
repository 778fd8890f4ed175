tree: subtree_cycle
subtrees: {loop_a: subtrees/loop_a.yaml}
root:
  sequence:
    children:
      - skill: move_home
      - subtree: loop_a
