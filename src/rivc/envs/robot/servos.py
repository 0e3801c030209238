"""The servo bus: Dynamixel protocol 2.0 through the official ``dynamixel_sdk``.

:class:`ServoBus` owns one serial port (``PortHandler`` + protocol 2.0 ``PacketHandler``) and
the joints on it. Every transaction takes the bus lock (the SDK is not thread-safe, and the
watchdog thread shares the bus), is retried ``retries`` times on a communication failure, and
then raises :class:`ServoError` naming the servo's role and id ("agent pan, id 1"). Goal
positions are clamped to the joint's limits (:meth:`JointConfig.ticks`) before they are
written: no code path writes an unclamped goal.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

from rivc.envs.robot import require
from rivc.envs.robot.config import JointConfig

ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
POSITION_MODE = 3

try:  # what pyserial lets through when the adapter is unplugged mid-run
    import termios
    _PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, termios.error)
except ImportError:  # not POSIX
    _PORT_ERRORS = (OSError,)


class ServoError(RuntimeError):
    """A servo that does not answer, or answers with an error."""


def _signed32(v: int) -> int:
    return v - (1 << 32) if v & 0x80000000 else v


def _le32(v: int) -> list[int]:
    return list(int(v & 0xFFFFFFFF).to_bytes(4, "little"))


class ServoBus:
    """The joints sharing one serial port; see the module docstring."""

    def __init__(self, *, port: str, baudrate: int, joints: list[JointConfig],
                 retries: int = 3) -> None:
        if not joints:
            raise ValueError("a servo bus needs at least one joint")
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries!r}")
        sdk = require("dynamixel_sdk")
        self.sdk, self.port_name, self.retries = sdk, port, retries
        self.joints = list(joints)
        self.lock = threading.RLock()
        self.clamped = 0
        self.port = sdk.PortHandler(port)
        self.packet = sdk.PacketHandler(2.0)
        try:
            opened = self.port.setBaudRate(baudrate)  # opens the port at that rate
        except Exception as e:  # pyserial's SerialException, OSError, ...
            raise ServoError(f"cannot open servo port {port!r}: {e}") from None
        if not opened:
            raise ServoError(f"cannot open servo port {port!r} at {baudrate} baud")
        self.is_open = True

    # -- errors -------------------------------------------------------------------------------
    def name(self, joint: JointConfig) -> str:
        return f"{joint.role}, id {joint.id} on {self.port_name}"

    def _check(self, joint: JointConfig, what: str, result: int, error: int = 0) -> None:
        if result != self.sdk.COMM_SUCCESS:
            raise ServoError(f"{self.name(joint)} did not answer {what}: "
                             f"{self.packet.getTxRxResult(result)} (check its power, cable, "
                             f"id and baud rate)")
        if error & 0x7F:
            raise ServoError(f"{self.name(joint)} refused {what}: "
                             f"{self.packet.getRxPacketError(error)}")

    @contextmanager
    def _io(self):
        """The bus lock, with the port's own failures (an unplugged adapter: ``OSError``,
        ``termios.error`` from inside the SDK) turned into a :class:`ServoError` that names
        the port; the SDK's busy flag is cleared so that a later transaction may try again."""
        with self.lock:
            try:
                yield
            except _PORT_ERRORS as e:
                self.port.is_using = False
                raise ServoError(f"servo port {self.port_name} failed: {e!r} (was the adapter "
                                 f"unplugged, or the port closed?)") from e

    def _retry(self, joint: JointConfig, what: str, call):
        """``call()`` → (value, result, error), retried on communication failures."""
        with self._io():
            for attempt in range(self.retries):
                value, result, error = call()
                if result == self.sdk.COMM_SUCCESS or attempt == self.retries - 1:
                    break
            self._check(joint, what, result, error)
            return value

    # -- single servos ------------------------------------------------------------------------
    def ping(self, joint: JointConfig) -> int:
        """The model number of ``joint``'s servo (1020 for an XM430-W350)."""
        return self._retry(joint, "a ping", lambda: self.packet.ping(self.port, joint.id))

    def read4(self, joint: JointConfig, address: int, what: str) -> int:
        return _signed32(self._retry(
            joint, f"a read of {what}",
            lambda: self.packet.read4ByteTxRx(self.port, joint.id, address)))

    def write(self, joint: JointConfig, address: int, size: int, value: int, what: str) -> None:
        fn = {1: self.packet.write1ByteTxRx, 4: self.packet.write4ByteTxRx}[size]
        self._retry(joint, f"a write of {what}",
                    lambda: (None, *fn(self.port, joint.id, address, value)))

    def torque(self, joint: JointConfig, on: bool) -> None:
        self.write(joint, ADDR_TORQUE_ENABLE, 1, int(on), f"torque {'on' if on else 'off'}")

    def read_torque(self, joint: JointConfig) -> bool:
        return bool(self._retry(
            joint, "a read of torque enable",
            lambda: self.packet.read1ByteTxRx(self.port, joint.id, ADDR_TORQUE_ENABLE)))

    def setup(self, joint: JointConfig, profile_velocity: int) -> None:
        """Torque off, position-control mode, profile velocity (torque stays off)."""
        self.torque(joint, False)
        self.write(joint, ADDR_OPERATING_MODE, 1, POSITION_MODE, "operating mode")
        self.write(joint, ADDR_PROFILE_VELOCITY, 4, profile_velocity, "profile velocity")

    def position_limits(self, joint: JointConfig) -> tuple[int, int]:
        """The servo's own (min, max) position limit registers, ticks."""
        return (self.read4(joint, ADDR_MIN_POSITION_LIMIT, "min position limit"),
                self.read4(joint, ADDR_MAX_POSITION_LIMIT, "max position limit"))

    # -- the joints together --------------------------------------------------------------------
    def torque_all(self, on: bool) -> None:
        for j in self.joints:
            self.torque(j, on)

    def write_goals(self, goals_deg: dict[str, float]) -> dict[str, int]:
        """GroupSyncWrite of goal positions, ``{role: degrees}``, each clamped to its limits
        first; returns the ticks written."""
        ticks = {}
        with self._io():
            group = self.sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
            for j in self.joints:
                if j.role not in goals_deg:
                    continue
                lo, hi = j.limits_deg
                if not lo <= goals_deg[j.role] <= hi:
                    self.clamped += 1
                ticks[j.role] = j.ticks(goals_deg[j.role])
                group.addParam(j.id, _le32(ticks[j.role]))
            if ticks:
                result = group.txPacket()
                if result != self.sdk.COMM_SUCCESS:
                    raise ServoError(f"goal positions to {self.port_name} not sent: "
                                     f"{self.packet.getTxRxResult(result)}")
        return ticks

    def write_goal_ticks(self, goals: dict[str, int]) -> None:
        """GroupSyncWrite of raw goal ticks, each clamped to its joint's tick limits."""
        with self._io():
            group = self.sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
            for j in self.joints:
                if j.role in goals:
                    lo, hi = j.tick_limits()
                    group.addParam(j.id, _le32(min(max(int(goals[j.role]), lo), hi)))
            group.txPacket()

    def read_positions(self) -> dict[str, int]:
        """GroupSyncRead of every joint's present position (ticks); on a failure each servo
        is pinged to name the one that does not answer."""
        with self._io():
            for _ in range(self.retries):
                group = self.sdk.GroupSyncRead(self.port, self.packet, ADDR_PRESENT_POSITION, 4)
                for j in self.joints:
                    group.addParam(j.id)
                if group.txRxPacket() == self.sdk.COMM_SUCCESS and all(
                        group.isAvailable(j.id, ADDR_PRESENT_POSITION, 4) for j in self.joints):
                    return {j.role: _signed32(group.getData(j.id, ADDR_PRESENT_POSITION, 4))
                            for j in self.joints}
            for j in self.joints:
                self.ping(j)
            raise ServoError(f"present positions from {self.port_name}: the sync read failed "
                             f"{self.retries} times although every servo answers a ping")

    def recover(self) -> None:
        """Make the port usable again after a transaction that was cut short: Ctrl-C in the
        middle of a read leaves the SDK's port marked busy (every later packet would get
        ``COMM_PORT_BUSY``) and half a reply in the input buffer."""
        with self.lock:
            self.port.is_using = False
            try:
                self.port.clearPort()
            except _PORT_ERRORS:  # the port is gone; the next packet says so
                pass

    def close(self, *, torque_off: bool = True) -> list[str]:
        """Torque off every joint (best effort: the failures are returned) and close the port."""
        failures = []
        if not self.is_open:
            return failures
        with self.lock:
            if torque_off:
                self.recover()
                for j in self.joints:
                    try:
                        self.torque(j, False)
                    except ServoError as e:
                        failures.append(str(e))
            try:
                self.port.closePort()
            except _PORT_ERRORS as e:  # an unplugged adapter: the file descriptor is gone anyway
                failures.append(f"servo port {self.port_name}: closing failed: {e!r}")
            finally:
                self.is_open = False
        return failures
