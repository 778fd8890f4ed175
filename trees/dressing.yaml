# Dressing: probe the arm through the gown until the surface model is certain enough or the
# probe budget is spent, reconstruct the arm, then pull a sleeve along it: close the fingers on
# the sleeve's edge, plan its path from beyond the hand to the shoulder on the mapped arm and
# follow it with the force guard beside; whatever happens, let go of the sleeve and go home.
tree: dressing
config: ../configs/sim_dressing.yaml   # the simulated arm under a gown, unless --config is given
parameters:
  n_probes: 10              # probe budget (at most 10; 7 are too few to find the hand)
  max_failed_probes: 5      # a failed probe is skipped; the budget counts it
  variance_target: 1.0e-6   # m^2, stop early below this posterior variance
  force_limit_n: 3.0        # N, gentle on the arm under the gown (probing and dressing)
  press_force_n: 1.5        # N
  standoff_m: 0.03          # m
  travel_speed_mps: 0.1     # m/s between probes (the rig's limit)
  travel_accel_mps2: 0.5    # m/s^2, free-space travel (the simulated rig's limit)
  max_sensor_age_s: 0.5     # s, readings older than this fail the guards
  near_speed_mps: 0.03      # m/s, the approach near the surface estimate
  press_speed_mps: 0.01     # m/s
  min_contacts: 3           # probes with contact the reconstruction needs, else it fails
  clearance_m: 0.015        # m, the sleeve's held edge above the mapped arm
  dress_speed_mps: 0.04     # m/s along the arm
  backoff_force_n: 2.2      # N, the sleeve's tension at which it backs off and re-plans
subtrees:
  mapping: subtrees/mapping.yaml
  dress: subtrees/dress.yaml
root:
  sequence:
    name: dressing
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
          via_home: false           # straight across where the way is clear (down onto the arm)
          approach_m: 0.0
          near_clearance_m: 0.04
          near_speed_mps: $near_speed_mps
          press_speed_mps: $press_speed_mps
          free_press_speed_mps: 0.005
          press_clearance_std: 2.0
      - skill: reconstruct_surface
        with: {min_contacts: $min_contacts}
      - skill: save_results
      - skill: move_home
        with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
      - subtree: dress
        with:
          force_limit_n: $force_limit_n
          clearance_m: $clearance_m
          speed_mps: $dress_speed_mps
          backoff_force_n: $backoff_force_n
          travel_speed_mps: $travel_speed_mps
          travel_accel_mps2: $travel_accel_mps2
          max_sensor_age_s: $max_sensor_age_s
