tree: composite_as_list
root:
  sequence:
    - skill: move_home
    - skill: probe
