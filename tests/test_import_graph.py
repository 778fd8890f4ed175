"""The import graph points down (see DESIGN.md): parsed from every module's source with ast,
lazy imports inside functions included."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = ("moecare_tasks", "perception", "skills")

LOW = (
    "moecare_tasks.moe",
    "moecare_tasks.rigs",
    "moecare_tasks.sim",
    "moecare_tasks.errors",
    "moecare_tasks.canonical_head",
)
"""What rigs/ and sim/ may import of ours: each other, the finger model, the shared error type
and the canonical head (and the shared helpers, see `is_shared_helper`)."""

SHARED_HELPERS = ("poses", "open3d_pool")
"""The parts of perception that every floor uses: pure numpy pose arithmetic, and open3d with
its thread pool bounded. Neither reads data, so the simulator's ground truth stays apart."""


def is_shared_helper(module: str, names: list[str]) -> bool:
    """Whether the import takes only perception's shared helpers (`SHARED_HELPERS`)."""
    if module == "perception":
        return bool(names) and set(names) <= set(SHARED_HELPERS)
    return module in {f"perception.{name}" for name in SHARED_HELPERS}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> list[tuple[str, list[str], int]]:
    """(module, imported names, line) for every absolute import of our packages in `path`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, [alias.name for alias in node.names], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            raise AssertionError(f"{path}:{node.lineno}: use absolute imports")
    return [item for item in found if item[0].split(".")[0] in OURS]


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def violations(package: str, allowed) -> list[str]:
    bad = []
    for path in modules(package):
        for module, names, line in imports_of(path):
            if not allowed(module, names):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return bad


def test_the_graph_is_parsed():
    names = {module_name(p) for p in modules("moecare_tasks")}
    assert {"moecare_tasks.config", "moecare_tasks.rigs.sim", "moecare_tasks.wiring"} <= names
    assert any(
        m == "moecare_tasks.rigs.interfaces" for m, _, _ in imports_of(ROOT / "skills/base.py")
    )


def test_perception_imports_nothing_of_ours_but_itself():
    assert violations("perception", lambda module, _: under(module, ("perception",))) == []


def test_skills_see_rigs_only_through_their_interfaces():
    def allowed(module: str, _names: list[str]) -> bool:
        if under(module, ("skills", "perception")):
            return True
        return module == "moecare_tasks.rigs.interfaces"

    assert violations("skills", allowed) == []


@pytest.mark.parametrize(
    "package", ["moecare_tasks/rigs", "moecare_tasks/sim", "moecare_tasks/moe"]
)
def test_rigs_and_the_simulator_never_import_the_application(package):
    def allowed(module: str, names: list[str]) -> bool:
        return under(module, LOW) or is_shared_helper(module, names)

    assert violations(package, allowed) == []


def test_the_simulator_never_imports_perception():
    def allowed(module: str, names: list[str]) -> bool:
        return is_shared_helper(module, names) or not under(module, ("perception", "skills"))

    assert violations("moecare_tasks/sim", allowed) == []
    assert violations("moecare_tasks/rigs", allowed) == []
    assert violations("moecare_tasks/moe", allowed) == []


def test_the_finger_model_stands_on_its_own():
    """The finger model (what perception needs of the MOE on every rig) imports nothing of
    ours but itself and the pose helpers: not the simulator, not the rigs."""

    def allowed(module: str, names: list[str]) -> bool:
        return under(module, ("moecare_tasks.moe",)) or is_shared_helper(module, names)

    assert violations("moecare_tasks/moe", allowed) == []


def test_config_takes_only_config_types_from_rigs_and_the_simulator():
    """The rig and simulator sections of the config are declared beside their rigs; config.py
    composes them and takes nothing else from below."""
    bad = []
    for module, names, line in imports_of(ROOT / "moecare_tasks/config.py"):
        if not under(module, ("moecare_tasks.rigs", "moecare_tasks.sim")):
            continue
        for name in names:
            if not (name.endswith("Config") or name in {"SafetyLimits", "pose_from"}):
                bad.append(f"config.py:{line} imports {name} from {module}")
    assert bad == []


def test_the_canonical_head_and_the_perception_wiring_stay_off_the_simulator():
    """The real rig's perception needs the canonical head, the task priors and the finger
    model (`moecare_tasks.moe`), not the simulator."""
    head = imports_of(ROOT / "moecare_tasks/canonical_head.py")
    assert head == []
    for wiring in ("perception_setup.py", "template_calibration.py"):
        found = imports_of(ROOT / "moecare_tasks" / wiring)
        from_sim = [
            (module, line) for module, _, line in found if under(module, ("moecare_tasks.sim",))
        ]
        assert from_sim == [], wiring


def test_the_real_rigs_code_loads_no_simulator_code():
    """Loading a config, the real rig, the wiring and the perception set-up imports the
    simulator's settings types only (`sim.settings`, `rigs.sim.config`), none of its code."""
    probe = (
        "import sys, json\n"
        "import moecare_tasks.config, moecare_tasks.rigs.real, moecare_tasks.wiring\n"
        "import moecare_tasks.perception_setup\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True
    )
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    simulator = {m for m in loaded if under(m, ("moecare_tasks.sim", "moecare_tasks.rigs.sim"))}
    allowed = {
        "moecare_tasks.sim",
        "moecare_tasks.sim.settings",
        "moecare_tasks.rigs.sim",
        "moecare_tasks.rigs.sim.config",
    }
    assert simulator <= allowed, sorted(simulator - allowed)
