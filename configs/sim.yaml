# The default config: the embedded simulator. A UR5e with MOE over a simulated head with a
# 5 mm hair layer; the wrist D405 is rendered; the add-on wrist F/T sensor is modelled.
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
  kind: head                # head | arm | mesh (with `mesh: PATH`, metres)
  seed: 1
  hair_thickness_m: 0.005   # m, 0 = bald
  # Hair on the silicone fingers: dry hair's reported friction coefficients are a few tenths
  # (lower along the cuticle than against it), an elastomer counterface on the high side;
  # 0.3 is taken (README: the simulator's hair). Lagged Coulomb friction in the finger solve.
  friction_coefficient: 0.3
  tangles:
    n_tangles: 12           # knots that catch a combing finger, denser towards the nape
perception:
  backend: moecare          # moecare (the pipeline) | mock (geometric stand-in)
  task: haircare
  # The 5 mm hair's contact offset (friction 0.3) for the shipped network and the nominal
  # template, measured on the head form (`moecare calibrate contact-offset --save FILE`);
  # another hair, friction, contact estimator or template refuses it: calibrate that one, or
  # set this to null (calibrations/contact_offset_hair_5mm.json: the frictionless hair).
  contact_offset: calibrations/contact_offset_hair_5mm_friction_0.3.json
run:
  out_root: runs
  max_duration_s: 3600      # s of rig time
  # Perception during a later control step, beside the fingers' solve in a process of its
  # own: two cores busy, each result pipeline_latency_steps control periods late (as on the
  # real rig, where it takes time too), the same on any machine. inline: at once, one core,
  # no latency.
  background: pipelined
  # 2: 40 ms at 50 Hz ticks; the camera renders a frame perception will read in the period
  # between, in a process of its own (1: no time between, so it renders in this process).
  pipeline_latency_steps: 2
