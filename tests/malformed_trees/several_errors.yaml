tree: several_errors
parameters: {force_limit_n: 3.0}
root:
  sequence:
    children:
      - skill: move_hom
      - skill: check_force
        with: {force_limit_n: $force_limit}
      - skill: press
        with: {speed_mps: 1.0}
