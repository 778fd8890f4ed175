tree: duplicate_key
root:
  skill: press
  with:
    speed_mps: 0.01
    speed_mps: 0.02
