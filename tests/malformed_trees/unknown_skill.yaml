tree: unknown_skill
root:
  sequence:
    children:
      - skill: move_home
      - skill: pres
