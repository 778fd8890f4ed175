"""The MOE tendon servos: four DYNAMIXEL XC330-M288-T on one TTL bus (Protocol 2.0).

Each servo winds an antagonistic tendon pair on a spool: tendon displacement = spool radius x
servo angle from the servo's zero (4096 ticks per revolution). Goals are clamped to per-servo
displacement limits, so a tendon is never over-pulled, and in current-based position mode the
goal current caps the pull. One GroupSyncWrite (goal positions) and one GroupSyncRead (present
current, velocity, position) per control step (`step()`, called by the rig); the Hardware Error
Status is sync-read every `error_check_every_steps` steps and reported by servo ID.

Failures name their cause and the fix: port missing or busy, permission (dialout group), baud or
ID mismatch (no status packet, with the IDs a broadcast ping found), wrong model, an EEPROM
write refused, a servo that stops answering, a USB latency timer left at 16 ms.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import serial
from dynamixel_sdk import (
    COMM_SUCCESS,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from moecare_tasks.rigs.clock import WallClock
from moecare_tasks.rigs.interfaces import Clock, RigFault, TendonState

LOG = logging.getLogger(__name__)

TICKS_PER_REV = 4096
CURRENT_UNIT_A = 0.001
"""XC330 current unit (Present Current, Goal Current, Current Limit): 1.0 mA."""
XC330_M288_MODEL = 1240

ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR = 70
ADDR_GOAL_CURRENT = 102
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
PRESENT_BLOCK = (ADDR_PRESENT_CURRENT, 10)
"""One sync read from Present Current (126) to the end of Present Position (135)."""

OPERATING_MODES = {"position": 3, "current_based_position": 5}
HARDWARE_ERROR_BITS = {
    0: "input voltage out of range (check the 5 V supply)",
    2: "overheating",
    3: "motor encoder error",
    4: "electrical shock (motor or circuit)",
    5: "overload (the tendon load exceeded the servo's torque for too long)",
}
SUPPORTED_BAUD = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")


@dataclass(frozen=True)
class DynamixelConfig:
    """The MOE servo bus.

    Attributes:
        port: serial device of the U2D2 (prefer /dev/serial/by-id/... which survives re-plugging).
        baud_rate: bus rate, bit/s (XC330 factory default 57600; 1000000 recommended).
        servo_ids: DYNAMIXEL IDs in tendon order [f0 x, f0 y, f1 x, f1 y].
        spool_radius_m: spool radius, m (displacement = radius x angle).
        zero_ticks: present position of each servo at zero tendon displacement, ticks.
        direction: +1 or -1 per servo: the sign of displacement per positive tick.
        min_displacement_m, max_displacement_m: per-servo displacement limits, m; goals are
            clamped to them so a tendon is never over-pulled.
        over_pull_tolerance_m: a present displacement this far outside the limits is an error, m.
        current_limit_a: Current Limit (38) and, in current-based position mode, Goal Current
            (102), A (the XC330-M288 allows up to 2.352 A).
        operating_mode: 'current_based_position' (mode 5, the pull is current-limited) or
            'position' (mode 3).
        expected_model_number: the model every ID must report (XC330-M288-T: 1240).
        error_check_every_steps: read the Hardware Error Status every this many steps.
        torque_off_on_close: release the tendons when the rig closes.
    """

    port: str = "/dev/ttyUSB0"
    baud_rate: int = 1_000_000
    servo_ids: tuple[int, int, int, int] = (1, 2, 3, 4)
    spool_radius_m: float = 0.005
    zero_ticks: tuple[int, int, int, int] = (2048, 2048, 2048, 2048)
    direction: tuple[int, int, int, int] = (1, 1, 1, 1)
    min_displacement_m: tuple[float, float, float, float] = (-0.008, -0.008, -0.008, -0.008)
    max_displacement_m: tuple[float, float, float, float] = (0.008, 0.008, 0.008, 0.008)
    over_pull_tolerance_m: float = 0.0005
    current_limit_a: float = 0.8
    operating_mode: Literal["current_based_position", "position"] = "current_based_position"
    expected_model_number: int = XC330_M288_MODEL
    error_check_every_steps: int = 5
    torque_off_on_close: bool = True

    def __post_init__(self) -> None:
        if self.baud_rate not in SUPPORTED_BAUD:
            raise ValueError(f"baud_rate must be one of {list(SUPPORTED_BAUD)} bit/s")
        if len(set(self.servo_ids)) != 4 or not all(0 <= i <= 252 for i in self.servo_ids):
            raise ValueError("servo_ids must be 4 distinct IDs within 0..252")
        if not 0.001 <= self.spool_radius_m <= 0.05:
            raise ValueError("spool_radius_m must be within [0.001, 0.05] m")
        if any(d not in (1, -1) for d in self.direction):
            raise ValueError("direction entries must be +1 or -1")
        if any(
            lo >= hi
            for lo, hi in zip(self.min_displacement_m, self.max_displacement_m, strict=True)
        ):
            raise ValueError("min_displacement_m must be below max_displacement_m for each servo")
        if not 0.0 < self.current_limit_a <= 2.352:
            raise ValueError("current_limit_a must be within (0, 2.352] A (XC330-M288 maximum)")
        if self.error_check_every_steps < 1:
            raise ValueError("error_check_every_steps must be at least 1")

    def to_ticks(self, displacement_m: np.ndarray) -> np.ndarray:
        """Goal positions (ticks) for tendon displacements (m)."""
        turns = np.asarray(displacement_m, float) / (2 * math.pi * self.spool_radius_m)
        ticks = np.asarray(self.zero_ticks) + np.asarray(self.direction) * turns * TICKS_PER_REV
        return np.round(ticks).astype(np.int64)

    def to_displacement_m(self, ticks: np.ndarray) -> np.ndarray:
        """Tendon displacements (m) for present positions (ticks)."""
        turns = (np.asarray(ticks, float) - np.asarray(self.zero_ticks)) / TICKS_PER_REV
        return np.asarray(self.direction) * turns * 2 * math.pi * self.spool_radius_m


def latency_timer_warning(port: str, sysfs_root: Path = SYSFS_USB_SERIAL) -> str | None:
    """A warning when `port` is a USB serial adapter whose latency timer is above 1 ms.

    FTDI adapters (the U2D2) default to 16 ms, which makes every status packet take ~16 ms.
    """
    tty_name = Path(os.path.realpath(port)).name
    timer = sysfs_root / tty_name / "latency_timer"
    try:
        latency_ms = int(timer.read_text().strip())
    except (OSError, ValueError):
        return None
    if latency_ms <= 1:
        return None
    return (
        f"the USB latency timer of {port} ({tty_name}) is {latency_ms} ms, so every servo read "
        f"waits ~{latency_ms} ms; set it to 1 ms: `echo 1 | sudo tee {timer}` (or a udev rule: "
        'ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1")'
    )


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def _le(value: int, size: int) -> list[int]:
    return list((int(value) % (1 << (8 * size))).to_bytes(size, "little"))


def decode_hardware_error(bits: int) -> str:
    """Hardware Error Status (70) as words."""
    names = [text for bit, text in HARDWARE_ERROR_BITS.items() if bits & (1 << bit)]
    return ", ".join(names) if names else f"unknown hardware error bits 0x{bits:02x}"


class DynamixelTendons:
    """The MOE servos (Tendons interface) on a real bus.

    Args:
        config: the bus and the servos.
        clock: stamps the readings (the rig's clock).

    Raises:
        RigFault: the port cannot be opened or a servo does not answer as configured (the
            message names the cause and what to do).
    """

    def __init__(self, config: DynamixelConfig, clock: Clock | None = None):
        self.config = config
        self.clock = clock or WallClock()
        self.ids = list(config.servo_ids)
        self.warnings: list[str] = []
        self.fault: str | None = None
        self._hardware_errors: dict[int, str] = {}
        self._pull_errors: dict[int, str] = {}
        self._steps = 0
        self.packets = PacketHandler(2.0)
        self.port = self._open_port()
        try:
            self._check_servos()
            self._configure()
            self._displacement = np.zeros(4)
            self._current = np.zeros(4)
            self._stamp = self.clock.now()
            self._read_present()
            lo, hi = np.asarray(config.min_displacement_m), np.asarray(config.max_displacement_m)
            self._goal_m = np.clip(self._displacement, lo, hi)
            self._write_goal()
            self.set_torque(True)
        except BaseException:
            self._release_port()
            raise

    # -- Tendons interface -------------------------------------------------------------------

    def set_goal(self, displacement_m: np.ndarray) -> None:
        """Command tendon displacements (4, m), clamped to the per-servo limits; sent by
        the next `step()`."""
        goal = np.asarray(displacement_m, dtype=float).reshape(-1)
        if goal.shape != (4,) or not np.all(np.isfinite(goal)):
            raise ValueError("tendon goal must be 4 finite displacements, m")
        cfg = self.config
        self._goal_m = np.clip(goal, cfg.min_displacement_m, cfg.max_displacement_m)

    def state(self) -> TendonState:
        errors = {**self._pull_errors, **self._hardware_errors}
        return TendonState(self._displacement.copy(), self._current.copy(), self._stamp, errors)

    def set_torque(self, enabled: bool) -> None:
        """Enable or disable torque of all four servos (one sync write)."""
        self._sync_write(ADDR_TORQUE_ENABLE, 1, [int(bool(enabled))] * 4, "Torque Enable")

    # -- control step ------------------------------------------------------------------------

    def step(self) -> None:
        """One control period: sync-write the goals, sync-read the present state, and now and
        then the hardware error status. Sets `fault` when the bus fails."""
        if self.fault:
            return
        try:
            self._write_goal()
            self._read_present()
            self._steps += 1
            if self._steps % self.config.error_check_every_steps == 0:
                self._read_hardware_errors()
        except RigFault as exc:
            self.fault = str(exc)
            return
        self._check_over_pull()

    def close(self) -> None:
        """Release the tendons (if configured) and the port."""
        if self.port.is_open and self.config.torque_off_on_close and not self.fault:
            try:
                self.set_torque(False)
            except RigFault as exc:
                LOG.warning("could not switch the servo torque off: %s", exc)
        self._release_port()

    # -- opening and checking ----------------------------------------------------------------

    def _open_port(self) -> PortHandler:
        cfg = self.config
        port = PortHandler(cfg.port)
        try:
            opened = port.openPort() and port.setBaudRate(cfg.baud_rate)
        except serial.SerialException as exc:
            raise RigFault(self._port_error(exc)) from exc
        if not opened:
            raise RigFault(f"could not set {cfg.port} to {cfg.baud_rate} bit/s")
        try:
            fcntl.flock(port.ser.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            port.closePort()
            raise RigFault(
                f"serial port {cfg.port} is busy: another program holds it (another moecare "
                "run, Dynamixel Wizard, a ROS node); close it and try again"
            ) from exc
        warning = latency_timer_warning(cfg.port)
        if warning:
            LOG.warning(warning)
            self.warnings.append(warning)
        return port

    def _port_error(self, exc: serial.SerialException) -> str:
        port = self.config.port
        code = getattr(exc, "errno", None)
        if code == errno.ENOENT or not os.path.exists(port):
            return (
                f"serial port {port} does not exist: is the U2D2 plugged in? List the ports "
                "with `ls -l /dev/serial/by-id/` and set tendons.port"
            )
        if code in (errno.EACCES, errno.EPERM):
            return (
                f"permission denied opening {port}: add your user to the dialout group "
                "(`sudo usermod -aG dialout $USER`, then log out and back in)"
            )
        if code == errno.EBUSY:
            return f"serial port {port} is busy: another program holds it; close it and retry"
        return f"could not open serial port {port}: {exc}"

    def _check_servos(self) -> None:
        """Ping every ID; say which are missing (with what a broadcast ping found)."""
        cfg = self.config
        missing, wrong_model, alarms = [], [], []
        for dxl_id in self.ids:
            model, result, error = self.packets.ping(self.port, dxl_id)
            if result != COMM_SUCCESS:
                missing.append(dxl_id)
            elif model != cfg.expected_model_number:
                wrong_model.append(f"ID {dxl_id} is model {model}")
            elif error & 0x80:
                alarms.append(dxl_id)
        where = f"on {cfg.port} at {cfg.baud_rate} bit/s"
        if missing:
            found, _ = self.packets.broadcastPing(self.port)
            seen = sorted(found) if found else []
            if len(missing) == len(self.ids):
                cause = (
                    "check the baud rate (XC330 factory default 57600; change it in Dynamixel "
                    "Wizard), the servo power (5 V) and the TTL cable"
                )
            else:
                cause = "check servo_ids against the IDs set on the servos, and the cable to them"
            raise RigFault(
                f"no status packet from servo ID {missing} {where}; a broadcast ping found "
                f"IDs {seen}: {cause}"
            )
        if wrong_model:
            raise RigFault(
                f"unexpected servo model {where}: {', '.join(wrong_model)}; MOE expects "
                f"XC330-M288-T (model {cfg.expected_model_number})"
            )
        for dxl_id in alarms:
            bits, _, _ = self.packets.read1ByteTxRx(self.port, dxl_id, ADDR_HARDWARE_ERROR)
            self._hardware_errors[self.ids.index(dxl_id)] = self._hardware_message(dxl_id, bits)
        if alarms:
            raise RigFault("; ".join(self._hardware_errors.values()))

    def _configure(self) -> None:
        """Torque off, then operating mode and current limit (EEPROM), then goal current."""
        cfg = self.config
        self.set_torque(False)
        limit = round(cfg.current_limit_a / CURRENT_UNIT_A)
        for dxl_id in self.ids:
            self._write(dxl_id, ADDR_OPERATING_MODE, 1, OPERATING_MODES[cfg.operating_mode])
            self._write(dxl_id, ADDR_CURRENT_LIMIT, 2, limit)
            if cfg.operating_mode == "current_based_position":
                self._write(dxl_id, ADDR_GOAL_CURRENT, 2, limit)

    def _write(self, dxl_id: int, address: int, size: int, value: int) -> None:
        writes = {1: self.packets.write1ByteTxRx, 2: self.packets.write2ByteTxRx}
        result, error = writes[size](self.port, dxl_id, address, value % (1 << (8 * size)))
        if result != COMM_SUCCESS:
            raise RigFault(
                f"servo ID {dxl_id} gave no status packet writing address {address} "
                f"({self.packets.getTxRxResult(result)}); check its cable and power"
            )
        if error & 0x7F:
            raise RigFault(
                f"servo ID {dxl_id} refused writing {value} at address {address}: "
                f"{self.packets.getRxPacketError(error & 0x7F)}"
            )

    # -- per-step bus traffic ----------------------------------------------------------------

    def _sync_write(self, address: int, size: int, values: Any, what: str) -> None:
        group = GroupSyncWrite(self.port, self.packets, address, size)
        for dxl_id, value in zip(self.ids, values, strict=True):
            group.addParam(dxl_id, _le(value, size))
        result = group.txPacket()
        if result != COMM_SUCCESS:
            raise RigFault(
                f"sync write of {what} failed on {self.config.port}: "
                f"{self.packets.getTxRxResult(result)} (is the U2D2 still connected?)"
            )

    def _write_goal(self) -> None:
        ticks = self.config.to_ticks(self._goal_m)
        self._sync_write(ADDR_GOAL_POSITION, 4, ticks, "Goal Position")

    def _sync_read(self, address: int, size: int) -> GroupSyncRead:
        group = GroupSyncRead(self.port, self.packets, address, size)
        for dxl_id in self.ids:
            group.addParam(dxl_id)
        result = group.txRxPacket()
        if result != COMM_SUCCESS:
            silent = [i for i in self.ids if self.packets.ping(self.port, i)[1] != COMM_SUCCESS]
            who = f"servo ID {silent}" if silent else "a servo"
            raise RigFault(
                f"{who} stopped answering (no status packet) on {self.config.port}: check its "
                "cable and the 5 V supply; the fingers may be limp"
            )
        return group

    def _read_present(self) -> None:
        group = self._sync_read(*PRESENT_BLOCK)
        ticks, current = np.zeros(4), np.zeros(4)
        for i, dxl_id in enumerate(self.ids):
            ticks[i] = _signed(group.getData(dxl_id, ADDR_PRESENT_POSITION, 4), 32)
            current[i] = _signed(group.getData(dxl_id, ADDR_PRESENT_CURRENT, 2), 16)
        self._displacement = self.config.to_displacement_m(ticks)
        self._current = current * CURRENT_UNIT_A
        self._stamp = self.clock.now()

    def _read_hardware_errors(self) -> None:
        group = self._sync_read(ADDR_HARDWARE_ERROR, 1)
        self._hardware_errors = {
            i: self._hardware_message(dxl_id, bits)
            for i, dxl_id in enumerate(self.ids)
            if (bits := group.getData(dxl_id, ADDR_HARDWARE_ERROR, 1))
        }

    def _hardware_message(self, dxl_id: int, bits: int) -> str:
        return (
            f"servo ID {dxl_id} hardware error: {decode_hardware_error(bits)}; its torque is "
            "off until it is rebooted (power-cycle the servos or reboot it in Dynamixel Wizard)"
        )

    def _check_over_pull(self) -> None:
        cfg, tol = self.config, self.config.over_pull_tolerance_m
        lo, hi = np.asarray(cfg.min_displacement_m) - tol, np.asarray(cfg.max_displacement_m) + tol
        self._pull_errors = {}
        for i, d in enumerate(self._displacement):
            if d < lo[i] or d > hi[i]:
                low_mm, high_mm = cfg.min_displacement_m[i] * 1e3, cfg.max_displacement_m[i] * 1e3
                self._pull_errors[i] = (
                    f"tendon {i} (servo ID {self.ids[i]}) over-pulled: {d * 1e3:.2f} mm outside "
                    f"[{low_mm:.1f}, {high_mm:.1f}] mm; check zero_ticks and direction"
                )

    def _release_port(self) -> None:
        if self.port.is_open:
            self.port.closePort()
