# Dressing on the embedded simulator: a UR5e with MOE over a simulated adult arm under a loose
# gown; the wrist D405 is rendered; the add-on wrist F/T sensor is modelled.
# `moecare run dressing` picks it (the tree names it); `--config` overrides.
rig:
  backend: sim
  tick_hz: 50               # Hz, tree ticks and control steps
  limits:
    speed_mps: 0.1          # m/s
    accel_mps2: 0.5         # m/s^2
    force_ceiling_n: 8.0    # N, the rig stops the arm itself above this
    workspace_min_m: [0.1, -0.5, 0.05]
    workspace_max_m: [0.9, 0.5, 0.8]
    sensor_max_age_s: 0.5   # s
  home_position_m: [0.45, 0.0, 0.45]
  home_rpy_rad: [3.14159265, 0.0, 0.0]    # TCP z (the fingers) pointing down
  mount:
    tcp_to_moe_m: [0.0, 0.0, 0.0]
    finger_length_m: 0.08
sim:
  camera:                   # the D405 at 424x240 (its lower mode; a quarter of the render cost)
    width_px: 424
    height_px: 240
    fx_px: 215.0
    fy_px: 215.0
    cx_px: 212.0
    cy_px: 120.0
subject:
  kind: arm                 # head | arm | mesh (with `mesh: PATH`, metres)
  seed: 1
  gown: true
perception:
  backend: moecare          # moecare (the pipeline) | mock (geometric stand-in)
  task: dressing
  # The tip rule's contacts, not the network's: on the arm bench (10 active probes) the tip
  # rule's surface came within 5.22 mm avg (3.91 over the covered part) and the network's
  # one-vertex-a-probe points within 13.38 mm: too few points to place the bending arm prior.
  contact: tip
run:
  out_root: runs
  max_duration_s: 3600      # s of rig time
  background: inline
