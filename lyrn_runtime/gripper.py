"""Grippers for the closed loop: a small protocol, the Robotiq 2F-85 over its URCap socket, and a wait.

``Gripper``: ``activate()`` (blocking, before the loop), ``open()`` / ``close()`` (start a motion and return:
True when the gripper took the command, False when it refused it), ``is_moving()``, ``object_detected()``
(the fingers stopped on something before the requested position) and ``disconnect()``. On convergence the
loop (``lyrn_runtime.loop``) calls ``open()``, then waits for the fingers while it keeps kicking the
controller's watchdog, so a real gripper's ``open()`` returns as soon as the command is taken. A gripper that
does not answer, closes the connection or replies something unexpected raises ``GripperError`` (a
``LyrnError``: one line in the CLI; in the loop, a stop). The simulator's gripper
(``lyrn_runtime.sim.gripper.SimGripper``) has the same methods.

Robotiq 2F-85 (``RobotiqGripper``): the Robotiq URCap on the UR controller serves the gripper's registers on
TCP port 63352 as ASCII lines, ``SET <VAR> <n> [<VAR> <n> ...]\\n`` answered ``ack`` and ``GET <VAR>\\n``
answered ``<VAR> <n>`` (with or without a trailing newline). Registers: ``ACT`` (1 activates, 0 resets),
``ATR`` (auto-release, 0 off), ``GTO`` (1: go to the requested position), ``POS`` (request, 0 open .. 255
closed; read: the measured position), ``SPE`` / ``FOR`` (speed and force, 0-255), ``STA`` (0 reset,
1 activating, 3 active), ``PRE`` (echo of the position request), ``OBJ`` (``ObjectStatus``) and ``FLT``
(fault code, 0 none). Activation moves the fingers through their stroke.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Protocol, runtime_checkable

from lyrn_runtime.errors import LyrnError

ACTIVE = 3  # STA of an activated gripper


class GripperError(LyrnError, RuntimeError):
    """A gripper that cannot be reached, does not answer in time or replies something unexpected (the message
    names the gripper, the command and the reply)."""


class ObjectStatus(IntEnum):
    """Robotiq ``OBJ``: where the fingers are relative to their last position request."""

    MOVING = 0  # moving towards the requested position
    STOPPED_OPENING = 1  # stopped on a contact while opening (the paper's inner grasp)
    STOPPED_CLOSING = 2  # stopped on a contact while closing
    AT_POSITION = 3  # at the requested position: no object (or it was lost)


@runtime_checkable
class Gripper(Protocol):
    def activate(self) -> None:
        """Make the gripper ready for motions (blocking); raises ``GripperError`` when it cannot."""
        ...

    def open(self) -> bool:
        """Start opening; False when the gripper refused the command."""
        ...

    def close(self) -> bool:
        """Start closing; False when the gripper refused the command."""
        ...

    def is_moving(self) -> bool:
        """Whether the fingers are still on their way to the last requested position."""
        ...

    def object_detected(self) -> bool:
        """Whether the fingers stopped on an object before the requested position."""
        ...

    def disconnect(self) -> None: ...


def wait_at_rest(
    gripper: Gripper,
    timeout: float,
    poll: float = 0.01,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    name: str = "the gripper",
) -> None:
    """Block until ``gripper.is_moving()`` is False, polling every ``poll`` s; ``GripperError`` (naming
    ``name``) after ``timeout`` s. Only for waits outside the control loop (nothing else runs meanwhile)."""
    t_end = clock() + timeout
    while gripper.is_moving():
        if clock() >= t_end:
            raise GripperError(f"{name} still moves {timeout:g} s after its command")
        sleep(poll)


@dataclass(frozen=True)
class RobotiqConfig:
    """A Robotiq 2F-85 behind the URCap's socket: address, motion parameters (device units 0-255) and
    timeouts (s)."""

    host: str
    port: int = 63352  # the URCap's gripper server
    speed: int = 128  # 0-255 (2F-85: 20-150 mm/s)
    force: int = 100  # 0-255 (2F-85: 20-235 N)
    open_position: int = 0  # 0-255, 0 = fully open
    closed_position: int = 255  # 0-255, 255 = fully closed
    connect_timeout: float = 2.0  # s to open the TCP connection
    reply_timeout: float = 1.0  # s for one command's reply
    activation_timeout: float = 5.0  # s for reset + activation (the fingers sweep their stroke)
    motion_timeout: float = 5.0  # s for a full stroke to come to rest (the slowest 2F-85 speed: 4.3 s)
    poll: float = 0.01  # s between register reads while waiting (activation, the close before the reach)

    def __post_init__(self):
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"RobotiqConfig.host must be a host name or address, got {self.host!r}")
        if not (1 <= self.port <= 65535):
            raise ValueError(f"RobotiqConfig.port must be in [1, 65535], got {self.port}")
        for name in ("speed", "force", "open_position", "closed_position"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not (0 <= v <= 255):
                raise ValueError(f"RobotiqConfig.{name} must be an integer in [0, 255], got {v!r}")
        if self.open_position >= self.closed_position:
            raise ValueError(
                f"RobotiqConfig.open_position ({self.open_position}) must be below closed_position "
                f"({self.closed_position}): 0 is open, 255 closed"
            )
        for name, lo, hi in (
            ("connect_timeout", 0.01, 60.0),
            ("reply_timeout", 0.01, 10.0),
            ("activation_timeout", 0.1, 60.0),
            ("motion_timeout", 0.1, 60.0),
            ("poll", 1e-3, 1.0),
        ):
            v = getattr(self, name)
            if not (lo <= float(v) <= hi):
                raise ValueError(f"RobotiqConfig.{name} must be in [{lo}, {hi}] s, got {v}")


class RobotiqGripper:
    """``Gripper`` of a Robotiq 2F-85 through the URCap socket (see the module docstring for the protocol).

    ``with RobotiqGripper(RobotiqConfig(host)).connect() as g: g.activate(); g.close() ...``. After a failed
    exchange (timeout, closed connection, unexpected reply) the connection is closed, so a late reply cannot
    be taken for the answer to a later command; further calls raise ``GripperError`` until ``connect()``."""

    def __init__(
        self,
        config: RobotiqConfig,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.cfg, self.clock, self.sleep = config, clock, sleep
        self.where = f"the Robotiq gripper at {config.host}:{config.port}"
        self._sock: socket.socket | None = None
        self._broken = ""  # why the last connection was dropped
        self._requested: int | None = None  # last position request

    # -- connection ----------------------------------------------------------------------------------
    def connect(self) -> RobotiqGripper:
        c = self.cfg
        try:
            sock = socket.create_connection((c.host, c.port), timeout=c.connect_timeout)
        except OSError as e:
            raise GripperError(
                f"cannot connect to {self.where} ({e}): is the Robotiq URCap installed and the gripper "
                "enabled on the pendant?"
            ) from e
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._broken = sock, ""
        return self

    def disconnect(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> RobotiqGripper:
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # -- registers -----------------------------------------------------------------------------------
    def get_var(self, var: str) -> int:
        """``GET var`` -> its integer value."""
        reply = self._exchange(f"GET {var}", head=f"{var} ")
        return int(reply.split()[1])

    def set_vars(self, **values: int) -> None:
        """``SET VAR n [VAR n ...]`` in one line (keyword order), answered ``ack``."""
        self._exchange("SET " + " ".join(f"{k} {int(v)}" for k, v in values.items()), head="ack")

    def _exchange(self, line: str, head: str) -> str:
        if self._sock is None:
            why = f" (dropped after: {self._broken})" if self._broken else ""
            raise GripperError(f"{self.where} is not connected{why}")
        try:
            self._sock.sendall(line.encode("ascii") + b"\n")
            return self._reply(line, head)
        except GripperError as e:
            self._drop(str(e))
            raise
        except OSError as e:
            self._drop(str(e))
            raise GripperError(f"{self.where}: {line!r} failed ({e})") from e

    def _reply(self, line: str, head: str) -> str:
        """One reply: ``ack`` (``head == "ack"``) or ``head`` followed by an integer, ended by a newline or
        complete as it stands; anything else is an unexpected reply, nothing within ``reply_timeout`` a
        timeout."""
        t_end = self.clock() + self.cfg.reply_timeout
        buf = b""
        while True:
            text = buf.decode("ascii", "replace")
            if "\n" in text:
                first, rest = text.split("\n", 1)
                if _complete(first.strip(), head) and not rest.strip():
                    return first.strip()
                raise GripperError(f"{self.where} replied {text!r} to {line!r} (expected {_expected(head)})")
            if _complete(text.strip(), head):
                return text.strip()
            if buf and not _could_become(text.strip(), head):
                raise GripperError(f"{self.where} replied {text!r} to {line!r} (expected {_expected(head)})")
            remaining = t_end - self.clock()
            if remaining <= 0:
                got = f" (got {text!r} so far)" if buf else ""
                raise GripperError(
                    f"{self.where} did not answer {line!r} within {self.cfg.reply_timeout:g} s{got}"
                )
            self._sock.settimeout(remaining)
            try:
                chunk = self._sock.recv(1024)
            except TimeoutError:
                got = f" (got {text!r} so far)" if buf else ""
                raise GripperError(
                    f"{self.where} did not answer {line!r} within {self.cfg.reply_timeout:g} s{got}"
                ) from None
            if not chunk:
                raise GripperError(f"{self.where} closed the connection after {line!r}")
            buf += chunk

    def _drop(self, why: str) -> None:
        self.disconnect()
        self._broken = why

    # -- Gripper -------------------------------------------------------------------------------------
    def activate(self) -> None:
        """Activate unless already active (``STA`` 3): reset (``ACT`` 0, ``ATR`` 0) until ``ACT`` and ``STA``
        read 0, then ``ACT`` 1 until ``ACT`` 1 and ``STA`` 3; ``GripperError`` after ``activation_timeout``
        (naming ``STA`` and the fault code ``FLT``)."""
        if self.get_var("STA") == ACTIVE:
            return
        t_end = self.clock() + self.cfg.activation_timeout

        def reset_done() -> bool:
            if self.get_var("ACT") == 0 and self.get_var("STA") == 0:
                return True
            self.set_vars(ACT=0)
            self.set_vars(ATR=0)
            return False

        self.set_vars(ACT=0)
        self.set_vars(ATR=0)
        self._wait(reset_done, t_end, "reset")
        self.set_vars(ACT=1)
        self._wait(lambda: self.get_var("ACT") == 1 and self.get_var("STA") == ACTIVE, t_end, "activation")

    def _wait(self, done: Callable[[], bool], t_end: float, what: str) -> None:
        while not done():
            if self.clock() >= t_end:
                raise GripperError(
                    f"{self.where} did not finish its {what} within {self.cfg.activation_timeout:g} s "
                    f"(STA {self.get_var('STA')}, fault FLT {self.get_var('FLT')})"
                )
            self.sleep(self.cfg.poll)

    def open(self) -> bool:
        return self._go(self.cfg.open_position)

    def close(self) -> bool:
        return self._go(self.cfg.closed_position)

    def _go(self, position: int) -> bool:
        """Request ``position`` (``POS``, ``SPE``, ``FOR``, ``GTO`` 1 in one line); False when the gripper is
        not active (after a reset, a fault or a power loss it acknowledges motions but does not move)."""
        if self.get_var("STA") != ACTIVE:
            return False
        c = self.cfg
        self.set_vars(POS=position, SPE=c.speed, FOR=c.force, GTO=1)
        self._requested = position
        return True

    def is_moving(self) -> bool:
        """True until the gripper echoes the last request (``PRE``) and its ``OBJ`` is no longer moving."""
        if self._requested is None:
            return False
        if self.get_var("PRE") != self._requested:
            return True
        return self.get_var("OBJ") == ObjectStatus.MOVING

    def object_status(self) -> ObjectStatus:
        value = self.get_var("OBJ")
        try:
            return ObjectStatus(value)
        except ValueError:
            raise GripperError(f"{self.where} reported OBJ {value} (expected 0-3)") from None

    def object_detected(self) -> bool:
        return self.object_status() in (ObjectStatus.STOPPED_OPENING, ObjectStatus.STOPPED_CLOSING)

    def position(self) -> int:
        """Measured finger position, 0 (open) .. 255 (closed)."""
        return self.get_var("POS")

    def fault(self) -> int:
        """Fault code ``FLT`` (0: none; see the Robotiq manual)."""
        return self.get_var("FLT")


class GripperKind(str, Enum):
    """The grippers ``lyrn run --robot`` drives (``--gripper``)."""

    ROBOTIQ = "robotiq"  # a Robotiq 2F-85 through its URCap socket
    NONE = "none"  # no gripper: a reach-only run, ending at convergence

    def __str__(self) -> str:
        return self.value


def open_robotiq(config: RobotiqConfig) -> RobotiqGripper:
    """A connected, active Robotiq with its fingers closed and at rest (the probe that enters the mug's
    cavity); blocking, so call it before the control loop arms the watchdog. ``GripperError`` otherwise
    (the connection is closed first)."""
    g = RobotiqGripper(config).connect()
    try:
        g.activate()
        if not g.close():
            raise GripperError(f"{g.where} refused to close after its activation (STA {g.get_var('STA')})")
        wait_at_rest(g, config.motion_timeout, config.poll, g.clock, g.sleep, name=g.where)
    except BaseException:
        g.disconnect()
        raise
    return g


def _expected(head: str) -> str:
    return "'ack'" if head == "ack" else f"'{head}<integer>'"


def _complete(text: str, head: str) -> bool:
    if head == "ack":
        return text == "ack"
    return text.startswith(head) and text[len(head) :].isdigit()


def _could_become(text: str, head: str) -> bool:
    """Whether ``text`` may be the start of a valid reply still arriving."""
    if head.startswith(text):
        return True
    return head != "ack" and text.startswith(head) and text[len(head) :].isdigit()
