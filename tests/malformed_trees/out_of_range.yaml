tree: out_of_range
root:
  sequence:
    children:
      - skill: probe
      - skill: press
        with: {speed_mps: 0.5, max_depth_m: 0.02}
