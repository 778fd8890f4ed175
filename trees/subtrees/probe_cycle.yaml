# One probe: choose where the surface is least certain, go there with a force guard beside
# the approach (the estimate may be wrong, and the fingers meet the person on the way), press
# with the force guard beside the press, turn the finger shape into contact points, update
# the surface model.
# Whatever happens, retract and close the probe record (ensure's cleanup), and close the
# record even if the retract fails. A press that touched nothing tells the surface model
# where the surface is not.
tree: probe_cycle
parameters:
  force_limit_n: 3.0        # N, the guard's limit (the rig's ceiling still applies)
  press_force_n: 1.5        # N, the press is done at this force
  press_speed_mps: 0.005    # m/s
  max_depth_m: 0.06         # m, press travel limit (stand-off + the surface estimate's error)
  standoff_m: 0.03          # m, fingertip clearance above the target
  travel_speed_mps: 0.05    # m/s
  travel_accel_mps2: 0.25   # m/s^2, free-space travel and the retract (each leg starts and ends at rest)
  via_home: true            # travel through the home pose (false: straight across where the arm can)
  approach_m: 0.0           # m, without via_home: the last leg comes this far along the approach
  near_clearance_m: 0.04    # m, the approach slows where the fingers may come this close to the estimate
  near_speed_mps: 0.01      # m/s, ...to this speed
  free_press_speed_mps: 0.005   # m/s, the press where the estimate leaves the fingers clear
  press_clearance_std: 2.0  # standard deviations of the estimate the press allows for there
  contact_deflection_m: 0.003   # m, finger deflection that counts as contact
  max_sensor_age_s: 0.5     # s, readings older than this fail the guard
  region: task              # where to probe: the task region or a part of it (`moecare skills`)
root:
  sequence:
    name: probe_cycle
    children:
      - skill: select_probe
        with: {standoff_m: $standoff_m, press_depth_m: $max_depth_m, region: $region}
      - ensure:
          name: probe_and_retract
          child:
            sequence:
              name: touch
              children:
                - parallel:
                    name: guarded_approach
                    policy: one
                    children:
                      - skill: check_force
                        name: approach_force_guard
                        with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s}
                      - skill: probe
                        with:
                          standoff_m: $standoff_m
                          speed_mps: $travel_speed_mps
                          accel_mps2: $travel_accel_mps2
                          via_home: $via_home
                          approach_m: $approach_m
                          near_clearance_m: $near_clearance_m
                          near_speed_mps: $near_speed_mps
                - skill: reset_tracking
                - parallel:
                    name: guarded_press
                    policy: one
                    children:
                      - skill: check_force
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
                      - skill: press
                        with:
                          speed_mps: $press_speed_mps
                          max_depth_m: $max_depth_m
                          press_force_n: $press_force_n
                          contact_deflection_m: $contact_deflection_m
                          free_speed_mps: $free_press_speed_mps
                          clearance_std: $press_clearance_std
                - skill: update_surface
          cleanup:
            ensure:
              name: close_probe
              child:
                skill: retract
                with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
              cleanup:
                ensure:
                  name: record_probe
                  child:
                    skill: update_free_space
                  cleanup:
                    skill: end_probe
