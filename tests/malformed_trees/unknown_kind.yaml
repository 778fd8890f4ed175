tree: unknown_kind
root:
  sequense:
    children:
      - skill: move_home
