"""The simulated camera rendering in a process of its own: the pixels of rendering here, frame
for frame, rendered from when a reader asks for them ahead; its time counted; close ends it."""

from __future__ import annotations

import numpy as np

from moecare_tasks.rigs.interfaces import SafetyLimits
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.rig import SimRig
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig
from tests.test_sim_rig import HOME, MOE, pose, scalp_top, up


def test_frames_rendered_in_the_camera_process_are_those_rendered_here():
    config = SimRigConfig(camera=CameraConfig().resized(106, 60))
    haired = SubjectConfig(n_hair_strands=200)
    here, there = (
        SimRig(config, SafetyLimits(), pose(HOME), subject=haired, moe=MOE, render_process=p)
        for p in (False, True)
    )
    try:
        assert there.camera.cpu_time_s == 0.0
        target = pose(scalp_top(here) + up(MOE.finger.length_m + 0.01))
        pairs = []
        for rig in (here, there):
            rig.arm.move_linear(target, 0.1, 0.5)
        for step in range(40):
            frame_here, asked = here.camera.latest(), there.camera.latest()
            asked.prefetch()  # rendered there while the rig steps on
            for rig in (here, there):
                rig.step(0.02)
            if step % 4 == 0:
                pairs.append((frame_here, asked))
        assert len({id(a) for _, a in pairs}) == len(pairs)  # a new frame each time
        for frame_here, asked in pairs:
            np.testing.assert_array_equal(frame_here.color, asked.color)
            np.testing.assert_array_equal(frame_here.depth_m, asked.depth_m)
        # A frame asked for while another renders: that one is collected first, both kept.
        asked_pairs = []
        for _ in range(2):
            frame_here, asked = here.camera.latest(), there.camera.latest()
            asked.prefetch()
            asked_pairs.append((frame_here, asked))
            while there.camera.latest() is asked:
                for rig in (here, there):
                    rig.step(0.02)
        assert asked_pairs[0][1].rendered and not asked_pairs[1][1].rendered
        for frame_here, asked in asked_pairs:
            np.testing.assert_array_equal(frame_here.color, asked.color)
        assert there.camera.cpu_time_s > 0 and there.helper_cpu_s >= there.camera.cpu_time_s
        assert (here.camera.latest().color != pairs[0][0].color).any()  # the view changed
    finally:
        here.close()
        there.close()
    assert not there.camera._server.alive
