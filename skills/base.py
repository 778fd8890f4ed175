"""The skill base class: typed parameters, declared blackboard keys, a registry.

A skill is a py_trees behaviour that declares

- `PARAMS`: its parameters, each a `Param` (type, unit, default, range), validated when a tree
  is loaded so that nothing moves before every value is known to be valid;
- `READS` / `WRITES`: the blackboard keys it reads and writes, with a description each;
  `NEEDS`: the keys among `READS` it cannot run without (a tree that may start the skill
  before one is written does not load, see moecare_tasks.data_flow); `CLEARS`: the keys among
  `WRITES` it resets to nothing.

Skills get the rig, the perception service and the run recorder from a `SkillContext` given at
construction; they never know whether the rig is simulated or real.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import py_trees

from moecare_tasks.rigs.interfaces import Rig
from perception.service import PerceptionService
from skills.keys import PROBE_FAILURE

REQUIRED = object()
"""Sentinel default of a parameter that a tree must give."""


@dataclass(frozen=True)
class Param:
    """A skill parameter's declaration.

    Attributes:
        type: one of float, int, bool, str, list (a list of floats).
        default: the value when a tree gives none; `REQUIRED` if it must be given.
        unit: SI unit, shown in the catalogue ('' when dimensionless).
        min, max: inclusive bounds for numbers (None: unbounded).
        choices: the allowed values of a string parameter.
        length: the required length of a list parameter.
        doc: one line for the catalogue.
    """

    type: type
    default: Any = REQUIRED
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None
    doc: str = ""

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def describe_type(self) -> str:
        if self.type is list:
            return f"list[float] of {self.length}" if self.length else "list[float]"
        return self.type.__name__

    def describe_range(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        if self.min is None and self.max is None:
            return ""
        lo = "-inf" if self.min is None else f"{self.min:g}"
        hi = "inf" if self.max is None else f"{self.max:g}"
        return f"[{lo}, {hi}]"

    def validate(self, value: Any) -> Any:
        """Return `value` converted to the declared type.

        Raises:
            ValueError: wrong type, out of range or not among the choices; the message says
                what would be valid.
        """
        if self.type is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"expected a number, got {_show(value)}")
            value = float(value)
        elif self.type is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"expected an integer, got {_show(value)}")
        elif self.type is bool:
            if not isinstance(value, bool):
                raise ValueError(f"expected true or false, got {_show(value)}")
        elif self.type is str:
            if not isinstance(value, str):
                raise ValueError(f"expected a string, got {_show(value)}")
            if self.choices and value not in self.choices:
                raise ValueError(f"'{value}' is not one of {', '.join(self.choices)}")
        elif self.type is list:
            if not isinstance(value, list) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in value
            ):
                raise ValueError(f"expected a list of numbers, got {_show(value)}")
            if self.length is not None and len(value) != self.length:
                raise ValueError(f"expected {self.length} numbers, got {len(value)}")
            value = [float(v) for v in value]
        if self.type in (float, int):
            unit = f" {self.unit}" if self.unit else ""
            if self.min is not None and value < self.min:
                raise ValueError(f"{value}{unit} is below the minimum {self.min:g}{unit}")
            if self.max is not None and value > self.max:
                raise ValueError(f"{value}{unit} is above the maximum {self.max:g}{unit}")
        return value


def _show(value: Any) -> str:
    return "null" if value is None else f"{type(value).__name__} {value!r}"


class Recorder(Protocol):
    """What skills report to the run (implemented by the runner's run folder)."""

    def begin_probe(self, target: Any) -> int:
        """Open probe record i (returned) for a target."""
        ...

    def end_probe(self, ok: bool, reason: str, contacts_base_m: Any) -> None:
        """Close the open probe record and flush the run folder (nothing if none is open)."""
        ...

    def event(self, kind: str, **fields: Any) -> None:
        """Append one event to the run log."""
        ...

    def set_result(self, key: str, value: Any) -> None:
        """Record a figure or artefact for metrics.json."""
        ...

    def flush(self) -> None:
        """Write everything recorded so far to the run folder."""
        ...

    def failed_probes(self) -> int:
        """How many probes have failed so far."""
        ...

    def n_contact_probes(self) -> int:
        """How many probes so far conditioned the surface on at least one contact point."""
        ...


@dataclass
class SkillContext:
    """What every skill may use.

    Attributes:
        rig: the rig, seen through its interfaces only.
        perception: the perception service.
        recorder: the run's recorder.
        submit: runs a callable in the background and returns its Future (long work is
            started in `initialise()` and polled in `update()`).
        T_tcp_moe: pose of the MOE base in the TCP frame.
        finger_length_m: distance from the MOE base to the fingertips along its z axis.
        home_T_base_tcp: the home pose.
    """

    rig: Rig
    perception: PerceptionService
    recorder: Recorder
    submit: Callable[..., Future]
    T_tcp_moe: Any
    finger_length_m: float
    home_T_base_tcp: Any


class Skill(py_trees.behaviour.Behaviour):
    """Base of every registered skill.

    Subclasses set `NAME`, `PARAMS`, `READS`, `WRITES` (and `TOUCHES_PERSON` or override
    `is_guard` where they apply) and a one-line class docstring, and implement the py_trees
    hooks. `update()` must not block; `terminate()` must stop anything the skill started.
    """

    NAME: ClassVar[str]
    TOUCHES_PERSON: ClassVar[bool] = False
    """The skill moves the fingers into a person (press, and the care motions): a tree is
    refused at load time unless it runs under a `parallel` beside a guard (`is_guard`)."""
    PARAMS: ClassVar[dict[str, Param]] = {}
    READS: ClassVar[dict[str, str]] = {}
    WRITES: ClassVar[dict[str, str]] = {}
    NEEDS: ClassVar[frozenset[str]] = frozenset()
    CLEARS: ClassVar[frozenset[str]] = frozenset()
    PHASE: ClassVar[str | None] = None
    """What the arm is doing while this skill runs (`travel`, `approach`, `press`, `stroke`,
    `pat`, `dress`, `retract`, ...), for the run's trajectory; None for skills that do not move."""

    def __init__(self, name: str, context: SkillContext, **params: Any):
        super().__init__(name=name)
        self.context = context
        self.params = self.resolve_params(params)
        self.blackboard = self.attach_blackboard_client(name=name)
        for key in self.READS:
            self.blackboard.register_key(key=key, access=py_trees.common.Access.READ)
        for key in self.WRITES:
            self.blackboard.register_key(key=key, access=py_trees.common.Access.WRITE)

    def phase(self) -> str | None:
        """The motion phase now (`PHASE` unless the skill moves through several)."""
        return self.PHASE

    @classmethod
    def is_guard(cls, params: dict[str, Any]) -> bool:
        """Whether the skill, with these parameters, is a guard: it stays RUNNING while all
        is well and stops the arm and fails when a reading is over the limit or stale, so it
        belongs beside other nodes in a parallel, whose siblings it then stops."""
        return False

    @classmethod
    def resolve_params(cls, given: dict[str, Any]) -> dict[str, Any]:
        """Validated parameters with defaults filled in.

        Raises:
            ValueError: an unknown or missing parameter, or an invalid value.
        """
        unknown = set(given) - set(cls.PARAMS)
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)} for skill {cls.NAME}")
        resolved = {}
        for key, spec in cls.PARAMS.items():
            if key in given:
                resolved[key] = spec.validate(given[key])
            elif spec.required:
                raise ValueError(f"skill {cls.NAME} needs parameter '{key}'")
            else:
                resolved[key] = spec.default
        return resolved

    def read(self, key: str, default: Any = None) -> Any:
        """A blackboard value this skill declared in READS, or `default` if it is unset."""
        return self.blackboard.get(key) if self.blackboard.exists(key) else default

    def write(self, key: str, value: Any) -> None:
        """Set a blackboard value this skill declared in WRITES."""
        self.blackboard.set(key, value, overwrite=True)

    def fail_probe(self, message: str) -> py_trees.common.Status:
        """Fail with `message`, recording it as the probe's failure unless one came first
        (the first cause wins: a tripped guard is not overwritten by the press it stopped).
        Needs PROBE_FAILURE in WRITES."""
        self.feedback_message = message
        if not self.read(PROBE_FAILURE):
            self.write(PROBE_FAILURE, message)
        return py_trees.common.Status.FAILURE


REGISTRY: dict[str, type[Skill]] = {}


def register(cls: type[Skill]) -> type[Skill]:
    """Class decorator: add a skill to the registry under its NAME."""
    if cls.NAME in REGISTRY and REGISTRY[cls.NAME] is not cls:
        raise ValueError(f"skill name {cls.NAME!r} registered twice")
    if not set(cls.READS) >= cls.NEEDS or not set(cls.WRITES) >= cls.CLEARS:
        raise ValueError(f"skill {cls.NAME}: NEEDS must be among READS, CLEARS among WRITES")
    REGISTRY[cls.NAME] = cls
    return cls


def get_skill(name: str) -> type[Skill] | None:
    """The registered skill class called `name`, or None."""
    return REGISTRY.get(name)
