tree: wrong_type
root:
  skill: check_force
  with:
    force_limit_n: high
