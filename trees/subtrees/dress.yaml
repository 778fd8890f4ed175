# Dress: close the fingers on the sleeve's edge, plan its path from beyond the hand to the
# shoulder on the arm as mapped so far, and pull it along with the force guard beside;
# whatever happens, let go of the sleeve and go home.
tree: dress
parameters:
  force_limit_n: 3.0        # N, the guard's limit (the rig's ceiling still applies)
  clearance_m: 0.015        # m, the sleeve's held edge above the mapped arm
  beyond_hand_m: 0.12       # m, the path starts this far beyond the mapped wrist: the probes
                            # pin the bend, not the forearm's length (adults' spread 6 cm)
  speed_mps: 0.03           # m/s along the arm
  backoff_force_n: 2.2      # N, the sleeve's tension at which it backs off and re-plans
  max_sensor_age_s: 0.5     # s, readings older than this fail the guard
  travel_speed_mps: 0.1     # m/s, to the path's start (beyond the hand) and home after letting go
  travel_accel_mps2: 0.5    # m/s^2
root:
  sequence:
    name: dress
    children:
      - skill: grasp_sleeve
      - skill: plan_sleeve_path
        with: {clearance_m: $clearance_m, beyond_hand_m: $beyond_hand_m}
      - ensure:
          name: pull_sleeve
          child:
            parallel:
              name: guarded_dressing
              policy: one
              children:
                - skill: check_force
                  name: dressing_force_guard
                  with: {force_limit_n: $force_limit_n, max_age_s: $max_sensor_age_s}
                - skill: follow_path
                  with: {speed_mps: $speed_mps, backoff_force_n: $backoff_force_n,
                         travel_speed_mps: $travel_speed_mps}
          cleanup:
            sequence:
              name: let_go
              children:
                - skill: set_fingers
                  name: release_sleeve
                  with: {displacement_m: [0.0, 0.0, 0.0, 0.0]}
                - skill: move_home
                  with: {speed_mps: $travel_speed_mps, accel_mps2: $travel_accel_mps2}
