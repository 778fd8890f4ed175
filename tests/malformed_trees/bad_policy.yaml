tree: bad_policy
root:
  parallel:
    policy: any
    children:
      - skill: check_force
      - skill: press
