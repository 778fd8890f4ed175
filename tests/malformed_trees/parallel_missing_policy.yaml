tree: parallel_missing_policy
root:
  parallel:
    children:
      - skill: check_force
      - skill: press
