# Dressing on the arm prior alone, the dressing bench's baseline: no probes, the sleeve's
# path planned on the nominal adult arm at the subject's nominal pose.
tree: dressing_prior
config: ../configs/sim_dressing.yaml
parameters:
  force_limit_n: 3.0        # N
  clearance_m: 0.015        # m, the sleeve's held edge above the arm prior
subtrees:
  dress: subtrees/dress.yaml
root:
  sequence:
    name: dressing_prior
    children:
      - skill: move_home
      - subtree: dress
        with: {force_limit_n: $force_limit_n, clearance_m: $clearance_m}
