"""The UR arm through ur_rtde: asynchronous moveL / moveJ_IK polled, stopL / stopJ, the TCP
wrench, safety faults.

This module is the UR boundary: poses cross it as 4x4 `T_base_tcp` and leave it as the
controller's [x, y, z, rx, ry, rz] (rotation vector); nothing else sees that form.

Connecting: ur_rtde's constructors block, holding the Python GIL, against a controller that
accepts a connection but never answers (a worker thread cannot bound them). So `connect_ur`
first does a bounded pre-flight in plain Python, with retries: an RTDE protocol-version handshake
on port 30004 and, where the dashboard server (29999) answers, remote control, robot mode and
safety status. Only a controller that answered is handed to ur_rtde, and every failure says
what failed (address, remote control, power or brakes, program not running).

Running: `check()` (called by the rig every control step) turns protective and emergency stops,
other safety modes, a lost connection and a stopped control script into a fault message that
says what the operator must do; the watchdog of ur_rtde's control script is armed at
`watchdog_min_hz` and kicked by `kick()` every step, so the controller stops the arm by itself
if this process stops talking to it. Speed, acceleration, workspace and the force ceiling are
enforced in front of this class by `SafeArm`.
"""

from __future__ import annotations

import logging
import socket
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.rigs.clock import WallClock
from moecare_tasks.rigs.interfaces import ArmState, Clock, MotionRefused, RigFault, Wrench

LOG = logging.getLogger(__name__)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
ARRIVAL_TOLERANCE_M = 5e-4
ARRIVAL_TOLERANCE_RAD = 5e-3
TCP_LEVER_M = 1.0
"""Farthest a tool point is from any joint axis (the UR5e's 0.85 m reach plus the tool), m:
joint speeds of v / TCP_LEVER_M rad/s keep every tool point under v m/s."""

PROTECTIVE_STOP_MESSAGE = (
    "protective stop: the arm met a force or a limit its safety settings do not allow. Make sure "
    "nothing and nobody is trapped, press 'Unlock' in the pendant's protective-stop dialog "
    "(possible 5 s after the stop), move the arm clear in freedrive if needed, then restart the run"
)
EMERGENCY_STOP_MESSAGE = (
    "emergency stop: find out why it was pressed and make the area safe, release the red "
    "button, then on the pendant reset the robot, power on and release the brakes, and restart "
    "the run"
)


SAFETY_MODES: dict[int, str | None] = {
    # getSafetyMode(): what the operator must do in each mode; None: fine to run
    1: None,  # NORMAL
    2: None,  # REDUCED: slower, still safe to run
    3: PROTECTIVE_STOP_MESSAGE,
    4: (
        "recovery mode: a joint is outside its safety limits; on the pendant move the arm back "
        "inside them in freedrive, then restart the run"
    ),
    5: (
        "safeguard stop: a safeguard input (door, light curtain, scanner) is open; clear and "
        "close it, then restart the run"
    ),
    6: EMERGENCY_STOP_MESSAGE,
    7: EMERGENCY_STOP_MESSAGE,
    8: (
        "safety violation: read the pendant's log, power the arm off and on from the pendant, "
        "then restart the run"
    ),
    9: (
        "safety fault: read the pendant's log, power the arm off and on from the pendant, then "
        "restart the run"
    ),
    10: "joint IDs not validated: confirm the safety configuration on the pendant",
    11: "undefined safety mode: check the pendant",
    12: "automatic-mode safeguard stop: clear and close the safeguard, then restart the run",
    13: "three-position enabling stop: hold the enabling device in its middle position",
}


@dataclass(frozen=True)
class UrConfig:
    """The UR controller and the tool it carries.

    Attributes:
        host: controller IP address (pendant: Settings > System > Network).
        rtde_frequency_hz: RTDE rate, Hz (-1: the controller's own, 500 Hz on e-Series).
        connect_timeout_s: bound on each pre-flight connection and reply, s.
        connect_attempts: pre-flight tries before giving up.
        retry_delay_s: pause between tries, s.
        check_dashboard: also ask the dashboard server for remote control, robot mode and
            safety status before connecting.
        tcp_offset_m, tcp_offset_rotvec_rad: the TCP in the flange frame (setTcp), m and rad
            (rotation vector).
        payload_kg, payload_cog_m: tool mass (MOE + camera + mount), kg, and its centre of
            gravity in the flange frame, m (setPayload).
        watchdog_min_hz: the control script stops the arm when it hears from us less often, Hz.
        stop_decel_mps2: TCP deceleration of stopL, m/s^2.
        motion_start_timeout_s: a move not seen running after this long counts as ended, s.
    """

    host: str = "192.168.1.102"
    rtde_frequency_hz: float = -1.0
    connect_timeout_s: float = 2.0
    connect_attempts: int = 3
    retry_delay_s: float = 1.0
    check_dashboard: bool = True
    tcp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.06)
    tcp_offset_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    payload_kg: float = 0.4
    payload_cog_m: tuple[float, float, float] = (0.0, 0.0, 0.04)
    watchdog_min_hz: float = 10.0
    stop_decel_mps2: float = 2.0
    motion_start_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host must be the controller's IP address")
        if self.connect_timeout_s <= 0 or self.connect_attempts < 1:
            raise ValueError("connect_timeout_s must be positive and connect_attempts >= 1")
        if not 0.0 <= self.payload_kg <= 5.0:
            raise ValueError("payload_kg must be within [0, 5] kg (UR5e payload)")
        if self.watchdog_min_hz <= 0:
            raise ValueError("watchdog_min_hz must be positive")
        if self.stop_decel_mps2 <= 0:
            raise ValueError("stop_decel_mps2 must be positive")


def pose_to_ur(T_base_tcp: np.ndarray) -> list[float]:
    """A 4x4 pose as the controller's [x, y, z, rx, ry, rz] (m, rotation vector in rad)."""
    T = np.asarray(T_base_tcp, dtype=float)
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [*map(float, T[:3, 3]), *map(float, rotvec)]


def ur_to_pose(pose: list[float] | np.ndarray) -> np.ndarray:
    """The controller's [x, y, z, rx, ry, rz] as a 4x4 pose."""
    p = np.asarray(pose, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:6]).as_matrix()
    T[:3, 3] = p[:3]
    return T


# -- connecting ---------------------------------------------------------------------------


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("the controller closed the connection")
        data += chunk
    return data


def rtde_handshake(host: str, timeout_s: float, port: int = RTDE_PORT) -> None:
    """Ask the RTDE server for protocol version 2 with a bounded wait.

    Raises:
        RigFault: unreachable, refused, or connected but no (valid) answer in time.
    """
    where = f"{host}:{port}"
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError as exc:
        raise RigFault(
            f"{where} refused the RTDE connection: is this the UR controller's address, and has "
            "the controller finished booting?"
        ) from exc
    except (TimeoutError, OSError) as exc:
        raise RigFault(
            f"cannot reach the UR controller at {where} ({exc}): check robot.host (pendant: "
            "Settings > System > Network), the network cable and this computer's address "
            f"(same subnet; `ping {host}`)"
        ) from exc
    with sock:
        try:
            sock.settimeout(timeout_s)
            sock.sendall(struct.pack(">HBH", 5, RTDE_REQUEST_PROTOCOL_VERSION, 2))
            size, kind = struct.unpack(">HB", _recv_exact(sock, 3))
            body = _recv_exact(sock, max(0, size - 3))
        except (TimeoutError, OSError) as exc:
            raise RigFault(
                f"{where} accepted the connection but did not answer the RTDE handshake within "
                f"{timeout_s} s: the controller may still be booting, or another device has "
                "this address"
            ) from exc
    if kind != RTDE_REQUEST_PROTOCOL_VERSION or not body or not body[0]:
        raise RigFault(f"{where} did not accept RTDE protocol version 2: is it a UR controller?")


def dashboard_problem(host: str, timeout_s: float, port: int = DASHBOARD_PORT) -> str | None:
    """What the dashboard server says stands in the way of remote control, or None.

    A dashboard that cannot be reached or does not know a query is not an error here (older
    PolyScope versions lack `is in remote control`); ur_rtde then reports what it finds.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.settimeout(timeout_s)
            reader = sock.makefile("r", encoding="utf-8", newline="\n")
            reader.readline()  # greeting

            def ask(query: str) -> str:
                sock.sendall(query.encode() + b"\n")
                return reader.readline().strip()

            remote = ask("is in remote control").lower()
            mode = ask("robotmode")
            safety = ask("safetystatus")
    except (TimeoutError, OSError):
        return None
    if remote == "false":
        return (
            "remote control is not enabled: on the pendant enable Settings > System > Remote "
            "Control, then switch the pendant to Remote Control (top-right corner)"
        )
    if mode.lower().startswith("robotmode:") and "RUNNING" not in mode:
        state = mode.split(":", 1)[1].strip()
        return (
            f"the arm is not running (robot mode {state}): on the pendant power it on and "
            "release the brakes"
        )
    if safety.lower().startswith("safetystatus:") and not any(
        ok in safety for ok in ("NORMAL", "REDUCED")
    ):
        return f"the controller reports {safety}: clear it on the pendant first"
    return None


def _control_error(host: str, exc: Exception) -> str:
    text = str(exc)
    if "remote control" in text.lower():
        return (
            f"{host}: remote control is not enabled: on the pendant enable Settings > System > "
            "Remote Control, then switch the pendant to Remote Control (top-right corner)"
        )
    if "script" in text.lower() or "not running" in text.lower():
        return (
            f"{host}: the ur_rtde control program is not running on the controller ({text}): the "
            "arm must be powered on with brakes released, in Remote Control, with no protective "
            "stop and no other program started from the pendant"
        )
    return f"{host}: ur_rtde could not connect ({text})"


def connect_ur(
    config: UrConfig,
    make_receive: Callable[[str, float], Any] | None = None,
    make_control: Callable[[str, float], Any] | None = None,
    preflight: Callable[[UrConfig], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[Any, Any]:
    """Connect to the controller: bounded pre-flight with retries, then ur_rtde, then set up
    the TCP offset and payload (the watchdog is armed by the first `UrArm.kick()`).

    Args:
        make_receive, make_control: build the ur_rtde interfaces from (host, frequency_hz);
            default: rtde_receive.RTDEReceiveInterface and rtde_control.RTDEControlInterface.
        preflight: raises RigFault when the controller cannot be used; default:
            `rtde_handshake` then `dashboard_problem` (when `config.check_dashboard`).

    Returns:
        (receive, control) ur_rtde interfaces, set up.

    Raises:
        RigFault: what failed, after `connect_attempts` tries.
    """
    if make_receive is None or make_control is None:
        import rtde_control
        import rtde_receive

        make_receive = make_receive or rtde_receive.RTDEReceiveInterface
        make_control = make_control or rtde_control.RTDEControlInterface
    preflight = preflight or _default_preflight
    last = ""
    for attempt in range(1, config.connect_attempts + 1):
        try:
            preflight(config)
            try:
                receive = make_receive(config.host, config.rtde_frequency_hz)
            except RuntimeError as exc:
                raise RigFault(f"{config.host}: the RTDE receive interface failed ({exc})") from exc
            try:
                control = make_control(config.host, config.rtde_frequency_hz)
            except RuntimeError as exc:
                receive.disconnect()
                raise RigFault(_control_error(config.host, exc)) from exc
            _set_up(control, receive, config)
            return receive, control
        except RuntimeError as exc:  # RigFault included
            last = str(exc)
            LOG.warning("UR connect attempt %d/%d: %s", attempt, config.connect_attempts, last)
            if attempt < config.connect_attempts:
                sleep(config.retry_delay_s)
    raise RigFault(f"could not connect to the UR arm after {config.connect_attempts} tries: {last}")


def _default_preflight(config: UrConfig) -> None:
    rtde_handshake(config.host, config.connect_timeout_s)
    if config.check_dashboard:
        problem = dashboard_problem(config.host, config.connect_timeout_s)
        if problem:
            raise RigFault(f"{config.host}: {problem}")


def _set_up(control: Any, receive: Any, config: UrConfig) -> None:
    """TCP offset and payload; refuse a controller whose program is not running."""
    tcp = [*config.tcp_offset_m, *config.tcp_offset_rotvec_rad]
    problem = None
    if not control.isProgramRunning():
        problem = (
            "the ur_rtde control program is not running after connecting: check the pendant "
            "for a protective stop or a program started by hand"
        )
    elif not control.setTcp(tcp):
        problem = f"the controller refused the TCP offset {tcp}"
    elif not control.setPayload(config.payload_kg, list(config.payload_cog_m)):
        problem = f"the controller refused the payload {config.payload_kg} kg"
    if problem:
        control.disconnect()
        receive.disconnect()
        raise RigFault(f"{config.host}: {problem}")


# -- the arm --------------------------------------------------------------------------------


class UrArm:
    """A UR arm (Arm interface) on connected ur_rtde interfaces.

    Args:
        receive, control: ur_rtde RTDEReceiveInterface / RTDEControlInterface (or stand-ins).
        config: the controller settings.
        clock: stamps readings and times motion start-up.
    """

    def __init__(self, receive: Any, control: Any, config: UrConfig, clock: Clock | None = None):
        self.receive, self.control, self.config = receive, control, config
        self.clock = clock or WallClock()
        self.fault: str | None = None
        self._goal: np.ndarray | None = None
        self._joint_move = False
        self._started_s = 0.0
        self._seen_running = False
        self._watchdog_armed = False

    @classmethod
    def connect(cls, config: UrConfig, clock: Clock | None = None) -> UrArm:
        """Connect to the real controller (see `connect_ur`)."""
        receive, control = connect_ur(config)
        return cls(receive, control, config, clock)

    # -- Arm interface ---------------------------------------------------------------------

    def state(self) -> ArmState:
        self.check()
        T = self._pose()
        return ArmState(T, self._moving(T), self.clock.now(), self.fault)

    def can_reach(
        self,
        T_base_tcp: np.ndarray,
        joint: bool = False,
        via: Sequence[tuple[np.ndarray, bool]] = (),
    ) -> bool:
        """The controller's own inverse kinematics and safety planes decide, for the target
        and the `via` poses (the controller does not check a path ahead)."""
        return all(self._pose_ok(T) for T in (*(T for T, _ in via), T_base_tcp))

    def _pose_ok(self, T_base_tcp: np.ndarray) -> bool:
        pose = pose_to_ur(T_base_tcp)
        try:
            q_near = list(self.receive.getActualQ())
            return bool(
                self.control.getInverseKinematicsHasSolution(pose, q_near)
                and self.control.isPoseWithinSafetyLimits(pose)
            )
        except RuntimeError as exc:
            self._lost(exc)
            return False

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Start an asynchronous moveL; `state().moving` tells when it has ended."""
        self._send("moveL", T_base_tcp, speed_mps, accel_mps2)

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """A new asynchronous moveL to the new target: the controller starts it from rest, so
        a streamed path is followed, only more slowly than on the simulated arm (streaming
        through servoL is not implemented)."""
        self._send("moveL", T_base_tcp, speed_mps, accel_mps2)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Start an asynchronous moveJ_IK. Joint speed and acceleration are the TCP limits over
        `TCP_LEVER_M`, so no point of the tool moves faster than the TCP limit."""
        self._send("moveJ_IK", T_base_tcp, speed_mps / TCP_LEVER_M, accel_mps2 / TCP_LEVER_M)

    def _send(self, command: str, T_base_tcp: np.ndarray, speed: float, accel: float) -> None:
        if self.check():
            raise MotionRefused(f"the arm is faulted: {self.fault}")
        T_goal = np.asarray(T_base_tcp, dtype=float)
        if not self.can_reach(T_goal):
            raise MotionRefused(
                f"target {np.round(T_goal[:3, 3], 3).tolist()} m is out of the arm's reach or "
                "outside the controller's safety limits"
            )
        try:
            accepted = getattr(self.control, command)(pose_to_ur(T_goal), speed, accel, True)
        except RuntimeError as exc:
            self._lost(exc)
            raise MotionRefused(f"the move could not be sent: {self.fault}") from exc
        if not accepted:
            raise MotionRefused("the controller did not accept the move (see the pendant's log)")
        self._goal, self._started_s, self._seen_running = T_goal, self.clock.now(), False
        self._joint_move = command == "moveJ_IK"

    def stop(self) -> None:
        """stopL at `stop_decel_mps2` (stopJ at its joint equivalent after a joint move); also
        when faulted (it does no harm)."""
        self._goal = None
        try:
            if self._joint_move:
                self.control.stopJ(self.config.stop_decel_mps2 / TCP_LEVER_M)
            else:
                self.control.stopL(self.config.stop_decel_mps2)
        except RuntimeError as exc:
            self._lost(exc)

    def wrench(self) -> Wrench:
        """TCP force (N) and torque (N m) in the base frame (getActualTCPForce)."""
        try:
            values = np.asarray(self.receive.getActualTCPForce(), dtype=float)
        except RuntimeError as exc:
            self._lost(exc)
            values = np.zeros(6)
        return Wrench(values[:3].copy(), values[3:6].copy(), self.clock.now())

    def zero_wrench(self) -> None:
        """zeroFtSensor: subtract the present reading from the following ones."""
        try:
            if not self.control.zeroFtSensor():
                raise RigFault("the controller refused to zero the force/torque sensor")
        except RuntimeError as exc:
            if isinstance(exc, RigFault):
                raise
            self._lost(exc)

    # -- rig services ------------------------------------------------------------------------

    def kick(self) -> None:
        """Tell the control script we are alive; the first call arms its watchdog, which from
        then on stops the arm when kicks come less often than `watchdog_min_hz`."""
        try:
            if not self._watchdog_armed:
                self.control.setWatchdog(self.config.watchdog_min_hz)
                self._watchdog_armed = True
            self.control.kickWatchdog()
        except RuntimeError as exc:
            self._lost(exc)

    def check(self) -> str | None:
        """The fault that stops the arm (sticky: the run ends and a new one reconnects), or None."""
        if self.fault:
            return self.fault
        try:
            if not (self.receive.isConnected() and self.control.isConnected()):
                self._lost(None)
            elif self.receive.isEmergencyStopped():
                self.fault = EMERGENCY_STOP_MESSAGE
            elif self.receive.isProtectiveStopped():
                self.fault = PROTECTIVE_STOP_MESSAGE
            elif (mode := int(self.receive.getSafetyMode())) not in (1, 2):
                self.fault = SAFETY_MODES.get(mode) or f"safety mode {mode}: check the pendant"
            elif not self.control.isProgramRunning():
                self.fault = (
                    "the ur_rtde control program stopped on the controller (stopped from the "
                    "pendant, or its watchdog fired): check the pendant, then restart the run"
                )
        except RuntimeError as exc:
            self._lost(exc)
        if self.fault:
            self._goal = None
        return self.fault

    def close(self) -> None:
        """Stop, end the control script and disconnect."""
        self.stop()
        for action in (self.control.stopScript, self.control.disconnect, self.receive.disconnect):
            try:
                action()
            except RuntimeError as exc:
                LOG.warning("UR close: %s", exc)

    # -- internals -----------------------------------------------------------------------------

    def _lost(self, exc: Exception | None) -> None:
        detail = f" ({exc})" if exc else ""
        self.fault = self.fault or (
            f"lost the RTDE connection to {self.config.host}{detail}: the controller's watchdog "
            "stops the arm when this program stops talking to it; check on the pendant that the "
            "arm has stopped, check the network cable, then restart the run"
        )
        self._goal = None

    def _pose(self) -> np.ndarray:
        try:
            return ur_to_pose(self.receive.getActualTCPPose())
        except RuntimeError as exc:
            self._lost(exc)
            return np.full((4, 4), np.nan)

    def _moving(self, T_now: np.ndarray) -> bool:
        if self._goal is None:
            return False
        try:
            running = self.control.getAsyncOperationProgressEx().isAsyncOperationRunning()
        except RuntimeError as exc:
            self._lost(exc)
            return False
        if running:
            self._seen_running = True
            return True
        arrived = _close(T_now, self._goal)
        starting = self.clock.now() - self._started_s < self.config.motion_start_timeout_s
        if not (self._seen_running or arrived) and starting:
            return True  # accepted but not yet reported running
        self._goal = None
        return False


def _close(T_a: np.ndarray, T_b: np.ndarray) -> bool:
    if not np.all(np.isfinite(T_a)):
        return False
    angle = Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()
    distance = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    return distance <= ARRIVAL_TOLERANCE_M and angle <= ARRIVAL_TOLERANCE_RAD
