"""Connection to a real UR5 through ur_rtde (optional extra ``lyrn[rtde]``).

``connect("ur-rtde://192.168.1.10")`` returns ``(control, receive)``: an
``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface`` pair with the control
script's watchdog armed, the same interface the simulator's ``SimRTDEControl`` / ``SimRTDEReceive``
offer. Query options: ``frequency`` (Hz, 500 or 125) and ``watchdog`` (minimum kick frequency, Hz),
e.g. ``ur-rtde://10.0.0.2?frequency=125&watchdog=20``; keyword arguments override them.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from urllib.parse import parse_qs, urlparse

from lyrn_runtime.errors import LyrnError

SCHEME = "ur-rtde"
_HOSTNAME = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


class RobotURLError(LyrnError, ValueError):
    """A robot URL that cannot be used (the message says why and shows the expected form)."""


class RobotConnectionError(LyrnError, ConnectionError):
    """The arm at a valid URL does not answer or refuses the RTDE session (the message names the host)."""


@dataclass(frozen=True)
class RobotURL:
    host: str
    frequency: float = 500.0  # Hz, RTDE control frequency
    watchdog: float = 10.0  # Hz, the control script stops the arm when kicked less often

    def __post_init__(self):
        if self.frequency not in (125.0, 500.0):
            raise RobotURLError(f"frequency must be 125 (CB3) or 500 (e-Series) Hz, got {self.frequency}")
        if not (0.0 < self.watchdog <= self.frequency):
            raise RobotURLError(f"watchdog must be in (0, {self.frequency}] Hz, got {self.watchdog}")


def parse_url(url: str) -> RobotURL:
    """Validate ``ur-rtde://HOST[?frequency=500&watchdog=10]``."""
    form = f"expected {SCHEME}://HOST[?frequency=500&watchdog=10], got {url!r}"
    u = urlparse(url)
    if u.scheme != SCHEME:
        raise RobotURLError(f"unsupported robot URL scheme {u.scheme!r}: {form}")
    host = u.hostname or ""
    if not host or u.path not in ("", "/") or u.port is not None or u.username:
        raise RobotURLError(f"robot URL needs a bare host (no port, path or user): {form}")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOSTNAME.match(host):
            raise RobotURLError(f"invalid host name {host!r}: {form}") from None
    opts = {k: v[-1] for k, v in parse_qs(u.query, keep_blank_values=True).items()}
    unknown = set(opts) - {"frequency", "watchdog"}
    if unknown:
        raise RobotURLError(f"unknown robot URL option(s) {sorted(unknown)}: {form}")
    try:
        values = {k: float(v) for k, v in opts.items()}
    except ValueError as e:
        raise RobotURLError(f"robot URL option is not a number ({e}): {form}") from None
    return RobotURL(host, **values)


def connect(url: str, frequency: float | None = None, watchdog: float | None = None):
    """``(RTDEControlInterface, RTDEReceiveInterface)`` of the real arm at ``url``, watchdog set.

    A bad URL is a ``RobotURLError``; an arm that does not answer, refuses the session or the watchdog is
    a ``RobotConnectionError`` naming the host (a half-opened control session is closed first); a missing
    ur_rtde is an ``ImportError`` with the install hint."""
    r = parse_url(url)
    if frequency is not None or watchdog is not None:
        r = RobotURL(
            r.host,
            frequency if frequency is not None else r.frequency,
            watchdog if watchdog is not None else r.watchdog,
        )
    try:
        import rtde_control
        import rtde_receive
    except ImportError as e:
        raise ImportError(
            f"connecting to a real UR5 needs ur_rtde: pip install 'lyrn[rtde]' ({e})", name=e.name
        ) from e
    where = f"the UR5 at {r.host} (RTDE, {r.frequency:g} Hz)"
    try:  # ur_rtde raises RuntimeError when the controller does not answer or refuses the session
        control = rtde_control.RTDEControlInterface(r.host, r.frequency)
    except RuntimeError as e:
        raise RobotConnectionError(f"cannot connect to {where}: {e}") from e
    try:
        receive = rtde_receive.RTDEReceiveInterface(r.host, r.frequency)
        if not control.setWatchdog(r.watchdog):
            raise RobotConnectionError(f"{where} refused the RTDE watchdog of {r.watchdog:g} Hz")
    except RuntimeError as e:
        _disconnect(control)
        raise RobotConnectionError(f"cannot open the RTDE receive interface of {where}: {e}") from e
    except RobotConnectionError:
        _disconnect(control)
        raise
    return control, receive


def _disconnect(control) -> None:
    """Stop the control script of a half-opened connection (best effort: the link may already be gone)."""
    try:
        control.stopScript()
        control.disconnect()
    except Exception:  # noqa: BLE001 - the error being reported is the connect failure
        pass
