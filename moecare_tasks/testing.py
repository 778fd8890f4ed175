"""Test your own trees with pytest: a pytest plugin (registered as `moecare`) with one fixture.

    def test_my_tree(moecare_session):
        session = moecare_session("trees/three_on_the_forehead.yaml", overrides={"n_probes": 2})
        session.script("press", "real", "failure")      # the second press fails
        session.on_start("press", lambda s: s.force_spike(5.0, duration_s=0.2))
        assert session.run() == "success"
        assert session.metrics["n_probes_failed"] == 1
        assert any(e["event"] == "guard_tripped" for e in session.events)

`moecare_session(tree, config=None, overrides=None, rig="mock")` validates and builds the run
(an invalid tree raises `InputError` with file:line, as `moecare run` reports it) into the
test's temporary folder and returns a `TreeSession`. Outside pytest, `TreeSession` works on
its own. pytest finds the fixture through the `pytest11` entry point; without the package
installed, `pytest -p moecare_tasks.testing` loads it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    import py_trees
    from py_trees.common import Status

    from skills.base import Skill

# The plugin loads in every pytest run of an environment that has this package: the
# application is imported only when a test makes a session.
MOCK_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "mock.yaml"
OUTCOMES = ("real", "success", "failure", "running")
"""What a scripted skill does in one activation: its own work, or end so at its first tick."""


class TreeSession:
    """One run of a tree, prepared for a test: scripted outcomes and faults, then `run()`.

    Args:
        tree: a tree file, or a name in trees/ (haircare, dressing).
        out_dir: the run folder.
        config: a config file (default: configs/mock.yaml on the mock rig, else the tree's).
        overrides: `--set` pairs, tree parameters and dotted config keys: {"n_probes": 2,
            "rig.tick_hz": 100}; values that are not strings are written as JSON.
        rig: the rig backend: mock (scripted, fast), sim or real.
    """

    def __init__(
        self,
        tree: str | Path,
        out_dir: str | Path,
        config: str | Path | None = None,
        overrides: dict[str, Any] | None = None,
        rig: str = "mock",
    ):
        from moecare_tasks.runner import Session

        assignments = [f"{key}={_as_text(value)}" for key, value in (overrides or {}).items()]
        if not any(a.startswith("rig.backend=") for a in assignments):
            assignments.append(f"rig.backend={rig}")
        if config is None and rig == "mock":
            config = MOCK_CONFIG
        self.runner = Session(str(tree), config, assignments, out_dir)
        self.folder = Path(self.runner.folder.path)
        self.status: str | None = None
        self.message = ""
        self._starts: list[tuple[str, Callable[[TreeSession], None]]] = []
        self._was_running: set[Any] = set()

    # ---- scripting ------------------------------------------------------------------

    def script(self, name: str, *outcomes: str) -> None:
        """Script the skills called `name` (a node name or a skill name): activation k of
        each does `outcomes[k]` (the last repeats): 'real' (its own work), 'success',
        'failure' (recorded as the probe's failure where the skill may record one) or
        'running' (until something stops it). A scripted skill still starts as usual; its
        own result is replaced, so later nodes see no outputs of a scripted success.

        Raises:
            ValueError: no skill is called `name`, or an outcome is unknown.
        """
        bad = [o for o in outcomes if o not in OUTCOMES]
        if not outcomes or bad:
            raise ValueError(f"outcomes must be some of {', '.join(OUTCOMES)}, got {outcomes}")
        matching = [b for b in self._skills() if name in (b.name, b.NAME)]
        if not matching:
            names = sorted({b.name for b in self._skills()})
            raise ValueError(f"no skill called '{name}' in the tree; skills: {', '.join(names)}")
        for behaviour in matching:
            _Scripted(behaviour, outcomes).install()

    def on_start(self, name: str, action: Callable[[TreeSession], None]) -> None:
        """Call `action(session)` each time a node called `name` starts running (after the
        tick that started it, before the rig moves on)."""
        if not any(b.name == name for b in self.runner.tree.root.iterate()):
            raise ValueError(f"no node called '{name}' in the tree")
        self._starts.append((name, action))

    def force_spike(self, force_n: float, duration_s: float, start_s: float | None = None) -> None:
        """Mock rig: push back on the fingers with `force_n` more for `duration_s` of rig
        time, from `start_s` (default now), N and s."""
        arm = self._mock_arm()
        start = self.runner.rig.clock.now() if start_s is None else start_s
        arm.config = _replace(
            arm.config,
            force_spike_n=force_n,
            force_spike_start_s=start,
            force_spike_end_s=start + duration_s,
        )

    def stale_wrench(self, after_s: float | None = None) -> None:
        """Mock rig: the wrist sensor stops updating at rig time `after_s` (default now), s."""
        arm = self._mock_arm()
        stamp = self.runner.rig.clock.now() if after_s is None else after_s
        arm.config = _replace(arm.config, wrench_stale_after_s=stamp)

    def stale_camera(self, after_s: float | None = None) -> None:
        """Mock rig: the camera stops delivering frames at rig time `after_s` (default now)."""
        self._mock_arm()
        stamp = self.runner.rig.clock.now() if after_s is None else after_s
        self.runner.rig.camera.stale_after_s = stamp

    # ---- running --------------------------------------------------------------------

    def run(self, max_ticks: int | None = None) -> str:
        """Tick the tree to its end and write the run folder; the final status: success,
        failure, timeout (the config's rig-time limit), fault (a rig fault) or interrupted
        (after `max_ticks` ticks; the arm is stopped and retracted as after Ctrl-C)."""
        if self.status is not None:
            raise RuntimeError("this session has run; make another")
        outcome = self.runner.run(max_ticks, after_tick=self._call_starts)
        self.status, self.message = outcome.status, outcome.metrics.get("message", "")
        return outcome.status

    @property
    def metrics(self) -> dict[str, Any]:
        """metrics.json of the run folder."""
        return json.loads((self.folder / "metrics.json").read_text(encoding="utf-8"))

    @property
    def events(self) -> list[dict[str, Any]]:
        """The events of log.jsonl, in order (each a dict with 'event' and 't_s')."""
        text = (self.folder / "log.jsonl").read_text(encoding="utf-8")
        return [json.loads(line) for line in text.splitlines() if line.strip()]

    def node(self, name: str) -> py_trees.behaviour.Behaviour:
        """The first behaviour called `name`."""
        return self.runner.node(name)

    def close(self) -> None:
        """End a session that never ran (stops the arm, closes the rig and the log)."""
        if self.status is None:
            self.status = "interrupted"
            self.runner.finish("interrupted", "the test ended before the run")

    # ---- helpers --------------------------------------------------------------------

    def _skills(self) -> list[Skill]:
        from skills.base import Skill

        return [b for b in self.runner.tree.root.iterate() if isinstance(b, Skill)]

    def _mock_arm(self) -> Any:
        arm = getattr(self.runner.rig, "raw_arm", None)
        if arm is None or not hasattr(arm.config, "force_spike_n"):
            raise ValueError("scripted faults need the mock rig (rig='mock')")
        return arm

    def _call_starts(self) -> None:
        from py_trees.common import Status

        running = {b.id for b in self.runner.tree.root.iterate() if b.status == Status.RUNNING}
        for behaviour in self.runner.tree.root.iterate():
            if behaviour.id in running and behaviour.id not in self._was_running:
                for name, action in self._starts:
                    if behaviour.name == name:
                        action(self)
        self._was_running = running


class _Scripted:
    """Replaces one skill's update() by scripted outcomes, one per activation."""

    def __init__(self, behaviour: Skill, outcomes: tuple[str, ...]):
        self.behaviour, self.outcomes = behaviour, outcomes
        self.activations = 0
        self.real_initialise, self.real_update = behaviour.initialise, behaviour.update

    def install(self) -> None:
        self.behaviour.initialise = self.initialise
        self.behaviour.update = self.update

    def initialise(self) -> None:
        self.current = self.outcomes[min(self.activations, len(self.outcomes) - 1)]
        self.activations += 1
        self.real_initialise()

    def update(self) -> Status:
        from py_trees.common import Status

        from skills import keys

        behaviour = self.behaviour
        if self.current == "real":
            return self.real_update()
        if self.current == "running":
            return Status.RUNNING
        if self.current == "success":
            behaviour.feedback_message = "scripted success"
            return Status.SUCCESS
        if keys.PROBE_FAILURE in behaviour.WRITES:
            return behaviour.fail_probe(f"scripted failure of {behaviour.name}")
        behaviour.feedback_message = "scripted failure"
        return Status.FAILURE


def _as_text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _replace(config: Any, **changes: Any) -> Any:
    return dataclasses.replace(config, **changes)


@pytest.fixture
def moecare_session(tmp_path: Path):
    """Factory: `moecare_session(tree, config=None, overrides=None, rig="mock")` → a
    TreeSession writing into the test's temporary folder (closed at the test's end)."""
    sessions: list[TreeSession] = []

    def make(
        tree: str | Path,
        config: str | Path | None = None,
        overrides: dict[str, Any] | None = None,
        rig: str = "mock",
    ) -> TreeSession:
        out = tmp_path / f"moecare-run{len(sessions)}"
        session = TreeSession(tree, out, config=config, overrides=overrides, rig=rig)
        sessions.append(session)
        return session

    yield make
    for session in sessions:
        session.close()
