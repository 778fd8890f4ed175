# Head patting: map the scalp through the hair with a few probes, then pat gently at points
# spread over the hair region, each to a force target, under force control.
tree: head_pat
parameters:
  n_probes: 6               # probe budget
  max_failed_probes: 3      # a failed probe is skipped; the budget counts it
  force_limit_n: 3.0        # N
  press_force_n: 1.5        # N
  standoff_m: 0.03          # m
  travel_speed_mps: 0.1     # m/s
  travel_accel_mps2: 0.5    # m/s^2, free-space travel (the simulated rig's limit)
  max_sensor_age_s: 0.5     # s, readings older than this fail the guards
  n_pats: 6                 # pats planned over the hair region
  pat_force_n: 0.5          # N
  hold_s: 0.5               # s, rest at the force
subtrees:
  mapping: subtrees/mapping.yaml
  pat_cycle: subtrees/pat_cycle.yaml
root:
  sequence:
    name: head_pat
    children:
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
      - skill: set_fingers
        with: {displacement_m: [0.0, 0.0, 0.0, 0.0]}
      - subtree: mapping
        with:
          n_probes: $n_probes
          max_failed_probes: $max_failed_probes
          variance_target: 0.0
          force_limit_n: $force_limit_n
          press_force_n: $press_force_n
          standoff_m: $standoff_m
          travel_speed_mps: $travel_speed_mps
          travel_accel_mps2: $travel_accel_mps2
          max_sensor_age_s: $max_sensor_age_s
      - skill: plan_pats
        with: {n_pats: $n_pats, standoff_m: $standoff_m}
      - succeed:
          name: until_all_patted
          child:
            repeat:
              name: patting
              times: $n_pats
              child:
                sequence:
                  name: next_pat
                  children:
                    - skill: lanes_left
                    - succeed:
                        name: tolerate_failed_pat
                        child:
                          subtree: pat_cycle
                          with:
                            force_limit_n: $force_limit_n
                            force_n: $pat_force_n
                            hold_s: $hold_s
                            standoff_m: $standoff_m
                            travel_speed_mps: $travel_speed_mps
                            travel_accel_mps2: $travel_accel_mps2
                            max_sensor_age_s: $max_sensor_age_s
      - skill: save_results
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
