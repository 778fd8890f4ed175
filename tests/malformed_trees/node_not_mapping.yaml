tree: node_not_mapping
root:
  sequence:
    children:
      - skill: probe
      - press
