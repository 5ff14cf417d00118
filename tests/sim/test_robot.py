import sys

import pytest

from lyrn_runtime.robot import RobotURLError, connect, parse_url


def test_parse_url():
    r = parse_url("ur-rtde://192.168.1.10?frequency=125&watchdog=20")
    assert (r.host, r.frequency, r.watchdog) == ("192.168.1.10", 125.0, 20.0)
    assert parse_url("ur-rtde://ur5.lab").host == "ur5.lab"
    for bad in (
        "http://1.2.3.4",
        "ur-rtde://",
        "ur-rtde://1.2.3.4:30004",
        "ur-rtde://h?speed=1",
        "ur-rtde://bad_host!",
    ):
        with pytest.raises(RobotURLError, match="ur-rtde://HOST"):
            parse_url(bad)
    with pytest.raises(RobotURLError, match="frequency"):
        parse_url("ur-rtde://h?frequency=200")


def test_connect_without_ur_rtde_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(ImportError, match=r"lyrn\[rtde\]"):
        connect("ur-rtde://192.168.1.10")
