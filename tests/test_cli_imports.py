"""The CLI's light commands load no heavy library (they must answer at once).

Each command runs in a fresh interpreter; afterwards `sys.modules` must hold none of the
libraries that take seconds to import. Not a timed test: what is imported is what costs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

HEAVY = (
    "torch",
    "open3d",
    "trimesh",
    "scipy",
    "cv2",
    "moecare_tasks.sim",
    "moecare_tasks.rigs.sim",
)

PROBE = """
import contextlib, io, json, sys
from moecare_tasks.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(sys.argv[1:])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


@pytest.mark.parametrize(
    "argv",
    [
        ["tree", "validate", "trees/haircare.yaml", "trees/dressing.yaml"],
        ["tree", "show", "haircare"],
        ["tree", "show", "dressing", "--format", "dot"],
        ["skills"],
        ["skills", "--json"],
    ],
)
def test_light_commands_import_no_heavy_library(argv):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *argv],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["code"] == 0
    loaded = [m for m in result["modules"] if any(m == h or m.startswith(h + ".") for h in HEAVY)]
    assert not loaded, f"`moecare {' '.join(argv)}` imported {loaded[:8]}"
