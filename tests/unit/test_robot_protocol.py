"""Dynamixel protocol 2.0: the emulator's packets against the real dynamixel_sdk, over a pty."""

import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sdk = pytest.importorskip("dynamixel_sdk")
cv2 = pytest.importorskip("cv2")

from rivc.envs.robot import MissingExtra, require  # noqa: E402
from rivc.envs.robot.camera import find_ball, observe  # noqa: E402
from rivc.envs.robot.config import (  # noqa: E402
    BallConfig,
    ConfigError,
    dump_config,
    load_config,
    parse_config,
)
from rivc.envs.robot.emulator import (  # noqa: E402
    ADDR,
    PING,
    READ,
    WRITE,
    PacketReader,
    ServoEmulator,
    crc16,
    encode_packet,
    stuff,
    unstuff,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "robot.example.toml"


class CapturePort:
    """Stands in for a PortHandler in SDK calls that only transmit."""

    is_using = False

    def clearPort(self):
        pass

    def writePort(self, packet):
        self.sent = bytes(packet)
        return len(packet)


@pytest.fixture
def emu():
    with ServoEmulator(ids=[1, 2]) as e:
        yield e


@pytest.fixture
def bus(emu):
    port = sdk.PortHandler(emu.port)
    assert port.setBaudRate(57600)
    yield port, sdk.PacketHandler(2.0)
    port.closePort()


# -- packets -------------------------------------------------------------------------------------
def test_crc_matches_the_protocol_docs_and_the_sdk():
    # the e-manual's PING example: FF FF FD 00 01 03 00 01 | CRC 19 4E
    assert encode_packet(1, PING).hex(" ") == "ff ff fd 00 01 03 00 01 19 4e"
    ph = sdk.PacketHandler(2.0)
    rng = random.Random(0)
    for n in (0, 1, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == ph.updateCRC(0, list(data), n)


def test_instruction_packets_equal_the_sdks_bytes_and_its_stuffing():
    ph = sdk.PacketHandler(2.0)
    port = CapturePort()
    txpacket = [0] * 16
    txpacket[4], txpacket[5], txpacket[7] = 1, 9, WRITE
    txpacket[8:14] = [116, 0, 0x10, 0x08, 0, 0]
    assert ph.txPacket(port, txpacket) == sdk.COMM_SUCCESS
    assert port.sent == encode_packet(1, WRITE, bytes([116, 0, 0x10, 0x08, 0, 0]))
    value = [0xFF, 0xFF, 0xFD, 0x00]  # needs stuffing: FF FF FD -> FF FF FD FD
    raw = [0xFF, 0xFF, 0xFD, 0x00, 1, 9, 0, WRITE, 224, 0, *value, 0, 0]
    stuffed = ph.addStuffing(raw)  # the SDK's stuffing; its txPacket drops it (see below)
    ours = encode_packet(1, WRITE, bytes([224, 0, *value]))
    assert bytes(stuffed[:-2]) == ours[:-2] and b"\xff\xff\xfd\xfd" in ours[7:]
    body = bytes(range(250, 256)) + b"\xff\xff\xfd\xff\xff\xfd\xfd"
    assert unstuff(stuff(body)) == body


def test_the_sdk_sends_unstuffed_packets_which_the_emulator_still_reads():
    """dynamixel-sdk 4.1.0's txPacket ignores addStuffing's result when the packet grows,
    so FF FF FD in the parameters goes out unstuffed; the length field still frames it."""
    ph = sdk.PacketHandler(2.0)
    port = CapturePort()
    txpacket = [0] * 16
    txpacket[4], txpacket[5], txpacket[7] = 1, 9, WRITE
    txpacket[8:14] = [224, 0, 0xFF, 0xFF, 0xFD, 0x00]
    assert ph.txPacket(port, txpacket) == sdk.COMM_SUCCESS
    assert port.sent[5] == 9 and b"\xff\xff\xfd\xfd" not in port.sent[7:]
    assert PacketReader().feed(port.sent) == [(1, WRITE, bytes(txpacket[8:14]), True)]


def test_the_packet_reader_skips_noise_waits_for_the_rest_and_flags_bad_crcs():
    reader = PacketReader()
    pkt = encode_packet(2, READ, bytes([132, 0, 4, 0]))
    assert reader.feed(b"\x00\xff\x12" + pkt[:5]) == []
    assert reader.feed(pkt[5:]) == [(2, READ, bytes([132, 0, 4, 0]), True)]
    bad = pkt[:-1] + bytes([pkt[-1] ^ 1])
    assert reader.feed(bad + pkt) == [(2, READ, bytes([132, 0, 4, 0]), False),
                                      (2, READ, bytes([132, 0, 4, 0]), True)]


# -- the emulator through the SDK's real serial handling ------------------------------------------
def test_ping_read_write_round_trips(bus):
    port, ph = bus
    model, result, error = ph.ping(port, 1)
    assert (model, result, error) == (1020, sdk.COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 2, ADDR["present_position"]) == (2048, sdk.COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 1, ADDR["indirect_data"], 0x00FDFFFF) == (sdk.COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 1, ADDR["indirect_data"]) == (0x00FDFFFF, sdk.COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 1, ADDR["operating_mode"])[0] == 3


def test_sync_write_and_sync_read_move_the_servos_at_the_profile_velocity(bus, emu):
    port, ph = bus
    for i in (1, 2):
        assert ph.write4ByteTxRx(port, i, ADDR["profile_velocity"], 100) == (0, 0)  # 22.9 rpm
        assert ph.write1ByteTxRx(port, i, ADDR["torque_enable"], 1) == (0, 0)
    write = sdk.GroupSyncWrite(port, ph, ADDR["goal_position"], 4)
    for i, goal in ((1, 2448), (2, 1848)):
        write.addParam(i, list(goal.to_bytes(4, "little")))
    t0 = time.monotonic()
    assert write.txPacket() == sdk.COMM_SUCCESS
    read = sdk.GroupSyncRead(port, ph, ADDR["present_position"], 4)
    for i in (1, 2):
        read.addParam(i)
    time.sleep(0.1)
    assert read.txRxPacket() == sdk.COMM_SUCCESS
    moved = read.getData(1, ADDR["present_position"], 4) - 2048
    speed = 100 * 0.229 / 60 * 4096  # ticks/s
    elapsed = time.monotonic() - t0
    assert 0.08 * speed <= moved <= elapsed * speed + 2  # on its way, not there yet
    time.sleep(0.35)
    assert read.txRxPacket() == sdk.COMM_SUCCESS
    assert read.getData(1, ADDR["present_position"], 4) == 2448
    assert read.getData(2, ADDR["present_position"], 4) == 1848


def test_a_corrupted_status_packet_is_rx_corrupt(bus, emu):
    port, ph = bus
    emu.corrupt_next_reply()
    _, result, _ = ph.ping(port, 1)
    assert result == sdk.COMM_RX_CORRUPT
    assert ph.ping(port, 1)[1] == sdk.COMM_SUCCESS


def test_a_corrupted_instruction_packet_gets_a_crc_error_status(bus, emu):
    port, ph = bus
    pkt = bytearray(encode_packet(1, READ, bytes([132, 0, 4, 0])))
    pkt[-2] ^= 0x55
    port.writePort(bytes(pkt))
    port.setPacketTimeout(15)
    rx, result = ph.rxPacket(port, False)
    assert result == sdk.COMM_SUCCESS and rx[8] == 3  # ERRNUM_CRC
    assert "CRC" in ph.getRxPacketError(rx[8])
    assert emu.crc_errors == 1


def test_a_silent_servo_times_out(bus, emu):
    port, ph = bus
    emu.silence(2)
    assert ph.ping(port, 2)[1] == sdk.COMM_RX_TIMEOUT
    assert ph.ping(port, 1)[1] == sdk.COMM_SUCCESS
    emu.silence(2, False)
    assert ph.ping(port, 2)[1] == sdk.COMM_SUCCESS


def test_eeprom_is_locked_with_torque_on_and_goals_respect_the_position_limits(bus):
    port, ph = bus
    assert ph.write4ByteTxRx(port, 1, ADDR["max_position_limit"], 3000) == (0, 0)
    assert ph.write1ByteTxRx(port, 1, ADDR["torque_enable"], 1) == (0, 0)
    assert ph.write1ByteTxRx(port, 1, ADDR["operating_mode"], 3) == (0, 7)  # access error
    assert ph.write4ByteTxRx(port, 1, ADDR["goal_position"], 3001) == (0, 6)  # data limit
    assert ph.read4ByteTxRx(port, 1, ADDR["goal_position"])[0] == 2048


# -- config ---------------------------------------------------------------------------------------
def test_the_example_config_loads_and_round_trips(tmp_path):
    cfg = load_config(EXAMPLE)
    assert cfg.joint("agent", "pan").id == 1 and cfg.control.period_s == 0.2
    assert cfg.joint("agent", "pan").ticks(1000) == cfg.joint("agent", "pan").ticks(60)
    back = load_config(dump_config(cfg, tmp_path / "r.toml"))
    assert back.joints == cfg.joints and back.camera == cfg.camera and back.ball == cfg.ball


def _minimal(**over):
    d = {"serial": {"port": "/dev/ttyUSB0"},
         "agent": {"pan": {"id": 1}, "tilt": {"id": 2}},
         "target": {"pan": {"id": 3}, "tilt": {"id": 4}}}
    for key, value in over.items():
        *path, last = key.split("__")
        t = d
        for p in path:
            t = t.setdefault(p, {})
        t[last] = value
    return d


@pytest.mark.parametrize("over,match", [
    ({"serial__baudrate": 12345}, r"serial\.baudrate must be one of 9600, 57600"),
    ({"agent__pan__id": 3}, r"target\.pan\.id = 3 is also the id of agent pan"),
    ({"agent__tilt__limits_deg": [10, -10]}, r"agent\.tilt\.limits_deg must be \[a, b\]"),
    ({"control__period": 0.1}, r"control\.period is not a known key; allowed in \[control\]"),
    ({"control__period_s": 0}, r"control\.period_s must be >= 0.005"),
    ({"camera__source": "webcam"}, r"camera\.source must be one of 'opencv', 'emulator'"),
    ({"ball__hsv_low": [5, 120]}, r"ball\.hsv_low must be three integers in 0\.\.255"),
    ({"trajectory__kind": "circle"}, r"trajectory\.kind must be one of 'figure8', 'random'"),
    ({"target__pan__sign": 2}, r"target\.pan\.sign must be one of 1, -1"),
    ({"extra__x": 1}, r"extra is not a known table"),
])
def test_config_errors_name_the_key_and_what_is_allowed(over, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(_minimal(**over))


def test_missing_keys_and_files_are_named(tmp_path):
    d = _minimal()
    del d["target"]["tilt"]["id"]
    with pytest.raises(ConfigError, match=r"target\.tilt\.id is missing"):
        parse_config(d)
    with pytest.raises(ConfigError, match=r"serial is missing"):
        parse_config({k: v for k, v in _minimal().items() if k != "serial"})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[serial\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")


def test_a_missing_extra_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(MissingExtra, match=r'pip install "rivc\[robot\]"'):
        require("cv2")


def test_import_rivc_does_not_import_the_robot_extras():
    code = ("import sys, rivc, rivc.envs, rivc.envs.robot.env, gymnasium as gym; "
            "assert 'PanTiltRobot-v0' in gym.registry; "
            "assert 'cv2' not in sys.modules and 'dynamixel_sdk' not in sys.modules")
    assert os.system(f'{sys.executable} -c "{code}"') == 0


# -- ball detection -------------------------------------------------------------------------------
def test_the_ball_is_found_by_colour_and_scaled_to_the_observation():
    frame = np.zeros((120, 160, 3), np.uint8)
    cv2.circle(frame, (120, 30), 6, (0, 128, 255), -1)  # orange, BGR
    cv2.circle(frame, (40, 90), 6, (255, 255, 255), -1)  # a white distractor
    ball = BallConfig()
    (u, v), area = find_ball(frame, ball)
    assert abs(u - 120.5) < 0.5 and abs(v - 30.5) < 0.5 and area > 100
    seen = observe(frame, ball)
    assert seen["frame"].shape == (84, 84) and seen["frame"].dtype == np.uint8
    assert seen["ball_px"] == pytest.approx((u * 84 / 160, v * 84 / 120))
    gone = observe(np.zeros((120, 160, 3), np.uint8), ball)
    assert gone["ball_px"] is None and gone["distance_px"] == 84.0
