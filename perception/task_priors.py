"""The task priors in the subject frame: the canonical head for haircare, a nominal adult arm
for dressing."""

from __future__ import annotations

import numpy as np

from perception.priors import ElbowArmPrior, MeshPrior, SdfPrior

NOMINAL_ARM = {
    "upper_length_m": 0.5 * (0.28 + 0.34),
    "forearm_length_m": 0.5 * (0.23 + 0.28),
    "shoulder_radius_m": 0.5 * (0.045 + 0.058),
    "elbow_radius_m": 0.5 * (0.034 + 0.042),
    "wrist_radius_m": 0.5 * (0.024 + 0.030),
    "elbow_flexion_rad": 0.5 * (0.0 + 1.0),
}
"""The middle of the adult ranges (m, rad): shoulder to elbow 0.28-0.34 m, elbow to wrist
0.23-0.28 m, radii 45-58 mm at the shoulder, 34-42 mm at the elbow and 24-30 mm at the wrist,
elbow flexion 0-1 rad (the simulator draws its arms from the same ranges)."""


def task_prior(
    task: str, head_subject_frame: tuple[np.ndarray, np.ndarray] | None = None
) -> SdfPrior:
    """The canonical prior of a task in the subject frame: for 'haircare' the head mesh given
    (vertices m, faces), for 'dressing' the nominal adult arm."""
    if task == "haircare":
        if head_subject_frame is None:
            raise ValueError("the haircare prior needs the canonical head (vertices, faces)")
        return MeshPrior(*head_subject_frame)
    arm = NOMINAL_ARM
    radii = (arm["shoulder_radius_m"], arm["elbow_radius_m"], arm["wrist_radius_m"])
    return ElbowArmPrior(
        arm["upper_length_m"], arm["forearm_length_m"], radii, arm["elbow_flexion_rad"]
    )
