"""The application config: YAML validated into typed objects.

`configs/sim.yaml` is the default. A file may extend a base (`extends: sim.yaml`, see
moecare_tasks.config_source). Every key carries its unit when it is not obvious; unknown
keys are errors with file:line; `--set a.b=value` overrides any key from the command line.
It is made of the rigs', the simulator's and perception's own config classes, so it imports
them: the application's floor, above theirs (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import yaml

from moecare_tasks.config_source import load_config_node
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.rigs.interfaces import MountConfig, SafetyLimits, pose_from
from moecare_tasks.rigs.mock import MockRigConfig
from moecare_tasks.rigs.real import RealRigConfig
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.sim.settings import SubjectConfig
from moecare_tasks.typed_yaml import apply_overrides, build
from perception.contact_model import ContactModelConfig
from perception.keypoints import KeypointConfig
from perception.marker_tracking import TrackingConfig
from perception.surface_service import SurfaceServiceConfig

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO_ROOT / "configs" / "sim.yaml"


@dataclass(frozen=True)
class LimitsConfig(SafetyLimits):
    """The rig's own safety limits, each at most its hard maximum (see
    moecare_tasks.rigs.interfaces.SafetyLimits and HARD_MAXIMA)."""


@dataclass(frozen=True)
class RigConfig:
    """Which rig backend runs, how fast it is ticked, and its limits and home pose.

    Attributes:
        backend: 'sim' (the embedded simulator, default), 'mock' (scripted, for tests) or
            'real' (the UR arm, MOE servos and D405 of `real`).
        tick_hz: behaviour-tree tick and control rate, Hz.
        home_position_m, home_rpy_rad: the home TCP pose in the base frame.
    """

    backend: Literal["sim", "mock", "real"] = "sim"
    tick_hz: float = 50.0
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    home_position_m: tuple[float, float, float] = (0.45, 0.0, 0.45)
    home_rpy_rad: tuple[float, float, float] = (math.pi, 0.0, 0.0)
    mount: MountConfig = field(default_factory=MountConfig)
    mock: MockRigConfig = field(default_factory=MockRigConfig)
    real: RealRigConfig = field(default_factory=RealRigConfig)

    def __post_init__(self) -> None:
        if not 1.0 <= self.tick_hz <= 1000.0:
            raise ValueError("tick_hz must be within [1, 1000] Hz")

    @property
    def home_T_base_tcp(self) -> np.ndarray:
        return pose_from(self.home_position_m, self.home_rpy_rad)


@dataclass(frozen=True)
class PerceptionConfig:
    """Which perception service the skills call.

    Attributes:
        backend: 'moecare' (the pipeline, default) or 'mock' (a geometric stand-in for tests
            and dry runs).
        task: the task: its prior (canonical head, nominal arm) and region (scalp, arm).
        contact: the contact estimator: 'dgcnn' (the network trained in simulation, which
            also estimates the force; default) or 'tip' (the fitted surface furthest along the
            approach, no training).
        contact_model: the network's checkpoint, device and threshold.
        smoothness: ARAP rotation-smoothness weight.
        keypoints, tracking: marker detection and identification.
        surface: the surface model (method, GP, registration, reconstruction, selection).
        template: a finger-template calibration (`moecare calibrate template`) to fit instead
            of the nominal template: its marker positions, finger length, stiffness and
            camera-to-MOE transform; None: the nominal template.
        contact_offset: a contact-offset calibration (`moecare calibrate contact-offset
            --save FILE`) whose offset replaces `surface.contact_offset_m`; refused when made
            for another contact estimator, hair or template. None: `surface.contact_offset_m`.
    """

    backend: Literal["mock", "moecare"] = "moecare"
    task: Literal["haircare", "dressing"] = "haircare"
    contact: Literal["tip", "dgcnn"] = "dgcnn"
    contact_model: ContactModelConfig = field(default_factory=ContactModelConfig)
    smoothness: float = 0.01
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    surface: SurfaceServiceConfig = field(default_factory=SurfaceServiceConfig)
    template: Path | None = None
    contact_offset: Path | None = None


@dataclass(frozen=True)
class RunConfig:
    """How a run is executed and where it is written.

    Attributes:
        out_root: folder under which each run gets its own folder.
        max_duration_s: the run is stopped (and retracted) after this much rig time, s.
        progress: print progress while running.
        background: 'inline' runs perception work at once (deterministic, simulated rigs);
            'pipelined' runs it during a later control step, beside a simulated rig's
            finger solve in a process of its own (deterministic, on two cores; its results
            `pipeline_latency_steps` control periods later,
            `moecare_tasks.background.PipelinedWork`); 'thread' runs it in a worker thread
            (real rigs).
        pipeline_latency_steps: with 'pipelined', the control step that runs the work,
            counted from the tick that asked for it (1: the next); from 2 on, the simulated
            camera renders a frame the work will read in the periods between, in a process of
            its own.
    """

    out_root: Path = Path("runs")
    max_duration_s: float = 3600.0
    progress: bool = True
    background: Literal["inline", "pipelined", "thread"] = "inline"
    pipeline_latency_steps: int = 1

    def __post_init__(self) -> None:
        if self.max_duration_s <= 0:
            raise ValueError("max_duration_s must be positive")
        if not 1 <= self.pipeline_latency_steps <= 50:
            raise ValueError(
                f"pipeline_latency_steps must be within [1, 50], not {self.pipeline_latency_steps}"
            )


@dataclass(frozen=True)
class AppConfig:
    """The whole config file.

    Attributes:
        rig: backend, rate, limits, home pose, mount.
        subject: the person in front of the simulated rig (head, arm, or a mesh file).
        moe: the MOE as drawn (finger geometry, stiffness, markers): the simulator builds it
            (varied by `sim.variation`) and perception fits it (or the calibration that
            `perception.template` names), on every rig.
        sim: the simulator (camera, wrist sensor, servos, variation).
        perception: which perception service runs and its settings.
        run: how runs execute and where they are written.
    """

    rig: RigConfig = field(default_factory=RigConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    moe: MoeParams = field(default_factory=MoeParams)
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    run: RunConfig = field(default_factory=RunConfig)


def load_config(
    path: str | Path | None = None, overrides: dict[str, str] | None = None
) -> AppConfig:
    """Load and validate a config file (default configs/sim.yaml) with `--set` overrides.

    Raises:
        InputError: the file or an override is invalid (names file, line and what is valid).
    """
    path = Path(path) if path else DEFAULT_CONFIG
    node = load_config_node(path)
    if overrides:
        node = apply_overrides(node, overrides)
    return build(AppConfig, node, path)


def _plain(value: object) -> object:
    """A config value as YAML writes it: tuples as lists, paths as strings."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    return value


def dump_config(config: AppConfig, source: str = "") -> str:
    """YAML of the resolved config (every key, overrides applied); `load_config` reads it back
    to an equal config. `source` names where it came from, for the header comment."""
    origin = f", from {source}" if source else ""
    header = f"# the config as run{origin}: every key, overrides applied\n"
    body = yaml.safe_dump(
        _plain(dataclasses.asdict(config)), sort_keys=False, default_flow_style=None, width=100
    )
    return header + body
