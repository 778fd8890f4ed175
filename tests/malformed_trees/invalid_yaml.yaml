tree: invalid_yaml
root:
  sequence:
    children:
      - skill: probe
     - skill: press
