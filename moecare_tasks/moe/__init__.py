"""The MOE finger model: its silicone fingers as a finite-element mesh (`finger_mesh`), the
quasi-static solver (`fem`) and the two-finger model with tendons, markers and contact
(`moe_model`).

The simulator simulates the MOE with it, and perception predicts the fingers' free shapes and
takes its template from it, on the simulated and the real rig alike; so it lives apart from the
simulator (`moecare_tasks.sim`), which the real rig never imports.
"""
