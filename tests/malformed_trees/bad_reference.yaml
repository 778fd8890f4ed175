tree: bad_reference
parameters: {speed_mps: 0.01}
root:
  skill: press
  with:
    speed_mps: $speed mps
