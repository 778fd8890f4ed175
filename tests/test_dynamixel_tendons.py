"""The MOE servo backend against a byte-level Protocol 2.0 emulator on a pty.

The real dynamixel_sdk PortHandler/PacketHandler talk to tests/dxl_emulator.py; nothing of the
SDK is mocked.
"""

from __future__ import annotations

import errno
import random

import numpy as np
import pytest
import serial
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from moecare_tasks.rigs import dynamixel_tendons as dt
from moecare_tasks.rigs.dynamixel_tendons import DynamixelConfig, DynamixelTendons
from moecare_tasks.rigs.interfaces import RigFault
from tests.dxl_emulator import (
    INST_SYNC_READ,
    INST_SYNC_WRITE,
    DxlBus,
    EmulatedServo,
    crc16,
    packet,
)

IDS = (1, 2, 3, 4)


@pytest.fixture
def bus():
    with DxlBus([EmulatedServo(i) for i in IDS]) as emulated:
        yield emulated


def open_tendons(bus: DxlBus, **overrides) -> DynamixelTendons:
    return DynamixelTendons(DynamixelConfig(port=bus.port_name, **overrides))


# -- the emulator speaks the protocol the SDK speaks -----------------------------------------


def test_crc_matches_the_sdk_and_the_manual_example():
    sdk = PacketHandler(2.0)
    rng = random.Random(0)
    for _ in range(50):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        assert crc16(data) == sdk.updateCRC(0, list(data), len(data))
    # e-Manual Protocol 2.0 ping of ID 1: FF FF FD 00 01 03 00 01 19 4E
    assert packet(1, 0x01) == bytes.fromhex("FFFFFD0001030001194E")


def test_byte_stuffing_both_ways_through_the_real_sdk(bus):
    port = PortHandler(bus.port_name)
    assert port.openPort() and port.setBaudRate(1_000_000)
    sdk = PacketHandler(2.0)
    value = 0x00FDFFFF  # little-endian FF FF FD 00: the SDK must stuff it, the servo unstuff it
    result, error = sdk.write4ByteTxRx(port, 2, 20, value)  # Homing Offset, EEPROM, torque off
    assert (result, error) == (COMM_SUCCESS, 0)
    assert bus.servos[2].get(20, 4) == value
    read, result, error = sdk.read4ByteTxRx(port, 2, 20)  # the status packet is stuffed too
    assert (read, result, error) == (value, COMM_SUCCESS, 0)
    port.closePort()


def test_emulator_refuses_eeprom_writes_with_torque_on_and_reports_crc_errors(bus):
    port = PortHandler(bus.port_name)
    assert port.openPort() and port.setBaudRate(1_000_000)
    sdk = PacketHandler(2.0)
    assert sdk.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
    result, error = sdk.write1ByteTxRx(port, 1, 11, 5)
    assert result == COMM_SUCCESS and error == 7  # access error: EEPROM locked by torque
    assert bus.servos[1].get(11, 1) == 3
    corrupt = bytearray(packet(1, 0x01))
    corrupt[-1] ^= 0xFF
    port.writePort(bytes(corrupt))
    port.setPacketTimeout(11)
    status, result = sdk.rxPacket(port, False)
    assert result == COMM_SUCCESS and status[8] == 3  # CRC error in the status packet
    port.closePort()


# -- the backend -------------------------------------------------------------------------------


def test_open_configures_mode_and_current_with_torque_off_then_enables_torque(bus):
    tendons = open_tendons(bus, current_limit_a=0.6)
    bus.settle()
    for servo in bus.servos.values():
        eeprom_writes = [w for w in servo.writes if w[0] in (11, 38)]
        assert eeprom_writes == [(11, 5, False), (38, 600, False)]
        assert servo.get(102, 2) == 600
        assert servo.get(64, 1) == 1
    tendons.close()
    bus.settle()
    assert all(servo.get(64, 1) == 0 for servo in bus.servos.values())


def test_goals_reach_the_servos_in_one_sync_write_and_one_sync_read_per_step(bus):
    tendons = open_tendons(bus, error_check_every_steps=1000)
    goal = np.array([0.004, -0.002, 0.0, 0.001])
    tendons.set_goal(goal)
    writes_before = len(bus.instructions(INST_SYNC_WRITE))
    reads_before = len(bus.instructions(INST_SYNC_READ))
    for _ in range(20):
        tendons.step()
    assert len(bus.instructions(INST_SYNC_WRITE)) - writes_before == 20
    assert len(bus.instructions(INST_SYNC_READ)) - reads_before == 20
    last_write = bus.instructions(INST_SYNC_WRITE)[-1]
    assert int.from_bytes(last_write[8:10], "little") == 116  # Goal Position, all four servos
    assert [last_write[12 + 5 * k] for k in range(4)] == list(IDS)
    state = tendons.state()
    resolution_m = 2 * np.pi * 0.005 / 4096
    np.testing.assert_allclose(state.displacement_m, goal, atol=resolution_m)
    assert state.errors == {}
    tendons.close()


def test_goals_are_clamped_to_the_per_servo_limits(bus):
    tendons = open_tendons(
        bus,
        min_displacement_m=(-0.002, -0.008, -0.008, -0.008),
        max_displacement_m=(0.003, 0.008, 0.008, 0.008),
        direction=(1, -1, 1, 1),
    )
    tendons.set_goal(np.array([0.05, 0.004, -0.05, 0.0]))
    for _ in range(40):
        tendons.step()
    cfg = tendons.config
    np.testing.assert_allclose(
        tendons.state().displacement_m, [0.003, 0.004, -0.008, 0.0], atol=1e-5
    )
    bus.settle()
    expected_ticks = cfg.to_ticks(np.array([0.003, 0.004, -0.008, 0.0]))
    assert [bus.servos[i].get(116, 4, signed=True) for i in IDS] == expected_ticks.tolist()
    assert expected_ticks[1] < 2048  # direction -1: positive displacement is negative ticks
    with pytest.raises(ValueError, match="4 finite"):
        tendons.set_goal(np.array([0.0, np.nan, 0.0, 0.0]))
    tendons.close()


def test_ticks_and_displacement_round_trip():
    cfg = DynamixelConfig(zero_ticks=(2000, 2100, 1900, 2048), direction=(1, -1, 1, -1))
    d = np.array([0.005, -0.003, 0.0, 0.0071])
    np.testing.assert_allclose(cfg.to_displacement_m(cfg.to_ticks(d)), d, atol=1e-5)
    one_rev = cfg.to_ticks(np.array([2 * np.pi * 0.005, 0, 0, 0]))[0] - 2000
    assert one_rev == 4096


def test_hardware_error_is_reported_by_servo_id(bus):
    tendons = open_tendons(bus, error_check_every_steps=2)
    bus.servos[3].raise_hardware_error(0x20)
    for _ in range(2):
        tendons.step()
    errors = tendons.state().errors
    assert list(errors) == [2]
    assert "servo ID 3" in errors[2] and "overload" in errors[2] and "reboot" in errors[2]
    tendons.close()


def test_hardware_error_present_at_start_refuses_to_open(bus):
    bus.servos[2].raise_hardware_error(0x04)
    with pytest.raises(RigFault, match=r"servo ID 2 hardware error: overheating"):
        open_tendons(bus)


def test_servo_that_stops_answering_mid_run_is_named(bus):
    tendons = open_tendons(bus)
    tendons.step()
    bus.servos[4].answering = False
    tendons.step()
    assert tendons.fault is not None
    assert "servo ID [4] stopped answering" in tendons.fault
    tendons.close()


def test_missing_id_names_the_ids_the_bus_has():
    with DxlBus([EmulatedServo(i) for i in (1, 2, 3, 7)]) as bus, pytest.raises(RigFault) as info:
        open_tendons(bus)
    message = str(info.value)
    assert "no status packet from servo ID [4]" in message
    assert "found IDs [1, 2, 3, 7]" in message and "servo_ids" in message


def test_baud_mismatch_gives_no_status_packet_and_says_check_the_baud():
    with DxlBus([EmulatedServo(i) for i in IDS], baud_rate=57600) as bus:
        with pytest.raises(RigFault) as info:
            open_tendons(bus, baud_rate=1_000_000)
        message = str(info.value)
        assert "no status packet from servo ID [1, 2, 3, 4]" in message
        assert "baud rate" in message and "57600" in message
        open_tendons(bus, baud_rate=57600).close()  # the right rate works


def test_wrong_model_is_refused():
    servos = [EmulatedServo(i) for i in IDS]
    servos[1] = EmulatedServo(2, model_number=1200)
    with DxlBus(servos) as bus, pytest.raises(RigFault, match="ID 2 is model 1200"):
        open_tendons(bus)


def test_missing_port():
    with pytest.raises(RigFault, match=r"/dev/ttyMOE404 does not exist.*by-id"):
        DynamixelTendons(DynamixelConfig(port="/dev/ttyMOE404"))


def test_permission_denied_says_dialout(monkeypatch, bus):
    # These tests run as root, where file modes do not deny; raise what pyserial raises.
    def denied(*args, **kwargs):
        raise serial.SerialException(errno.EACCES, "could not open port: [Errno 13] Permission")

    monkeypatch.setattr(serial, "Serial", denied)
    with pytest.raises(RigFault, match="dialout"):
        open_tendons(bus)


def test_busy_port(bus):
    first = open_tendons(bus)
    with pytest.raises(RigFault, match="is busy"):
        open_tendons(bus)
    first.close()
    open_tendons(bus).close()  # released on close


def test_latency_timer_warning(tmp_path):
    device = tmp_path / "dev" / "ttyUSB0"
    device.parent.mkdir()
    device.touch()
    link = tmp_path / "usb-FTDI_U2D2"
    link.symlink_to(device)
    sysfs = tmp_path / "sys"
    (sysfs / "ttyUSB0").mkdir(parents=True)
    (sysfs / "ttyUSB0" / "latency_timer").write_text("16\n")
    warning = dt.latency_timer_warning(str(link), sysfs)
    assert warning is not None and "16 ms" in warning and "echo 1 | sudo tee" in warning
    (sysfs / "ttyUSB0" / "latency_timer").write_text("1\n")
    assert dt.latency_timer_warning(str(link), sysfs) is None
    assert dt.latency_timer_warning("/dev/pts/0", sysfs) is None  # not a USB serial device


def test_config_validation():
    with pytest.raises(ValueError, match="baud_rate"):
        DynamixelConfig(baud_rate=12345)
    with pytest.raises(ValueError, match="distinct"):
        DynamixelConfig(servo_ids=(1, 1, 2, 3))
    with pytest.raises(ValueError, match=r"2\.352"):
        DynamixelConfig(current_limit_a=3.0)


def test_a_tendon_found_over_pulled_is_reported_and_pulled_back_inside_the_limits():
    servos = [EmulatedServo(i) for i in IDS]
    servos[0] = EmulatedServo(1, position_ticks=2048 + 2000)  # ~15 mm: beyond the 8 mm limit
    with DxlBus(servos) as bus:
        tendons = open_tendons(bus)
        tendons.step()
        assert "over-pulled" in tendons.state().errors[0]
        assert "servo ID 1" in tendons.state().errors[0]
        for _ in range(60):
            tendons.step()
        assert tendons.state().errors == {}
        assert tendons.state().displacement_m[0] == pytest.approx(0.008, abs=1e-5)
        tendons.close()
