tree: two_kinds
root:
  sequence:
    children:
      - skill: probe
        sequence:
          children: [{skill: press}]
