tree: unknown_skill_param
root:
  sequence:
    children:
      - skill: press
        with:
          speed: 0.01
