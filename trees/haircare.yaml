# Haircare: map the scalp through the hair with at most n_probes probes (fewer if the surface
# model is certain enough first), then comb the whole hair region along lanes planned on the
# map, in contact and under force control, the strokes' contacts refining the map as they go;
# then reconstruct the head again (the refined map) and save the results.
tree: haircare
parameters:
  n_probes: 10              # probe budget
  max_failed_probes: 5      # a failed probe is skipped; the budget counts it
  variance_target: 1.0e-6   # m^2, stop early below this posterior variance
  force_limit_n: 3.0        # N, the paper kept forces on the head under 3 N
  press_force_n: 1.5        # N
  standoff_m: 0.03          # m
  travel_speed_mps: 0.1     # m/s, free-space travel (slowed near the surface estimate)
  travel_accel_mps2: 0.5    # m/s^2, free-space travel (the simulated rig's limit)
  max_sensor_age_s: 0.5     # s, readings older than this fail the guards
  min_contacts: 3           # probes with contact the reconstruction needs, else it fails
  stroke_force_n: 0.5       # N, the contact force the strokes hold: gentle (a sixth of the
                            # 3 N limit), yet five steps of the wrist sensor's 0.1 N, so the
                            # loop can hold it within +-50% through the hair's stick and slip
  stroke_speed_mps: 0.02    # m/s, the fingertips along a lane
  lane_spacing_m: 0.04      # m, the band both fingers comb side by side (18 mm wide, 30 mm apart)
  max_strokes: 30           # stroke budget (the plan usually has fewer lanes)
  comb_updates_map: false   # the strokes' contacts condition the map (off: not yet shown to
                            # improve it on the simulated head)
  session_budget_s: 300.0   # s of robot time for the whole session: a lane that would end it
                            # later is left undone (0: no limit)
subtrees:
  mapping: subtrees/mapping.yaml
  stroke_cycle: subtrees/stroke_cycle.yaml
root:
  sequence:
    name: haircare
    children:
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
      - skill: set_fingers
        with: {displacement_m: [0.0, 0.0, 0.0, 0.0]}
      - subtree: mapping
        with:
          n_probes: $n_probes
          max_failed_probes: $max_failed_probes
          variance_target: $variance_target
          force_limit_n: $force_limit_n
          press_force_n: $press_force_n
          standoff_m: $standoff_m
          travel_speed_mps: $travel_speed_mps
          travel_accel_mps2: $travel_accel_mps2
          max_sensor_age_s: $max_sensor_age_s
      - skill: reconstruct_surface
        name: reconstruct_map
        with: {min_contacts: $min_contacts}
      - skill: plan_strokes
        with: {spacing_m: $lane_spacing_m, standoff_m: $standoff_m}
      - succeed:
          name: until_all_combed
          child:
            repeat:
              name: combing
              times: $max_strokes
              child:
                sequence:
                  name: next_stroke
                  children:
                    - skill: lanes_left
                    - succeed:
                        name: tolerate_failed_stroke
                        child:
                          subtree: stroke_cycle
                          with:
                            force_limit_n: $force_limit_n
                            force_n: $stroke_force_n
                            speed_mps: $stroke_speed_mps
                            standoff_m: $standoff_m
                            travel_speed_mps: $travel_speed_mps
                            travel_accel_mps2: $travel_accel_mps2
                            max_sensor_age_s: $max_sensor_age_s
                            condition_surface: $comb_updates_map
                            budget_s: $session_budget_s
      - skill: reconstruct_surface
        with: {min_contacts: $min_contacts}
      - skill: save_results
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
