tree: out_of_range_via_param
parameters:
  press_force_n: 25.0
root:
  skill: press
  with:
    press_force_n: $press_force_n
