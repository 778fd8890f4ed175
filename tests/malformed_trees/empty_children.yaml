tree: empty_children
root:
  sequence:
    name: probing
    children: []
