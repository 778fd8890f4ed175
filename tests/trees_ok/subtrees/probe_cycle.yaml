tree: probe_cycle
description: one probe - select, approach, guarded press, retract always
parameters:
  force_limit_n: 3.0
  press_speed_mps: 0.005
root:
  ensure:
    child:
      sequence:
        children:
          - skill: select_probe
          - skill: probe
          - parallel:
              name: guarded press
              policy: one
              children:
                - skill: check_force
                  with: {force_limit_n: $force_limit_n}
                - skill: press
                  with: {speed_mps: $press_speed_mps}
    cleanup: {skill: retract}
