"""The `sim` rig: a simulated UR5e carrying MOE over a simulated subject, with a wrist D405.

Every `step(dt_s)` advances simulated time (nothing else does), moves the TCP along its
straight-line trapezoidal profile, servos the tendons, re-solves both fingers against the
subject (warm-started; the contact is skipped while the subject is out of reach of the
fingers), feeds the contact wrench through the wrist-sensor model and checks the force ceiling
(`SafeArm.watch`). The camera renders lazily: frames are taken at the camera's frame rate and
rendered when their pixels are first read (the force guard reads only their stamps).

Default placement (SubjectConfig.pose): the head centre 0.5 m in front of the robot base (+x),
0.165 m above the base plane (the table) so the neck rests on it, face turned away from the
robot; the home pose (0.45, 0, 0.45) m with the TCP z axis down puts the fingertips ~10 cm
above the scalp. The TCP sits `flange_to_tcp_m` off the flange; MOE sits at `T_tcp_moe`.

Ground truth (the bald surface, the task region, the true contacts) lives in
`SimRig.ground_truth` only; `arm`, `tendons` and `camera` hold sensor-side state only.

Modules: `config` (the settings), `arm`, `tendons`, `camera`, and `rig` (the whole,
`SimRig`). This package face imports none of them, so that a config loads without the
simulator.
"""
