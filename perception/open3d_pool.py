"""open3d with its thread pool bounded as the process's other pools are: the project imports
it from here (`from perception.open3d_pool import o3d`), the simulator and the finger model
too: like `perception.poses` it reads no data, so it is a helper every floor may use.

open3d parallelises with oneTBB, which reads no ``OMP_NUM_THREADS``: left alone, every
raycasting scene's build and queries use all cores, and TBB's workers spin between calls. In a
pipelined simulated run that takes the other core from the finger solver's process, and in the
dataset's workers each worker's pool competes with the others. So open3d gets at most
``OMP_NUM_THREADS`` threads where that is set (the CLI sets 1 unless the environment says
otherwise, `moecare_tasks.cli`); unset, open3d keeps its automatic pool. The limit holds for
the whole process and for processes forked from it."""

from __future__ import annotations

import os

import open3d as o3d

__all__ = ["o3d", "pool_limit"]


def pool_limit(environ: dict[str, str] | os._Environ = os.environ) -> int:
    """The thread limit for open3d: ``OMP_NUM_THREADS`` when it is a positive integer, else 0
    (no limit)."""
    value = environ.get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) > 0 else 0


o3d.utility.set_max_threads(pool_limit())
