tree: unknown_skill_key
root:
  skill: press
  params: {speed_mps: 0.01}
