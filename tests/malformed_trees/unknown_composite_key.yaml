tree: unknown_composite_key
root:
  sequence:
    memroy: false
    children:
      - skill: move_home
