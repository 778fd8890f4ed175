# Three probes on the forehead: the probe cycle limited to a region of the head (the
# forehead of the task prior, following it as it is registered to the contacts), then a
# reconstruction from what they found.
tree: forehead
parameters:
  n_probes: 3               # probes, all on the forehead
  region: forehead          # or crown, temples, back, nape (`moecare skills`: select_probe)
  force_limit_n: 3.0        # N
  press_force_n: 1.5        # N
  standoff_m: 0.03          # m
subtrees:
  probe_cycle: subtrees/probe_cycle.yaml
root:
  sequence:
    name: forehead
    children:
      - skill: move_home
      - skill: set_fingers
        with: {displacement_m: [0.0, 0.0, 0.0, 0.0]}
      - repeat:
          name: probing
          times: $n_probes
          child:
            succeed:
              name: tolerate_failed_probe
              child:
                subtree: probe_cycle
                with:
                  region: $region
                  force_limit_n: $force_limit_n
                  press_force_n: $press_force_n
                  standoff_m: $standoff_m
      - skill: reconstruct_surface
      - skill: save_results
      - skill: move_home
