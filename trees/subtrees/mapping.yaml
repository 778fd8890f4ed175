# Map the subject: at most n_probes probe cycles, each where the surface model is least
# certain, stopping early once it is certain enough (its largest posterior variance under
# variance_target; 0 never stops early). A failed probe is skipped and counts against the
# budget; after max_failed_probes failures the mapping fails. Every tree that maps (haircare,
# head patting, dressing, mapping alone) runs this one loop, so a faster or safer probe cycle
# reaches them all.
tree: mapping
parameters:
  n_probes: 10              # probe budget
  max_failed_probes: 5      # a failed probe is skipped; the budget counts it
  variance_target: 1.0e-6   # m^2, stop early below this posterior variance (0: never)
  force_limit_n: 3.0        # N, the guard's limit (the rig's ceiling still applies)
  press_force_n: 1.5        # N, the press is done at this force
  standoff_m: 0.03          # m, fingertip clearance above the target
  travel_speed_mps: 0.1     # m/s, free-space travel (slowed near the surface estimate)
  travel_accel_mps2: 0.5    # m/s^2, free-space travel and the retract (the rig's limit)
  via_home: false           # travel through the home pose (false: straight across where the arm can)
  approach_m: 0.1           # m, without via_home: the last leg comes this far along the approach
  near_clearance_m: 0.02    # m, the approach slows where the fingers may come this close to the estimate
  near_speed_mps: 0.01      # m/s, ...to this speed
  press_speed_mps: 0.01     # m/s, the press where contact may come (it stops at the first deflection)
  free_press_speed_mps: 0.02    # m/s, the press where the estimate leaves the fingers clear
  press_clearance_std: 1.0  # standard deviations of the estimate the press and approach allow for
  max_sensor_age_s: 0.5     # s, readings older than this fail the guards
  region: task              # where to probe: the task region or a part of it (`moecare skills`)
subtrees:
  probe_cycle: probe_cycle.yaml
root:
  repeat:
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
                        travel_speed_mps: $travel_speed_mps
                        travel_accel_mps2: $travel_accel_mps2
                        via_home: $via_home
                        approach_m: $approach_m
                        near_clearance_m: $near_clearance_m
                        near_speed_mps: $near_speed_mps
                        press_speed_mps: $press_speed_mps
                        free_press_speed_mps: $free_press_speed_mps
                        press_clearance_std: $press_clearance_std
                        region: $region
                        max_sensor_age_s: $max_sensor_age_s
