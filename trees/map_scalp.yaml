# Map the scalp through the hair and stop: haircare's probing (at most n_probes probes, fewer
# if the surface model is certain enough first), the reconstruction and the saved results,
# with no care motion. The surface bench and `moecare calibrate contact-offset` run it, so that
# what they measure is the map alone.
tree: map_scalp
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
subtrees:
  mapping: subtrees/mapping.yaml
root:
  sequence:
    name: map_scalp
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
        with: {min_contacts: $min_contacts}
      - skill: save_results
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
