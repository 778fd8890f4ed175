tree: wrong_list_length
root:
  skill: set_fingers
  with:
    displacement_m: [0.0, 0.001, 0.0]
