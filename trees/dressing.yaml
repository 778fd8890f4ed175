# Dressing: probe the arm through the gown until the surface model is certain enough or the
# probe budget is spent, then reconstruct the arm and save the results.
tree: dressing
config: ../configs/sim_dressing.yaml   # the simulated arm under a gown, unless --config is given
parameters:
  n_probes: 20              # probe budget
  max_failed_probes: 10     # a failed probe is skipped; the budget counts it
  variance_target: 1.0e-6   # m^2, stop early below this posterior variance
  force_limit_n: 3.0        # N, gentle on the arm under the gown
  press_force_n: 1.5        # N
  standoff_m: 0.03          # m
  min_contacts: 3           # probes with contact the reconstruction needs, else it fails
subtrees:
  probe_cycle: subtrees/probe_cycle.yaml
root:
  sequence:
    name: dressing
    children:
      - skill: move_home
      - skill: set_fingers
        with: {displacement_m: [0.0, 0.0, 0.0, 0.0]}
      - repeat:
          name: probing
          times: $n_probes
          child:
            sequence:
              name: next_probe
              children:
                - skill: probe_budget
                  with: {max_failed: $max_failed_probes}
                - selector:
                    name: probe_unless_converged
                    children:
                      - skill: surface_converged
                        with: {variance_target: $variance_target}
                      - succeed:
                          name: tolerate_failed_probe
                          child:
                            subtree: probe_cycle
                            with:
                              force_limit_n: $force_limit_n
                              press_force_n: $press_force_n
                              standoff_m: $standoff_m
      - skill: reconstruct_surface
        with: {min_contacts: $min_contacts}
      - skill: save_results
      - skill: move_home
