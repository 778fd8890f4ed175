tree: no_kind
root:
  sequence:
    children:
      - skill: probe
      - name: press hard
        with: {press_force_n: 2.0}
