tree: decorator_children
root:
  retry:
    times: 3
    children:
      - skill: probe
      - skill: press
