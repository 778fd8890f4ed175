tree: setting_beside_kind
root:
  sequence:
    children:
      - skill: move_home
  name: main
