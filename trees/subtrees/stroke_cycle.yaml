# One comb stroke, in a tree that has run plan_strokes: take the next lane of the plan (on the
# latest surface estimate), go to the stand-off above its start with a force guard beside the approach, then stroke along it in
# contact with the force guard and the perception loop beside the stroke (the deformation
# force for its loop, the contacts for the surface model). Whatever happens, lift back to the
# stand-off above where the fingers are (ensure's cleanup).
tree: stroke_cycle
parameters:
  force_limit_n: 3.0        # N, the guard's limit (the rig's ceiling still applies)
  force_n: 0.5              # N, the contact force the stroke holds
  speed_mps: 0.02           # m/s, along the lane
  standoff_m: 0.03          # m, fingertip clearance above a lane's start
  travel_speed_mps: 0.1     # m/s
  travel_accel_mps2: 0.5    # m/s^2, the travel, the stroke's streamed targets, the lift
  max_sensor_age_s: 0.5     # s, readings older than this fail the guard
  deformation_limit_n: 6.0  # N, the stroke guard's limit on the deformation estimate: while
                            # the hair drags the fingers it reads several times the true
                            # force; the wrist sensor's limit stays force_limit_n
  condition_surface: true   # the stroke's contacts condition the surface model
  budget_s: 0.0             # s of robot time since the session began that the lanes must end
                            # in (a lane expected to end later is dropped; 0: no limit)
root:
  sequence:
    name: stroke_cycle
    children:
      - skill: next_lane
        with: {budget_s: $budget_s, speed_mps: $speed_mps}
      - ensure:
          name: stroke_and_lift
          child:
            sequence:
              name: comb
              children:
                - parallel:
                    name: guarded_travel
                    policy: one
                    children:
                      - skill: check_force
                        name: travel_force_guard
                        with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s}
                      - skill: probe
                        name: to_lane
                        with: {standoff_m: $standoff_m, speed_mps: $travel_speed_mps,
                               accel_mps2: $travel_accel_mps2, via_home: false,
                               approach_m: 0.1, near_clearance_m: 0.02}
                - skill: reset_tracking
                - parallel:
                    name: guarded_stroke
                    policy: one
                    children:
                      - skill: check_force
                        name: stroke_force_guard
                        with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s,
                               deformation_limit_n: $deformation_limit_n}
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
                      - skill: stroke
                        with:
                          force_n: $force_n
                          speed_mps: $speed_mps
                          standoff_m: $standoff_m
                          condition_surface: $condition_surface
                          max_age_s: $max_sensor_age_s
                          accel_mps2: $travel_accel_mps2
          cleanup:
            skill: retract
            name: lift
            with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
