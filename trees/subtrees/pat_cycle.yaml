# One pat (in a tree that has run plan_pats): take the next point of the plan (on the latest surface estimate), go to its
# stand-off with a force guard beside the approach, pat it to the force target with the force
# guard and the perception loop beside the pat; whatever happens, lift back (ensure's cleanup).
tree: pat_cycle
parameters:
  force_limit_n: 3.0        # N, the guard's limit (the rig's ceiling still applies)
  force_n: 0.5              # N, the pat's force
  hold_s: 0.5               # s, rest at the force
  standoff_m: 0.03          # m
  travel_speed_mps: 0.1     # m/s
  travel_accel_mps2: 0.5    # m/s^2, the travel to the point and the lift (the rig's limit)
  max_sensor_age_s: 0.5     # s
root:
  sequence:
    name: pat_cycle
    children:
      - skill: next_lane
      - ensure:
          name: pat_and_lift
          child:
            sequence:
              name: touch
              children:
                - parallel:
                    name: guarded_travel
                    policy: one
                    children:
                      - skill: check_force
                        name: travel_force_guard
                        with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s}
                      - skill: probe
                        name: to_point
                        with: {standoff_m: $standoff_m, speed_mps: $travel_speed_mps,
                               accel_mps2: $travel_accel_mps2, via_home: false,
                               approach_m: 0.1, near_clearance_m: 0.02}
                - skill: reset_tracking
                - parallel:
                    name: guarded_pat
                    policy: one
                    children:
                      - skill: check_force
                        name: pat_force_guard
                        with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s}
                      - repeat:
                          name: perceive
                          times: -1
                          child:
                            sequence:
                              name: perceive_once
                              children:
                                - skill: capture
                                - skill: estimate_shape
                                - skill: estimate_contact
                      - skill: pat
                        with: {force_n: $force_n, hold_s: $hold_s, standoff_m: $standoff_m,
                               max_age_s: $max_sensor_age_s}
          cleanup:
            skill: retract
            name: lift
            with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
