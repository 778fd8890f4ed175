# The real rig: a UR5e through ur_rtde, the MOE servos (4 x XC330-M288-T on a U2D2), the wrist
# D405. `moecare run haircare --config configs/real.yaml`. Bring-up steps: README, "Bringing the
# robot up step by step". Every value here is site-specific: check each one before a first run.
rig:
  backend: real
  tick_hz: 50             # Hz; the UR watchdog below must be well under this
  limits:
    speed_mps: 0.05       # m/s, slower than in simulation for a first session
    accel_mps2: 0.25      # m/s^2
    force_ceiling_n: 5.0  # N, the rig stops the arm itself above this
    workspace_min_m: [0.25, -0.30, 0.15]   # TCP box in the base frame: measure it on site
    workspace_max_m: [0.75, 0.30, 0.60]
    sensor_max_age_s: 0.3
  home_position_m: [0.45, 0.0, 0.45]
  home_rpy_rad: [3.14159265, 0.0, 0.0]    # fingers pointing down
  mount:
    tcp_to_moe_m: [0.0, 0.0, 0.0]
    finger_length_m: 0.08
  real:
    arm:
      host: 192.168.1.102             # the controller (pendant: Settings > System > Network)
      rtde_frequency_hz: -1           # -1: the controller's rate (500 Hz on e-Series)
      connect_timeout_s: 2.0
      connect_attempts: 3
      retry_delay_s: 1.0
      check_dashboard: true
      tcp_offset_m: [0.0, 0.0, 0.06]  # flange to TCP (the MOE base), m
      tcp_offset_rotvec_rad: [0.0, 0.0, 0.0]
      payload_kg: 0.40                # MOE + servos + D405 + mount: weigh it
      payload_cog_m: [0.0, 0.0, 0.04]
      watchdog_min_hz: 10.0           # the controller stops the arm if we go quiet for 0.1 s
      stop_decel_mps2: 2.0
    tendons:
      port: /dev/ttyUSB0              # prefer /dev/serial/by-id/usb-FTDI_..._U2D2-if00-port0
      baud_rate: 1000000              # set on the servos with Dynamixel Wizard (factory: 57600)
      servo_ids: [1, 2, 3, 4]         # [finger 0 x, finger 0 y, finger 1 x, finger 1 y]
      spool_radius_m: 0.005
      zero_ticks: [2048, 2048, 2048, 2048]   # present position with the tendons at rest
      direction: [1, 1, 1, 1]
      min_displacement_m: [-0.008, -0.008, -0.008, -0.008]
      max_displacement_m: [0.008, 0.008, 0.008, 0.008]
      current_limit_a: 0.8
      operating_mode: current_based_position
    camera:
      serial: ""                      # the D405's serial (rs-enumerate-devices -s); "": the only one
      width_px: 848
      height_px: 480
      fps: 30
      tcp_to_cam_m: [0.0, -0.065, -0.045]    # hand-eye calibration: camera in the TCP frame
      tcp_to_cam_rpy_rad: [-0.5764, 0.0, 0.0]
    camera_backend: realsense
perception:
  backend: moecare
  task: haircare
run:
  out_root: runs
  max_duration_s: 1800    # s
  background: thread      # perception off the control loop, so the watchdog is kicked on time
