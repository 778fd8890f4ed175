"""A DYNAMIXEL Protocol 2.0 bus emulator on a pseudo-terminal, for tests.

The real `dynamixel_sdk` PortHandler opens the pty slave as if it were a U2D2; a thread reads
instruction packets from the master side byte by byte and answers with status packets, like a
chain of XC330-M288-T servos would: header FF FF FD 00, ID, length, instruction, parameters,
CRC-16 (polynomial 0x8005), byte stuffing of FF FF FD in the payload. Implemented: ping
(also broadcast), read, write (with the EEPROM lock while torque is on, read-only and limit
errors), sync read, sync write and reboot. Faults for tests: a servo that stops answering, a
hardware error bit (status packets then carry the alert bit and torque is switched off), and
a bus baud rate that differs from the one the client set (servos stay silent).

Servo motion is deterministic: each read of a servo moves its present position towards the goal
by at most `step_ticks` when torque is on.
"""

from __future__ import annotations

import contextlib
import os
import select
import termios
import threading
import tty
from dataclasses import dataclass, field

from dynamixel_sdk import port_handler

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_STATUS, INST_SYNC_READ, INST_SYNC_WRITE = 0x55, 0x82, 0x83
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_LIMIT, ERR_ACCESS, ERR_ALERT = 0x02, 0x03, 0x06, 0x07, 0x80

XC330_M288_MODEL = 1240
TABLE_SIZE = 228
EEPROM_END = 64
TORQUE_ENABLE, HARDWARE_ERROR, GOAL_CURRENT, GOAL_POSITION = 64, 70, 102, 116
CURRENT_LIMIT, OPERATING_MODE = 38, 11
PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION = 126, 128, 132
READ_ONLY = {range(0, 7), range(69, 71), range(120, 148)}
SDK_LATENCY_MS = 250
"""While a bus runs, the SDK's status timeout (2 x LATENCY_TIMER + 2 ms) is widened from 34 ms
to half a second: the emulator answers from a Python thread competing with the SDK's polling
loop on a loaded test machine, not from firmware."""


def crc16(data: bytes) -> int:
    """DYNAMIXEL Protocol 2.0 CRC-16 (CRC-16/BUYPASS: poly 0x8005, init 0, no reflection)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD in the instruction/parameter bytes."""
    out = bytearray()
    for byte in payload:
        out.append(byte)
        if byte == 0xFD and out[-3:-1] == b"\xff\xff":
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    """Remove the 0xFD inserted after FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if out[-3:] == b"\xff\xff\xfd" and i + 1 < len(payload) and payload[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete Protocol 2.0 packet (instruction or, with INST_STATUS, status)."""
    body = stuff(bytes([instruction]) + params)
    length = len(body) + 2
    head = HEADER + bytes([dxl_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


@dataclass
class EmulatedServo:
    """One XC330-M288-T: its control table and the faults a test can set."""

    dxl_id: int
    position_ticks: int = 2048
    step_ticks: int = 60
    model_number: int = XC330_M288_MODEL
    answering: bool = True
    table: bytearray = field(default_factory=lambda: bytearray(TABLE_SIZE))
    writes: list[tuple[int, int, bool]] = field(default_factory=list)
    """(address, value, torque was on) of every accepted write, for assertions."""

    def __post_init__(self) -> None:
        self.set(0, 2, self.model_number)
        self.set(7, 1, self.dxl_id)
        self.set(OPERATING_MODE, 1, 3)
        self.set(CURRENT_LIMIT, 2, 2352)
        self.set(48, 4, 4095)
        self.set(PRESENT_POSITION, 4, self.position_ticks)
        self.set(GOAL_POSITION, 4, self.position_ticks)

    def get(self, address: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.table[address : address + size], "little", signed=signed)

    def set(self, address: int, size: int, value: int) -> None:
        self.table[address : address + size] = (value % (1 << (8 * size))).to_bytes(size, "little")

    def raise_hardware_error(self, bits: int) -> None:
        """Set Hardware Error Status bits; like the firmware, switch torque off."""
        self.table[HARDWARE_ERROR] |= bits
        self.table[TORQUE_ENABLE] = 0

    @property
    def error_byte(self) -> int:
        return ERR_ALERT if self.table[HARDWARE_ERROR] else 0

    def write(self, address: int, data: bytes) -> int:
        """Apply a write; returns the status error number (0 on success)."""
        end = address + len(data)
        if end > TABLE_SIZE or any(address < r.stop and end > r.start for r in READ_ONLY):
            return ERR_ACCESS
        if address < EEPROM_END and self.table[TORQUE_ENABLE]:
            return ERR_ACCESS
        if address == GOAL_CURRENT and len(data) == 2:
            limit = self.get(CURRENT_LIMIT, 2)
            if abs(int.from_bytes(data, "little", signed=True)) > limit:
                return ERR_DATA_LIMIT
        if address == TORQUE_ENABLE and data[0] and self.table[HARDWARE_ERROR]:
            return ERR_ACCESS
        torque_on = bool(self.table[TORQUE_ENABLE])
        self.table[address:end] = data
        self.writes.append((address, int.from_bytes(data, "little", signed=True), torque_on))
        return 0

    def advance(self) -> None:
        """One motion step towards the goal (torque on), and the present readings."""
        goal = self.get(GOAL_POSITION, 4, signed=True)
        position = self.get(PRESENT_POSITION, 4, signed=True)
        step = 0
        if self.table[TORQUE_ENABLE]:
            step = max(-self.step_ticks, min(self.step_ticks, goal - position))
        self.set(PRESENT_POSITION, 4, position + step)
        self.set(PRESENT_VELOCITY, 4, step)
        limit = self.get(CURRENT_LIMIT, 2)
        current = max(-limit, min(limit, 2 * (goal - position))) if self.table[TORQUE_ENABLE] else 0
        self.set(PRESENT_CURRENT, 2, current)


class DxlBus:
    """Servos on a pty; `port_name` is the device path to give the SDK's PortHandler.

    Args:
        servos: the servos on the chain.
        baud_rate: the rate the servos listen at; a client at another rate gets no answer.
    """

    def __init__(self, servos: list[EmulatedServo], baud_rate: int = 1_000_000):
        self.servos = {servo.dxl_id: servo for servo in servos}
        self.baud_rate = baud_rate
        self.received: list[bytes] = []
        """Every complete, CRC-valid instruction packet (unstuffed), for assertions."""
        self.crc_errors = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port_name = os.ttyname(self._slave)
        self._buffer = bytearray()
        self._stop = threading.Event()
        self._polls = threading.Condition()
        self._polls_begun = 0
        self._last_empty_poll = -1
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="dxl-emulator", daemon=True)

    def __enter__(self) -> DxlBus:
        self._sdk_latency = port_handler.LATENCY_TIMER
        port_handler.LATENCY_TIMER = max(self._sdk_latency, SDK_LATENCY_MS)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        port_handler.LATENCY_TIMER = getattr(self, "_sdk_latency", port_handler.LATENCY_TIMER)
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def settle(self) -> None:
        """Wait until every byte sent so far has been handled (sync writes get no answer):
        until a poll of the pty that began after this call found nothing left to read."""
        with self._polls:
            begun = self._polls_begun
            self._polls.wait_for(lambda: self._last_empty_poll > begun, timeout=2.0)

    def instructions(self, instruction: int) -> list[bytes]:
        """Received packets with this instruction, once everything sent so far is handled."""
        self.settle()
        with self._lock:
            return [p for p in self.received if p[7] == instruction]

    def _baud_matches(self) -> bool:
        speed = termios.tcgetattr(self._slave)[5]
        return speed == getattr(termios, f"B{self.baud_rate}", None)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._polls:
                self._polls_begun += 1
                poll = self._polls_begun
            ready, _, _ = select.select([self._master], [], [], 0.005)
            if not ready:
                with self._polls:
                    self._last_empty_poll = poll
                    self._polls.notify_all()
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:
                return
            self._buffer.extend(chunk)
            while (instruction := self._next_packet()) is not None:
                if self._baud_matches():
                    self._answer(instruction)

    def _next_packet(self) -> bytes | None:
        """Take one complete packet off the buffer (unstuffed), or None if incomplete."""
        buffer = self._buffer
        while True:
            start = buffer.find(HEADER)
            if start < 0:
                del buffer[: max(0, len(buffer) - 3)]
                return None
            del buffer[:start]
            if len(buffer) < 7:
                return None
            total = 7 + int.from_bytes(buffer[5:7], "little")
            if len(buffer) < total:
                return None
            raw = bytes(buffer[:total])
            del buffer[:total]
            crc = int.from_bytes(raw[-2:], "little")
            if crc16(raw[:-2]) != crc:
                self.crc_errors += 1
                if raw[4] in self.servos and self.servos[raw[4]].answering:
                    self._send(packet(raw[4], INST_STATUS, bytes([ERR_CRC])))
                continue
            body = unstuff(raw[7:-2])
            clean = raw[:5] + (len(body) + 2).to_bytes(2, "little") + body
            with self._lock:
                self.received.append(clean)
            return clean

    def _send(self, data: bytes) -> None:
        os.write(self._master, data)

    def _status(self, servo: EmulatedServo, error: int = 0, params: bytes = b"") -> None:
        if servo.answering:
            self._send(
                packet(servo.dxl_id, INST_STATUS, bytes([error | servo.error_byte]) + params)
            )

    def _answer(self, instruction: bytes) -> None:
        dxl_id, inst, params = instruction[4], instruction[7], instruction[8:]
        if inst == INST_SYNC_WRITE:
            address, size = (
                int.from_bytes(params[0:2], "little"),
                int.from_bytes(params[2:4], "little"),
            )
            for i in range(4, len(params), size + 1):
                servo = self.servos.get(params[i])
                if servo is not None and servo.answering:
                    servo.write(address, params[i + 1 : i + 1 + size])
            return
        if inst == INST_SYNC_READ:
            address, size = (
                int.from_bytes(params[0:2], "little"),
                int.from_bytes(params[2:4], "little"),
            )
            for servo_id in params[4:]:
                servo = self.servos.get(servo_id)
                if servo is not None:
                    servo.advance()
                    self._status(servo, 0, bytes(servo.table[address : address + size]))
            return
        if dxl_id == BROADCAST_ID:
            if inst == INST_PING:
                for servo in sorted(self.servos.values(), key=lambda s: s.dxl_id):
                    self._status(servo, 0, self._ping_params(servo))
            return
        servo = self.servos.get(dxl_id)
        if servo is None:
            return
        if inst == INST_PING:
            self._status(servo, 0, self._ping_params(servo))
        elif inst == INST_READ:
            address, size = (
                int.from_bytes(params[0:2], "little"),
                int.from_bytes(params[2:4], "little"),
            )
            servo.advance()
            self._status(servo, 0, bytes(servo.table[address : address + size]))
        elif inst == INST_WRITE:
            address = int.from_bytes(params[0:2], "little")
            self._status(servo, servo.write(address, bytes(params[2:])))
        elif inst == INST_REBOOT:
            servo.table[HARDWARE_ERROR] = 0
            servo.table[TORQUE_ENABLE] = 0
            self._status(servo)
        else:
            self._status(servo, ERR_INSTRUCTION)

    @staticmethod
    def _ping_params(servo: EmulatedServo) -> bytes:
        return servo.model_number.to_bytes(2, "little") + bytes([52])  # firmware 52
