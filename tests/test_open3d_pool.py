"""open3d's thread pool follows OMP_NUM_THREADS (`perception.open3d_pool`): no TBB workers
beside a single-threaded process, in it or in a process forked from it."""

import os
import subprocess
import sys
import textwrap

import pytest

from perception.open3d_pool import pool_limit


@pytest.mark.parametrize(
    ("value", "limit"), [("1", 1), ("4", 4), (" 2 ", 2), ("0", 0), ("", 0), ("two", 0), ("-1", 0)]
)
def test_the_limit_is_omp_num_threads_when_it_is_a_positive_integer(value, limit):
    assert pool_limit({"OMP_NUM_THREADS": value}) == limit


def test_no_limit_without_omp_num_threads():
    assert pool_limit({}) == 0


CASTS = textwrap.dedent(
    """
    import os
    import numpy as np
    from perception.open3d_pool import o3d

    def threads():
        return len(os.listdir("/proc/self/task"))

    def cast():
        scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.geometry.TriangleMesh.create_sphere(resolution=60)
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(mesh.triangles, np.uint32)),
        )
        rays = np.zeros((200_000, 6), np.float32)
        rays[:, 2], rays[:, 3:] = 5.0, np.random.default_rng(0).normal(size=(200_000, 3))
        scene.cast_rays(o3d.core.Tensor(rays))
        scene.compute_closest_points(o3d.core.Tensor(rays[:20_000, :3]))

    cast()
    print("parent", o3d.utility.get_max_threads(), threads())
    pid = os.fork()
    if pid == 0:
        cast()
        print("child", o3d.utility.get_max_threads(), threads(), flush=True)
        os._exit(0)
    os.waitpid(pid, 0)
    """
)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
def test_one_thread_means_no_tbb_workers_here_or_in_a_fork():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", CASTS], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["parent", "1", "1", "child", "1", "1"]
