"""Rerun recordings of a run (the optional `[viz]` extra, rerun-sdk; rerun's own archetypes).

`moecare run ... --rerun FILE.rrd` records the run as it goes (`live.RerunRecorder`, a runner
observer); `moecare view RUN_DIR` builds the same recording from a finished run folder
(`from_folder.record_folder`), with what the folder holds. Open either with `rerun FILE.rrd`.

One timeline, `rig_time`: the rig clock, s. Entity paths (base frame, m, N; `scene` names them):

    world                          the robot base frame (z up)
    world/tcp                      the TCP pose (T_base_tcp)
    world/tcp/moe                  the MOE base on the TCP (T_tcp_moe)
    world/tcp/moe/fingers          both fitted finger meshes (MOE frame)        [live]
    world/tcp/camera               the wrist camera (T_tcp_cam, pinhole)        [live]
    world/tcp/camera/color         its colour image                             [live]
    world/tcp/camera/depth         its depth image (m)                          [live]
    world/tcp/camera/markers       detected markers in the image, by identity   [live]
    world/markers                  the same markers in the base frame           [live]
    world/tcp_path                 the TCP's path so far
    world/fingertips               the fingertips (trajectory.npz)
    world/probes/targets           the probe targets, by probe number
    world/contacts/conditioned     the contact points the surface model took, by probe
    world/contacts/estimate        the latest contact estimate while pressing   [live]
    world/surface/estimate         the surface estimate after each update, coloured by its
                                   standard deviation (0 to 10 mm, viridis)     [live]
    world/surface/reconstruction   the final surface, coloured by its error to the truth
                                   (simulated rig) or by its standard deviation
    world/truth/surface            the true surface (simulated rig)
    world/truth/contacts           the true contact points (simulated rig)      [live]
    world/truth/fingertips         the true fingertips (trajectory.npz)
    force/wrist                    the wrist sensor's force magnitude, N
    force/deformation              the force from the fingers' deformation, N
    force/true                     the true contact force (simulated rig), N
    force/limit                    the tree's force limit, N
    tree/status                    the tree's status changes (text log)
    tree/events                    probes begun and ended, safety stops (text log)

[live]: only in a recording made while running (the run folder does not keep it).
"""

from __future__ import annotations

import importlib.util

from moecare_tasks.errors import InputError

INSTALL_HINT = "pip install -e .[viz]"


def require_rerun(flag: str) -> None:
    """Raise an InputError naming `flag` and what to install when rerun-sdk is missing."""
    if importlib.util.find_spec("rerun") is None:
        raise InputError(
            f"{flag} needs rerun-sdk, which is not installed", hint=f"install it: {INSTALL_HINT}"
        )
