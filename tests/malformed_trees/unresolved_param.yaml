tree: unresolved_param
parameters: {force_limit_n: 3.0}
root:
  skill: check_force
  with: {force_limit_n: $force_limt_n}
