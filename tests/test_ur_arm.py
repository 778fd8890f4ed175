"""The UR backend against a stand-in for ur_rtde's control and receive interfaces.

The stand-in records every command and behaves like the controller where it matters: moveL
asynchronous with an async-operation status, stopL, a protective stop that halts the arm, a
dropped connection after which calls raise, and the control script's watchdog, which stops the
arm when kicks stop. Its controller time advances `cycle_s` per watchdog kick (one per rig step)
or by `advance()`. The pre-flight is tested against real sockets on 127.0.0.1; no real ur_rtde
interface is ever constructed here (its constructor cannot be bounded in-process).
"""

from __future__ import annotations

import math
import shutil
import socket
import struct
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks import runner
from moecare_tasks.rigs.dynamixel_tendons import DynamixelConfig, DynamixelTendons
from moecare_tasks.rigs.interfaces import MotionRefused, RgbdFrame, RigFault, SafetyLimits
from moecare_tasks.rigs.real import RealRig, RunClock
from moecare_tasks.rigs.recording import record
from moecare_tasks.rigs.replay_camera import ReplayCamera
from moecare_tasks.rigs.ur_arm import (
    TCP_LEVER_M,
    UrArm,
    UrConfig,
    connect_ur,
    dashboard_problem,
    pose_to_ur,
    rtde_handshake,
    ur_to_pose,
)
from tests.conftest import MOCK_CONFIG
from tests.dxl_emulator import DxlBus, EmulatedServo

HOME = np.array([[1.0, 0, 0, 0.5], [0, -1.0, 0, 0.0], [0, 0, -1.0, 0.45], [0, 0, 0, 1]])
DROPPED = "RTDEControlInterface: Could not receive data from robot..."


class FakeController:
    """The controller side shared by the control and receive stand-ins."""

    def __init__(self, T_base_tcp: np.ndarray = HOME, cycle_s: float = 0.02):
        self.pose = pose_to_ur(T_base_tcp)
        self.cycle_s = cycle_s
        self.commands: list[tuple] = []
        self.motion: tuple | None = None
        self.connected = True
        self.protective = False
        self.estop = False
        self.safety_mode = 1
        self.program_running = True
        self.force = np.zeros(6)
        self.bias = np.zeros(6)
        self.watchdog_hz: float | None = None
        self.since_kick_s = 0.0
        self.cycles_since_zero: int | None = None
        self.protective_stop_after: int | None = None
        self.drop_after: int | None = None

    def require(self) -> None:
        if not self.connected:
            raise RuntimeError(DROPPED)

    def advance(self, dt_s: float) -> None:
        """Controller time passes: motion, scripted faults, the watchdog."""
        self.since_kick_s += dt_s
        if self.watchdog_hz and self.program_running and self.since_kick_s > 1 / self.watchdog_hz:
            self.program_running, self.motion = False, None  # the script's watchdog: stop
        if self.cycles_since_zero is not None:
            self.cycles_since_zero += 1
            if self.cycles_since_zero == self.protective_stop_after:
                self.protective, self.safety_mode, self.motion = True, 3, None
            if self.cycles_since_zero == self.drop_after:
                self.connected = False
        if self.motion is None:
            return
        start, goal, slerp, length, speed, s = self.motion
        s = min(length, s + speed * dt_s)
        f = 1.0 if length < 1e-12 else s / length
        T = np.eye(4)
        T[:3, :3] = slerp([f]).as_matrix()[0]
        T[:3, 3] = start + f * (goal - start)
        self.pose = pose_to_ur(T)
        self.motion = None if f >= 1.0 else (start, goal, slerp, length, speed, s)


class FakeReceive:
    def __init__(self, ctl: FakeController):
        self.ctl = ctl

    def isConnected(self):
        return self.ctl.connected

    def getActualTCPPose(self):
        self.ctl.require()
        return list(self.ctl.pose)

    def getActualQ(self):
        self.ctl.require()
        return [0.0] * 6

    def getActualTCPForce(self):
        self.ctl.require()
        return list(self.ctl.force - self.ctl.bias)

    def isProtectiveStopped(self):
        self.ctl.require()
        return self.ctl.protective

    def isEmergencyStopped(self):
        self.ctl.require()
        return self.ctl.estop

    def getSafetyMode(self):
        self.ctl.require()
        return self.ctl.safety_mode

    def disconnect(self):
        self.ctl.commands.append(("receive.disconnect",))


class AsyncStatus:
    def __init__(self, running: bool):
        self.running = running

    def isAsyncOperationRunning(self):
        return self.running


class FakeControl:
    def __init__(self, ctl: FakeController):
        self.ctl = ctl

    def _log(self, *command) -> None:
        self.ctl.commands.append(command)
        self.ctl.require()

    def isConnected(self):
        return self.ctl.connected

    def isProgramRunning(self):
        self.ctl.require()
        return self.ctl.program_running

    def setTcp(self, pose):
        self._log("setTcp", list(pose))
        return True

    def setPayload(self, mass, cog):
        self._log("setPayload", mass, list(cog))
        return True

    def setWatchdog(self, min_hz):
        self._log("setWatchdog", min_hz)
        self.ctl.watchdog_hz = min_hz
        return True

    def kickWatchdog(self):
        self._log("kickWatchdog")
        self.ctl.since_kick_s = 0.0
        self.ctl.advance(self.ctl.cycle_s)
        return True

    def getInverseKinematicsHasSolution(self, pose, q_near):
        self.ctl.require()
        return float(np.linalg.norm(pose[:3])) <= 0.85

    def isPoseWithinSafetyLimits(self, pose):
        self.ctl.require()
        return True

    def moveL(self, pose, speed, accel, asynchronous):
        self._log("moveL", list(pose), speed, accel, asynchronous)
        if self.ctl.protective or not self.ctl.program_running:
            return False
        T0, T1 = ur_to_pose(self.ctl.pose), ur_to_pose(pose)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T0[:3, :3], T1[:3, :3]]))
        length = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        self.ctl.motion = (T0[:3, 3], T1[:3, 3], slerp, length, speed, 0.0)
        return True

    def moveJ_IK(self, pose, speed, accel, asynchronous):
        """The stand-in moves joint moves along the line too (it has no joints)."""
        accepted = self.moveL(pose, speed, accel, asynchronous)
        self.ctl.commands[-1] = ("moveJ_IK", *self.ctl.commands[-1][1:])
        return accepted

    def stopJ(self, decel):
        self._log("stopJ", decel)
        self.ctl.motion = None

    def stopL(self, decel):
        self._log("stopL", decel)
        self.ctl.motion = None

    def getAsyncOperationProgressEx(self):
        self.ctl.require()
        return AsyncStatus(self.ctl.motion is not None)

    def zeroFtSensor(self):
        self._log("zeroFtSensor")
        self.ctl.bias = self.ctl.force.copy()
        self.ctl.cycles_since_zero = 0
        return True

    def stopScript(self):
        self._log("stopScript")

    def disconnect(self):
        self.ctl.commands.append(("control.disconnect",))


def fake_connect(ctl: FakeController, config: UrConfig | None = None, clock=None) -> UrArm:
    config = config or UrConfig(host="127.0.0.1")
    receive, control = connect_ur(
        config,
        make_receive=lambda host, hz: FakeReceive(ctl),
        make_control=lambda host, hz: FakeControl(ctl),
        preflight=lambda cfg: None,
    )
    return UrArm(receive, control, config, clock)


def names(ctl: FakeController) -> list[str]:
    return [command[0] for command in ctl.commands]


def run_until_stopped(arm: UrArm, max_kicks: int = 2000) -> None:
    for _ in range(max_kicks):
        if not arm.state().moving:
            return
        arm.kick()
    pytest.fail("the move never ended")


# -- the pose boundary --------------------------------------------------------------------------


def test_pose_round_trip_through_the_rotation_vector_form():
    rng = np.random.default_rng(0)
    rotations = [*Rotation.random(20, random_state=1), Rotation.from_euler("x", math.pi)]
    for rotation in rotations:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rotation.as_matrix(), rng.uniform(-0.5, 0.5, 3)
        pose = pose_to_ur(T)
        assert len(pose) == 6 and np.linalg.norm(pose[3:]) <= math.pi + 1e-9
        np.testing.assert_allclose(ur_to_pose(pose), T, atol=1e-12)


# -- connecting -----------------------------------------------------------------------------------


def test_connect_sets_tcp_and_payload_and_the_first_kick_arms_the_watchdog():
    ctl = FakeController()
    config = UrConfig(host="127.0.0.1", payload_kg=0.45, payload_cog_m=(0, 0, 0.05))
    arm = fake_connect(ctl, config)
    assert ("setTcp", [0.0, 0.0, 0.06, 0.0, 0.0, 0.0]) in ctl.commands
    assert ("setPayload", 0.45, [0, 0, 0.05]) in ctl.commands
    assert "setWatchdog" not in names(ctl)
    arm.kick()
    arm.kick()
    assert names(ctl).count("setWatchdog") == 1 and ctl.watchdog_hz == 10.0


def test_connect_retries_a_bounded_number_of_times_and_says_what_failed():
    sleeps: list[float] = []

    def preflight(config):
        raise RigFault(f"{config.host}:30004 refused the RTDE connection")

    config = UrConfig(host="10.0.0.9", connect_attempts=3, retry_delay_s=0.5)
    with pytest.raises(RigFault, match=r"after 3 tries: 10\.0\.0\.9:30004 refused"):
        connect_ur(config, lambda h, f: None, lambda h, f: None, preflight, sleeps.append)
    assert sleeps == [0.5, 0.5]


def test_connect_succeeds_on_a_later_try():
    ctl, tries = FakeController(), []

    def flaky(config):
        tries.append(1)
        if len(tries) < 2:
            raise RigFault("did not answer")

    receive, _ = connect_ur(
        UrConfig(host="127.0.0.1"),
        lambda h, f: FakeReceive(ctl),
        lambda h, f: FakeControl(ctl),
        flaky,
        lambda s: None,
    )
    assert len(tries) == 2 and receive.isConnected()


def test_remote_control_not_enabled_is_explained():
    ctl = FakeController()

    def refuse(host, hz):
        raise RuntimeError("ur_rtde: Please enable remote control on the robot!")

    with pytest.raises(RigFault, match=r"Settings > System > Remote Control"):
        connect_ur(
            UrConfig(host="127.0.0.1", connect_attempts=1),
            lambda h, f: FakeReceive(ctl),
            refuse,
            lambda c: None,
        )
    assert ("receive.disconnect",) in ctl.commands


def test_program_not_running_after_connect_is_refused():
    ctl = FakeController()
    ctl.program_running = False
    with pytest.raises(RigFault, match="control program is not running"):
        fake_connect(ctl, UrConfig(host="127.0.0.1", connect_attempts=1))


def _server(handler) -> tuple[int, threading.Thread, socket.socket]:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)

    def serve():
        try:
            conn, _ = server.accept()
        except OSError:
            return
        with conn:
            handler(conn)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return server.getsockname()[1], thread, server


def test_preflight_nothing_listening():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with pytest.raises(RigFault, match=r"127\.0\.0\.1:\d+ refused the RTDE connection"):
        rtde_handshake("127.0.0.1", 0.5, port)


def test_preflight_against_a_server_that_accepts_but_never_answers_is_bounded():
    release = threading.Event()
    port, thread, server = _server(lambda conn: release.wait(5.0))
    with pytest.raises(RigFault, match="accepted the connection but did not answer"):
        rtde_handshake("127.0.0.1", 0.3, port)
    release.set()
    server.close()
    thread.join(2.0)


def test_preflight_handshake_accepted():
    def rtde(conn):
        size, kind = struct.unpack(">HB", conn.recv(3))
        version = conn.recv(size - 3)
        assert kind == 86 and struct.unpack(">H", version) == (2,)
        conn.sendall(struct.pack(">HBB", 4, 86, 1))

    port, thread, server = _server(rtde)
    rtde_handshake("127.0.0.1", 1.0, port)
    thread.join(2.0)
    server.close()


@pytest.mark.parametrize(
    ("answers", "expected"),
    [
        (["false", "Robotmode: RUNNING", "Safetystatus: NORMAL"], "remote control is not enabled"),
        (["true", "Robotmode: POWER_OFF", "Safetystatus: NORMAL"], "power it on"),
        (["true", "Robotmode: RUNNING", "Safetystatus: PROTECTIVE_STOP"], "PROTECTIVE_STOP"),
        (["true", "Robotmode: RUNNING", "Safetystatus: NORMAL"], None),
    ],
)
def test_dashboard_pre_flight(answers, expected):
    def dashboard(conn):
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        reader = conn.makefile("r")
        for answer in answers:
            reader.readline()
            conn.sendall(answer.encode() + b"\n")

    port, thread, server = _server(dashboard)
    problem = dashboard_problem("127.0.0.1", 1.0, port)
    thread.join(2.0)
    server.close()
    if expected is None:
        assert problem is None
    else:
        assert problem is not None and expected in problem


# -- moving ---------------------------------------------------------------------------------


def test_move_is_an_asynchronous_movel_polled_until_it_ends():
    ctl = FakeController()
    arm = fake_connect(ctl)
    goal = HOME.copy()
    goal[:3, 3] += [0.0, 0.05, -0.02]
    arm.move_linear(goal, 0.05, 0.25)
    command = ctl.commands[-1]
    assert command[0] == "moveL" and command[2:] == (0.05, 0.25, True)
    np.testing.assert_allclose(ur_to_pose(command[1]), goal, atol=1e-12)
    assert arm.state().moving
    run_until_stopped(arm)
    state = arm.state()
    assert not state.moving and state.fault is None
    np.testing.assert_allclose(state.T_base_tcp, goal, atol=1e-9)


def test_a_streamed_target_is_a_new_asynchronous_movel():
    ctl = FakeController()
    arm = fake_connect(ctl)
    goal = HOME.copy()
    goal[:3, 3] += [0.0, 0.01, 0.0]
    arm.servo_linear(goal, 0.02, 0.5)
    command = ctl.commands[-1]
    assert command[0] == "moveL" and command[2:] == (0.02, 0.5, True)
    np.testing.assert_allclose(ur_to_pose(command[1]), goal, atol=1e-12)


def test_joint_move_is_an_asynchronous_movej_ik_at_joint_speeds_under_the_tcp_limit():
    ctl = FakeController()
    arm = fake_connect(ctl)
    goal = HOME.copy()
    goal[:3, 3] += [0.05, 0.0, -0.03]
    arm.move_joint(goal, 0.05, 0.25)
    command = ctl.commands[-1]
    assert command[0] == "moveJ_IK" and command[4] is True
    assert command[2:4] == pytest.approx((0.05 / TCP_LEVER_M, 0.25 / TCP_LEVER_M))
    arm.stop()
    assert ctl.commands[-1][0] == "stopJ" and not arm.state().moving


def test_stop_sends_stopl_and_ends_the_motion():
    ctl = FakeController()
    arm = fake_connect(ctl)
    goal = HOME.copy()
    goal[2, 3] -= 0.1
    arm.move_linear(goal, 0.05, 0.25)
    arm.kick()
    arm.stop()
    assert ctl.commands[-1] == ("stopL", 2.0)
    assert not arm.state().moving


def test_unreachable_and_out_of_workspace_targets_are_refused_before_sending():
    ctl = FakeController()
    limits = SafetyLimits(workspace_max_m=(0.8, 0.8, 0.6))
    rig_arm = RealRig(fake_connect(ctl), None, None, limits).arm  # type: ignore[arg-type]
    far, high = HOME.copy(), HOME.copy()
    far[:3, 3] = [0.8, 0.5, 0.3]
    high[2, 3] = 0.7
    with pytest.raises(MotionRefused, match="out of the arm's reach"):
        rig_arm.move_linear(far, 0.05, 0.25)
    with pytest.raises(MotionRefused, match="outside the workspace"):
        rig_arm.move_linear(high, 0.05, 0.25)
    with pytest.raises(MotionRefused, match="speed"):
        rig_arm.move_linear(HOME, 0.5, 0.25)
    assert "moveL" not in names(ctl)


def test_wrench_is_the_tcp_force_and_zeroing_subtracts_the_present_reading():
    ctl = FakeController()
    arm = fake_connect(ctl)
    ctl.force = np.array([0.3, -0.2, 4.0, 0.01, 0.02, 0.0])
    wrench = arm.wrench()
    np.testing.assert_allclose(wrench.force_n, [0.3, -0.2, 4.0])
    np.testing.assert_allclose(wrench.torque_nm, [0.01, 0.02, 0.0])
    arm.zero_wrench()
    assert "zeroFtSensor" in names(ctl)
    assert arm.wrench().force_magnitude_n == 0.0


# -- faults on the real rig -----------------------------------------------------------------


class StillCamera:
    """A camera that always has a fresh blank frame (the camera is not under test here)."""

    def __init__(self, clock):
        self.clock = clock

    def latest(self) -> RgbdFrame:
        return RgbdFrame(
            np.zeros((4, 4, 3), np.uint8),
            np.zeros((4, 4), np.float32),
            np.eye(3),
            np.eye(4),
            self.clock.now(),
        )


@pytest.fixture
def servo_bus():
    with DxlBus([EmulatedServo(i) for i in (1, 2, 3, 4)]) as bus:
        yield bus


def real_rig(ctl: FakeController, bus: DxlBus) -> RealRig:
    arm = fake_connect(ctl)
    tendons = DynamixelTendons(DynamixelConfig(port=bus.port_name))
    return RealRig(arm, tendons, StillCamera(arm.clock), SafetyLimits(), arm.clock)


def start_press(rig: RealRig) -> None:
    rig.arm.zero_wrench()
    goal = HOME.copy()
    goal[2, 3] -= 0.04
    rig.arm.move_linear(goal, 0.005, 0.25)


def test_protective_stop_mid_press_stops_and_tells_the_operator(servo_bus):
    ctl = FakeController()
    ctl.protective_stop_after = 5
    rig = real_rig(ctl, servo_bus)
    start_press(rig)
    with pytest.raises(RigFault) as info:
        for _ in range(20):
            rig.step(0.002)
    assert "protective stop" in str(info.value) and "Unlock" in str(info.value)
    assert ctl.motion is None and names(ctl)[-1] == "stopL"
    state = rig.arm.state()
    assert not state.moving and "protective stop" in state.fault
    with pytest.raises(MotionRefused, match="faulted: protective stop"):
        rig.arm.move_linear(HOME, 0.02, 0.2)  # the retract is attempted and refused
    rig.step(0.002)  # reported once; stepping goes on
    rig.close()


def test_connection_dropped_mid_press_the_controller_watchdog_stops_the_arm(servo_bus):
    ctl = FakeController()
    ctl.drop_after = 4
    rig = real_rig(ctl, servo_bus)
    start_press(rig)
    with pytest.raises(RigFault, match=r"lost the RTDE connection to 127\.0\.0\.1") as info:
        for _ in range(20):
            rig.step(0.002)
    assert "restart the run" in str(info.value)
    assert names(ctl)[-1] == "stopL"  # tried, though the link is gone
    assert ctl.motion is not None  # our stopL never arrived ...
    ctl.advance(0.2)  # ... but with no kicks for 1/watchdog_min_hz the script stops the arm
    assert ctl.motion is None and not ctl.program_running
    assert not rig.arm.state().moving
    rig.close()


def test_emergency_and_safeguard_stop_messages():
    ctl = FakeController()
    arm = fake_connect(ctl)
    ctl.estop, ctl.safety_mode = True, 7
    assert "release the red button" in arm.check()
    ctl = FakeController()
    arm = fake_connect(ctl)
    ctl.safety_mode = 5
    assert "safeguard stop" in arm.check() and arm.state().fault.startswith("safeguard")


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory) -> Path:
    """A few small frames recorded from the simulated rig's camera."""
    from moecare_tasks.rigs.clock import SimClock
    from moecare_tasks.rigs.sim.config import SimRigConfig
    from moecare_tasks.rigs.sim.rig import SimRig
    from moecare_tasks.sim.settings import CameraConfig

    rig = SimRig(SimRigConfig(camera=CameraConfig().resized(64, 36)), SafetyLimits(), HOME)
    folder = tmp_path_factory.mktemp("rec") / "session"
    record(rig.camera, folder, step=lambda: rig.step(1 / 30), clock=rig.clock, n_frames=6)
    assert isinstance(rig.clock, SimClock)
    return folder


def test_a_run_on_the_real_rig_keeps_what_it_measured_after_a_protective_stop(
    tmp_path, monkeypatch, servo_bus, sim_recording
):
    """haircare on RealRig (stand-in arm, emulated servos, replayed camera): a protective stop
    during the first press ends the run as a fault; the retract is attempted; the run folder
    has its metrics and readings."""
    ctl = FakeController(cycle_s=0.02)
    ctl.protective_stop_after = 10

    def make_rig(config):
        clock = RunClock()
        arm = fake_connect(ctl, clock=clock)
        tendons = DynamixelTendons(DynamixelConfig(port=servo_bus.port_name), clock)
        camera = ReplayCamera(sim_recording, clock, loop=True)
        return RealRig(arm, tendons, camera, config.rig.limits, clock)

    config = tmp_path / "real_standin.yaml"
    shutil.copy(MOCK_CONFIG, config)
    monkeypatch.setattr(runner, "make_rig", make_rig)
    session = runner.Session(
        "haircare", config, ["rig.tick_hz=500", "run.progress=false"], tmp_path / "run"
    )
    outcome = session.run()
    assert outcome.status == "fault" and "Unlock" in outcome.metrics["message"]
    assert outcome.metrics["sim_time_s"] < 60  # the run clock counts from when the rig opened
    log = (outcome.folder / "log.jsonl").read_text()
    assert "protective stop" in log
    with np.load(outcome.folder / "trajectory.npz") as trajectory:  # a row per control step
        assert len(trajectory["t_s"]) == session.ticks + 1 and session.ticks > 0
    assert "retract refused: the arm is faulted: protective stop" in log
    assert (outcome.folder / "metrics.json").is_file()
    assert "zeroFtSensor" in names(ctl) and names(ctl).count("moveL") >= 2


def test_the_real_rig_config_validates():
    from moecare_tasks.rigs.real import RealRigConfig
    from moecare_tasks.typed_yaml import build
    from moecare_tasks.yaml_source import load_node, mapping_items

    path = Path(__file__).resolve().parent.parent / "configs" / "real.yaml"

    def child(node, key):
        return next(value for k, _, value in mapping_items(node, path, key) if k == key)

    config = build(RealRigConfig, child(child(load_node(path), "rig"), "real"), path, "rig.real")
    assert config.arm.host and config.tendons.servo_ids == (1, 2, 3, 4)
    assert config.camera.T_tcp_cam.shape == (4, 4)
