tree: probe_loop
description: probe n times with a retry per probe, then reconstruct
parameters:
  n_probes: 3
  force_limit_n: 3.0
  press_speed_mps: 0.005
  posture_m: [0.0, 0.001, 0.0, -0.001]
subtrees:
  probe_cycle: subtrees/probe_cycle.yaml
root:
  sequence:
    children:
      - skill: move_home
      - skill: set_fingers
        with: {displacement_m: $posture_m}
      - repeat:
          name: probes
          times: $n_probes
          child:
            retry:
              times: 2
              child:
                subtree: probe_cycle
                with: {force_limit_n: $force_limit_n, press_speed_mps: $press_speed_mps}
      - selector:
          memory: false
          children:
            - skill: surface_converged
            - succeed: {child: {skill: wait, with: {seconds: 0.5}}}
      - skill: reconstruct_surface
      - skill: save_results
