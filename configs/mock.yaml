# The mock rig: scripted and deterministic, for tests and dry runs (`moecare run haircare --rig mock`).
rig:
  backend: mock
  tick_hz: 50             # Hz
  limits:
    speed_mps: 0.1        # m/s
    accel_mps2: 0.5       # m/s^2
    force_ceiling_n: 8.0  # N, the rig stops the arm itself above this
    workspace_min_m: [-0.8, -0.8, 0.0]
    workspace_max_m: [0.8, 0.8, 0.9]
    sensor_max_age_s: 0.5
  home_position_m: [0.5, 0.0, 0.45]
  home_rpy_rad: [3.14159265, 0.0, 0.0]   # fingers pointing down
  mount:
    tcp_to_moe_m: [0.0, 0.0, 0.0]
    finger_length_m: 0.08
  mock:
    subject_center_m: [0.5, 0.0, 0.2]
    subject_radius_m: 0.09
    contact_stiffness_n_per_m: 200.0
perception:
  backend: mock
  task: haircare
run:
  out_root: runs
  max_duration_s: 3600    # s of rig time
  background: inline
