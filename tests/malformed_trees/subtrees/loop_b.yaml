tree: loop_b
subtrees: {loop_a: loop_a.yaml}
root:
  retry:
    times: 2
    child: {subtree: loop_a}
