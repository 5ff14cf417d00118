"""Connection to a real UR5 through ur_rtde (optional extra ``lyrn[rtde]``).

``connect("ur-rtde://192.168.1.10")`` returns a ``RobotConnection``: ``control`` (an
``rtde_control.RTDEControlInterface`` with the control script's watchdog armed), ``receive``
(``rtde_receive.RTDEReceiveInterface``: joint state, ``isProtectiveStopped()``, ``getSafetyMode()``, ...)
and ``dashboard`` (a connected ``dashboard_client.DashboardClient``: ``unlockProtectiveStop()``,
``closeSafetyPopup()``, ``powerOn()``, ``brakeRelease()``), the interfaces the simulator's twins
(``lyrn_runtime.sim.rtde``) offer. Query options: ``frequency`` (Hz, 500 or 125) and ``watchdog`` (minimum
kick frequency, Hz), e.g. ``ur-rtde://10.0.0.2?frequency=125&watchdog=20``; keyword arguments override them.
The gripper is separate (``lyrn_runtime.gripper``): its socket is the URCap's, not ur_rtde's.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlparse

from lyrn_runtime.errors import LyrnError

SCHEME = "ur-rtde"
_HOSTNAME = re.compile(
    r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


class RobotURLError(LyrnError, ValueError):
    """A robot URL that cannot be used (the message says why and shows the expected form)."""


class RobotConnectionError(LyrnError, ConnectionError):
    """The arm at a valid URL does not answer or refuses the RTDE connection (the message names the host)."""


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


@dataclass
class RobotConnection:
    """The ur_rtde interfaces of one arm (see the module docstring); ``close()`` (or leaving a ``with``
    block) stops the control script and closes all three."""

    control: Any  # rtde_control.RTDEControlInterface
    receive: Any  # rtde_receive.RTDEReceiveInterface
    dashboard: Any  # dashboard_client.DashboardClient, connected

    def close(self) -> None:
        """Best effort, never raises: the link may already be gone."""
        for interface in (self.control, self.receive, self.dashboard):
            _disconnect(interface)

    def __enter__(self) -> RobotConnection:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _import_ur_rtde():
    try:
        import dashboard_client
        import rtde_control
        import rtde_receive
    except ImportError as e:
        raise ImportError(
            f"connecting to a real UR5 needs ur_rtde: pip install 'lyrn[rtde]' ({e})", name=e.name
        ) from e
    return rtde_control, rtde_receive, dashboard_client


def connect(url: str, frequency: float | None = None, watchdog: float | None = None) -> RobotConnection:
    """The ``RobotConnection`` of the real arm at ``url``: watchdog set, dashboard connected.

    A bad URL is a ``RobotURLError``; an arm that does not answer, refuses the RTDE connection or the
    watchdog, or whose dashboard server does not answer is a ``RobotConnectionError`` naming the host (what
    was opened is closed first); a missing ur_rtde is an ``ImportError`` with the install hint."""
    r = parse_url(url)
    if frequency is not None or watchdog is not None:
        r = RobotURL(
            r.host,
            frequency if frequency is not None else r.frequency,
            watchdog if watchdog is not None else r.watchdog,
        )
    rtde_control, rtde_receive, dashboard_client = _import_ur_rtde()
    where = f"the UR5 at {r.host} (RTDE, {r.frequency:g} Hz)"
    try:  # ur_rtde raises RuntimeError when the controller does not answer or refuses the connection
        control = rtde_control.RTDEControlInterface(r.host, r.frequency)
    except RuntimeError as e:
        raise RobotConnectionError(f"cannot connect to {where}: {e}") from e
    try:
        receive = rtde_receive.RTDEReceiveInterface(r.host, r.frequency)
    except RuntimeError as e:
        _disconnect(control)
        raise RobotConnectionError(f"cannot open the RTDE receive interface of {where}: {e}") from e
    dashboard = dashboard_client.DashboardClient(r.host)
    try:
        dashboard.connect()
    except (RuntimeError, OSError) as e:  # ur_rtde: a timeout or a refused connection on port 29999
        _disconnect(control)
        _disconnect(receive)
        raise RobotConnectionError(
            f"cannot connect to the dashboard server (port 29999) of {where}: {e}"
        ) from e
    conn = RobotConnection(control, receive, dashboard)
    # armed last: from here the script stops the arm unless kicked every 1/watchdog s
    if not control.setWatchdog(r.watchdog):
        conn.close()
        raise RobotConnectionError(f"{where} refused the RTDE watchdog of {r.watchdog:g} Hz")
    return conn


def _disconnect(interface) -> None:
    """Stop the control script of a control interface, then disconnect (best effort: the link may already be
    gone, and the error being reported is another one)."""
    try:
        if hasattr(interface, "stopScript"):
            interface.stopScript()
        interface.disconnect()
    except Exception:  # noqa: BLE001
        pass
