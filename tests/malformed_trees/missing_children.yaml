tree: missing_children
root:
  selector:
    name: recover
