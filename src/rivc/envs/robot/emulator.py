"""A Dynamixel protocol 2.0 servo emulator on a pseudo-terminal, for tests without hardware.

:class:`ServoEmulator` opens a pty (``os.openpty()``) and answers, from a background thread,
the instruction packets that arrive on its master side as a chain of XM430-W350-T servos
would: header ``FF FF FD 00``, id, length, instruction, parameters, CRC-16 (polynomial
0x8005, the table of the protocol documentation), byte stuffing (``FF FF FD`` →
``FF FF FD FD``); PING, READ, WRITE, SYNC_READ and SYNC_WRITE (broadcast id 0xFE). The
:attr:`ServoEmulator.port` path (the pty's slave) is what ``dynamixel_sdk.PortHandler``
opens through pyserial, exactly as it opens ``/dev/ttyUSB0``.

Modelled: the control-table fields the environment uses (model number 1020 at 0, id 7,
baud rate 8, operating mode 11, max/min position limit 48/52, torque enable 64, LED 65,
hardware error status 70, profile velocity 112, goal position 116, moving 122, present
position 132, present temperature 146, indirect data 224..), EEPROM writes refused with an
access error while torque is on, goals outside the position limits refused with a data-limit
error, CRC errors answered with a CRC-error status, and the present position moving toward
the goal at the profile velocity (0 = the XM430's no-load top speed, 46 rpm) over real time.
Not modelled: current, voltage, temperature and load, PID dynamics, acceleration profiles,
overload shutdown, the return delay time, baud-rate changes, bulk/fast instructions.

Fault injection for tests: :meth:`ServoEmulator.silence` (a servo stops answering) and
:meth:`ServoEmulator.corrupt_next_reply` (the next status packet gets a wrong CRC).

``python -m rivc.envs.robot.emulator --ids 1 2 3 4`` runs one in the foreground and prints
its port.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
PING, READ, WRITE, SYNC_READ, SYNC_WRITE, STATUS = 0x01, 0x02, 0x03, 0x82, 0x83, 0x55
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS = (
    2, 3, 4, 5, 6, 7)

MODEL_XM430_W350 = 1020
ADDR = {"model_number": 0, "firmware": 6, "id": 7, "baud_rate": 8, "operating_mode": 11,
        "max_position_limit": 48, "min_position_limit": 52, "torque_enable": 64, "led": 65,
        "hardware_error": 70, "profile_velocity": 112, "goal_position": 116, "moving": 122,
        "present_position": 132, "present_temperature": 146, "indirect_data": 224}
"""XM430-W350-T control-table addresses (protocol 2.0) that the emulator models."""
EEPROM_END = 64
TABLE_SIZE = 256
RPM_PER_UNIT = 0.229
MAX_RPM = 46.0


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


CRC_TABLE = _crc_table()
"""The protocol 2.0 CRC-16 table (polynomial 0x8005, MSB first, initial value 0)."""


def crc16(data: bytes) -> int:
    """The Dynamixel protocol 2.0 CRC-16 of ``data`` (header to last parameter)."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of instruction + parameters: ``FF FF FD`` → ``FF FF FD FD``."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and out[-3:-1] == b"\xff\xff":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """The inverse of :func:`stuff`."""
    return bytes(b for i, b in enumerate(body)
                 if not (b == 0xFD and i >= 3 and body[i - 3:i] == b"\xff\xff\xfd"))


def encode_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A whole packet: header, id, length, stuffed instruction + params, CRC (little-endian)."""
    body = stuff(bytes([instruction]) + bytes(params))
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 2) + body
    return head + struct.pack("<H", crc16(head))


def status_packet(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet (instruction 0x55) with the error byte and ``params``."""
    return encode_packet(dxl_id, STATUS, bytes([error]) + bytes(params))


class PacketReader:
    """Splits a byte stream into packets: ``feed(bytes)`` → ``[(id, instr, params, crc_ok)]``.

    Bytes before a header are dropped (line noise); a packet whose CRC is wrong is returned
    with ``crc_ok = False``.
    """

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, int, bytes, bool]]:
        self.buf += data
        out = []
        while True:
            start = self.buf.find(HEADER)
            if start < 0:
                del self.buf[:max(len(self.buf) - 3, 0)]
                return out
            del self.buf[:start]
            if len(self.buf) < 7:
                return out
            length = struct.unpack_from("<H", self.buf, 5)[0]
            if len(self.buf) < 7 + length:
                return out
            raw = bytes(self.buf[:7 + length])
            del self.buf[:7 + length]
            ok = length >= 3 and crc16(raw[:-2]) == struct.unpack("<H", raw[-2:])[0]
            body = unstuff(raw[7:-2]) if length >= 3 else b"\x00"
            out.append((raw[4], body[0], body[1:], ok))


class EmulatedServo:
    """One XM430-W350-T: a control table and a position that moves toward the goal."""

    def __init__(self, *, dxl_id: int, position: int = 2048) -> None:
        if not 0 <= dxl_id <= 252:
            raise ValueError(f"servo id must be in 0..252, got {dxl_id!r}")
        self.id = dxl_id
        self.table = bytearray(TABLE_SIZE)
        self._put("model_number", MODEL_XM430_W350, 2)
        self._put("firmware", 48, 1)
        self._put("id", dxl_id, 1)
        self._put("baud_rate", 1, 1)
        self._put("operating_mode", 3, 1)
        self._put("max_position_limit", 4095, 4)
        self._put("min_position_limit", 0, 4)
        self._put("present_temperature", 30, 1)
        self._put("goal_position", position, 4)
        self.position = float(position)
        self.last = time.monotonic()
        self.answering = True
        self.torque_log: list[int] = []

    def _put(self, name: str, value: int, size: int) -> None:
        a = ADDR[name]
        self.table[a:a + size] = int(value).to_bytes(size, "little", signed=True)

    def get(self, name: str, size: int = 4) -> int:
        a = ADDR[name]
        return int.from_bytes(self.table[a:a + size], "little", signed=True)

    def update(self, now: float | None = None) -> None:
        """Advance the present position toward the goal by profile velocity × elapsed time."""
        now = time.monotonic() if now is None else now
        dt, self.last = now - self.last, now
        goal = float(self.get("goal_position"))
        if self.get("torque_enable", 1) and self.get("operating_mode", 1) == 3:
            units = self.get("profile_velocity")
            rpm = MAX_RPM if units == 0 else min(units * RPM_PER_UNIT, MAX_RPM)
            reach = rpm / 60.0 * 4096 * dt
            delta = goal - self.position
            self.position += max(-reach, min(reach, delta))
        self._put("present_position", round(self.position), 4)
        self._put("moving", int(abs(goal - self.position) > 0.5), 1)

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length < 1 or address + length > TABLE_SIZE:
            return ERR_DATA_LENGTH, b""
        self.update()
        return 0, bytes(self.table[address:address + length])

    def write(self, address: int, data: bytes) -> int:
        """Write ``data`` at ``address``; the status error (0 when accepted)."""
        if not data or address + len(data) > TABLE_SIZE:
            return ERR_DATA_LENGTH
        self.update()
        if address < EEPROM_END and self.get("torque_enable", 1):
            return ERR_ACCESS
        if address == ADDR["goal_position"] and len(data) == 4:
            goal = int.from_bytes(data, "little", signed=True)
            if not self.get("min_position_limit") <= goal <= self.get("max_position_limit"):
                return ERR_DATA_LIMIT
        if address == ADDR["torque_enable"]:
            if data[0] not in (0, 1):
                return ERR_DATA_RANGE
            self.torque_log.append(data[0])
            if data[0]:
                self._put("goal_position", round(self.position), 4)
        self.table[address:address + len(data)] = data
        return 0


class ServoEmulator:
    """Servos on a pseudo-terminal, answered from a background thread; see the module doc.

    Use as a context manager or call :meth:`start` / :meth:`stop`. ``positions`` gives the
    servos' starting positions in ticks (default 2048, the centre).
    """

    def __init__(self, *, ids, positions: dict[int, int] | None = None) -> None:
        ids = list(ids)
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"ids must be distinct servo ids, got {ids!r}")
        positions = positions or {}
        self.servos = {i: EmulatedServo(dxl_id=i, position=positions.get(i, 2048)) for i in ids}
        self.lock = threading.Lock()
        self.packets = 0
        self.crc_errors = 0
        self._corrupt = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.master = self.slave = -1
        self.port = ""

    def __enter__(self) -> ServoEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> ServoEmulator:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._thread = threading.Thread(target=self._serve, name="servo-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    # -- fault injection / inspection -------------------------------------------------------
    def silence(self, dxl_id: int, silent: bool = True) -> None:
        """Servo ``dxl_id`` stops answering (or answers again with ``silent=False``)."""
        self.servos[dxl_id].answering = not silent

    def corrupt_next_reply(self, n: int = 1) -> None:
        """The next ``n`` status packets go out with a wrong CRC."""
        self._corrupt = n

    def angle_ticks(self, dxl_id: int) -> int:
        """The present position (ticks) of servo ``dxl_id``, brought up to now."""
        with self.lock:
            s = self.servos[dxl_id]
            s.update()
            return round(s.position)

    # -- the serving thread -----------------------------------------------------------------
    def _serve(self) -> None:
        reader = PacketReader()
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            for packet in reader.feed(data):
                with self.lock:
                    reply = self.handle(*packet)
                if reply:
                    os.write(self.master, reply)

    def _status(self, dxl_id: int, error: int, params: bytes = b"") -> bytes:
        pkt = status_packet(dxl_id, error, params)
        if self._corrupt:
            self._corrupt -= 1
            pkt = pkt[:-2] + bytes([pkt[-2] ^ 0xFF, pkt[-1]])
        return pkt

    def handle(self, dxl_id: int, instruction: int, params: bytes, crc_ok: bool) -> bytes:
        """The bytes the chain sends back for one instruction packet."""
        self.packets += 1
        servo = self.servos.get(dxl_id)
        if not crc_ok:
            self.crc_errors += 1
            return self._status(dxl_id, ERR_CRC) if servo and servo.answering else b""
        if instruction in (SYNC_READ, SYNC_WRITE) and dxl_id == BROADCAST_ID:
            return self._sync(instruction, params)
        if dxl_id == BROADCAST_ID and instruction == PING:
            return b"".join(self._single(s, PING, b"") for s in self.servos.values()
                            if s.answering)
        if servo is None or not servo.answering:
            return b""
        return self._single(servo, instruction, params)

    def _single(self, servo: EmulatedServo, instruction: int, params: bytes) -> bytes:
        if instruction == PING:
            return self._status(servo.id, 0, struct.pack("<HB", MODEL_XM430_W350, 48))
        if instruction == READ and len(params) == 4:
            address, length = struct.unpack("<HH", params)
            error, data = servo.read(address, length)
            return self._status(servo.id, error, data)
        if instruction == WRITE and len(params) >= 3:
            address = struct.unpack_from("<H", params)[0]
            return self._status(servo.id, servo.write(address, params[2:]))
        return self._status(servo.id, ERR_INSTRUCTION)

    def _sync(self, instruction: int, params: bytes) -> bytes:
        if len(params) < 4:
            return b""
        address, length = struct.unpack_from("<HH", params)
        rest = params[4:]
        if instruction == SYNC_READ:
            out = []
            for i in rest:
                s = self.servos.get(i)
                if s is not None and s.answering:
                    error, data = s.read(address, length)
                    out.append(self._status(i, error, data))
            return b"".join(out)
        for k in range(0, len(rest) - length, length + 1):
            s = self.servos.get(rest[k])
            if s is not None and s.answering:
                s.write(address, rest[k + 1:k + 1 + length])
        return b""


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="Emulated Dynamixel XM430 servos on a pty.")
    p.add_argument("--ids", type=int, nargs="+", default=[1, 2, 3, 4])
    args = p.parse_args(argv)
    with ServoEmulator(ids=args.ids) as emu:
        print(emu.port, flush=True)
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            return 0


if __name__ == "__main__":
    raise SystemExit(main())
