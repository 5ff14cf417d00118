"""The ``lyrn`` command turns user errors into one ``Error:`` line (exit status 1, no traceback) in one
place (``lyrn_runtime.cli.LazyGroup.invoke``); bugs keep their traceback."""

from __future__ import annotations

import json
import subprocess
import sys
import types

import numpy as np
import pytest
from click.testing import CliRunner

from lyrn_runtime import cli
from lyrn_runtime.errors import LyrnError
from lyrn_runtime.robot import RobotConnectionError, connect


def lyrn(*args: str):
    """``lyrn ARGS`` in this process; asserts it ended as a one-line user error and returns the result."""
    r = CliRunner().invoke(cli.main, [str(a) for a in args])
    assert r.exit_code == 1, (r.output, r.exception)
    assert isinstance(r.exception, SystemExit), r.exception  # handled, not an escaped exception
    assert "Traceback" not in r.output
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1, r.stderr
    return r, errors[0]


def test_corrupt_model(tmp_path):
    bad = tmp_path / "garbage.onnx"
    bad.write_bytes(b"\x08\x01garbage" * 40)
    _, line = lyrn("bench", "--model", bad)
    assert line.startswith("Error: cannot load ") and "garbage.onnx" in line
    _, line = lyrn("run", "--sim", "--model", bad)
    assert "garbage.onnx" in line


def test_corrupt_calibration(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": [[1, 0')
    _, line = lyrn("run", "--sim", "--oracle", "--calibration", bad)
    assert "bad.json" in line and "not valid JSON" in line


def test_corrupt_dataset(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    shard = {"name": "shard-00000.npz", "n": 4}
    (data / "manifest.json").write_text(
        json.dumps({"complete": True, "input_size": 64, "grid": 8, "shards": [shard]})
    )
    (data / "shard-00000.npz").write_bytes(b"PK\x03\x04 truncated")
    args = ("train", "--data", data, "--out", tmp_path / "out", "--preset", "tiny", "--epochs", "1")
    _, line = lyrn(*args)
    assert "shard-00000.npz is not a readable .npz archive" in line
    (data / "shard-00000.npz").unlink()
    _, line = lyrn(*args)
    assert "missing: ['shard-00000.npz']" in line


def test_corrupt_checkpoint(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04" + bytes(100))
    _, line = lyrn("export", bad, "-o", tmp_path / "m.onnx")
    assert line.startswith("Error: checkpoint ") and "bad.pt cannot be loaded" in line
    assert not (tmp_path / "m.onnx").exists()
    _, line = lyrn("train", "--out", tmp_path / "o", "--resume")
    assert "last.pt does not exist" in line


@pytest.mark.parametrize(
    ("module", "args", "hint"),
    [
        ("pybullet", ["sim", "snapshot", "--output", "x.png"], "pip install 'lyrn[sim]'"),
        ("torch", ["train", "--help"], "pip install 'lyrn[train]'"),
    ],
)
def test_missing_extra_gives_the_install_hint(module, args, hint, tmp_path):
    code = (
        f"import sys; sys.modules[{module!r}] = None\n"
        f"from lyrn_runtime.cli import main\n"
        f"main({args!r}, prog_name='lyrn')\n"
    )
    cmd = [sys.executable, "-c", code]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert f"Error: {module} is not installed (needed by this command): {hint}" in r.stderr


def test_install_hints():
    hint = cli.install_hint
    assert hint(ModuleNotFoundError("x", name="onnx")).endswith("pip install 'lyrn[train]'")
    assert hint(ModuleNotFoundError("x", name="torch.nn")).startswith("torch is not installed")
    assert hint(ModuleNotFoundError("x", name="rtde_receive")).startswith("ur_rtde is not installed")
    assert hint(ModuleNotFoundError("x", name="onnxruntime")) is None  # a core dependency: a broken install
    assert hint(ImportError("cannot import name 'f' from 'lyrn_runtime.policy'")) is None


# ----------------------------------------------------------------------------- the real-robot path
@pytest.fixture
def refusing_arm(monkeypatch):
    """ur_rtde stand-ins whose control interface raises as ur_rtde does when no controller answers."""

    class Control:
        def __init__(self, host, frequency):
            raise RuntimeError(f"One of the RTDE input registers are already in use! {host}")

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=Control))
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=object))
    monkeypatch.setitem(sys.modules, "dashboard_client", types.SimpleNamespace(DashboardClient=_Dashboard))


class _Dashboard:
    """``dashboard_client.DashboardClient`` stand-in that connects."""

    def __init__(self, host, port=29999):
        pass

    def connect(self, timeout_ms=2000):
        pass

    def disconnect(self):
        pass


def test_connect_failure_names_the_host(refusing_arm):
    with pytest.raises(RobotConnectionError, match=r"cannot connect to the UR5 at 10\.0\.0\.2 \(RTDE, 125"):
        connect("ur-rtde://10.0.0.2?frequency=125")


def test_refused_watchdog_closes_the_connection(monkeypatch):
    calls = []

    class Control:
        def __init__(self, host, frequency):
            pass

        def setWatchdog(self, hz):
            return False

        def stopScript(self):
            calls.append("stopScript")

        def disconnect(self):
            calls.append("disconnect")

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=Control))
    receive = types.SimpleNamespace(RTDEReceiveInterface=lambda host, frequency: object())
    monkeypatch.setitem(sys.modules, "rtde_receive", receive)
    monkeypatch.setitem(sys.modules, "dashboard_client", types.SimpleNamespace(DashboardClient=_Dashboard))
    with pytest.raises(RobotConnectionError, match=r"10\.0\.0\.3 .* refused the RTDE watchdog of 10 Hz"):
        connect("ur-rtde://10.0.0.3")
    assert calls == ["stopScript", "disconnect"]


class _Camera:
    def __init__(self, *a, **k):
        pass

    def read(self):
        return np.zeros((480, 640, 3), np.uint8), 0.0

    def release(self):
        pass

    close = release


def _calibrate_robot(tmp_path, camera="0"):
    q_list = tmp_path / "q.json"
    q_list.write_text(json.dumps([[0.0, -1.5, 1.5, -1.5, -1.5, 0.0]] * 3))
    return ("calibrate", "--robot", "ur-rtde://10.0.0.2", "--camera", camera, "--q-list", q_list,
            "--save-dir", tmp_path / "cap")


def test_calibrate_robot_connect_failure(refusing_arm, monkeypatch, tmp_path):
    monkeypatch.setattr("lyrn_runtime.camera.OpenCVCamera", _Camera)
    _, line = lyrn(*_calibrate_robot(tmp_path))
    assert line.startswith("Error: cannot connect to the UR5 at 10.0.0.2 (RTDE, 500 Hz): ")


def test_calibrate_robot_without_ur_rtde(monkeypatch, tmp_path):
    monkeypatch.setattr("lyrn_runtime.camera.OpenCVCamera", _Camera)
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    _, line = lyrn(*_calibrate_robot(tmp_path))
    assert line == "Error: ur_rtde is not installed (needed by this command): pip install 'lyrn[rtde]'"


def test_missing_camera(tmp_path):
    _, line = lyrn(*_calibrate_robot(tmp_path, camera=str(tmp_path / "no-such-video.mp4")))
    assert "no-such-video.mp4" in line


# ----------------------------------------------------------------------------- what is and is not converted
@pytest.mark.parametrize(
    ("error", "line"),
    [
        (LyrnError("model x.onnx lacks lyrn.grid"), "Error: model x.onnx lacks lyrn.grid"),
        (FileNotFoundError(2, "No such file or directory", "x.json"),
         "Error: No such file or directory: x.json"),
        (PermissionError(13, "Permission denied", "/root/x"), "Error: Permission denied: /root/x"),
        (IsADirectoryError(21, "Is a directory", "out"), "Error: Is a directory: out"),
    ],
)
def test_user_errors_become_one_line(monkeypatch, error, line):
    def fail(**_kw):
        raise error

    monkeypatch.setattr(cli._resolve("lyrn_runtime.bench:bench_cmd"), "callback", fail)
    _, got = lyrn("bench")
    assert got == line


@pytest.mark.parametrize("error", [ZeroDivisionError("bug"), KeyError("k"), ImportError("no module x")])
def test_bugs_keep_their_traceback(monkeypatch, error):
    def fail(**_kw):
        raise error

    monkeypatch.setattr(cli._resolve("lyrn_runtime.bench:bench_cmd"), "callback", fail)
    r = CliRunner().invoke(cli.main, ["bench"])
    assert r.exception is error and "Error:" not in r.output


def test_calibrate_robot_refuses_a_move_through_the_table_before_moving(monkeypatch, tmp_path):
    """A --q-list whose second view lies below the table: refused before any moveJ, the arm disconnected."""
    from lyrn_runtime.kinematics import Q_HOME

    calls = []

    class _Arm:
        def moveJ(self, *a, **k):
            calls.append("moveJ")
            return True

        def getActualQ(self):
            return list(Q_HOME)

        def disconnect(self):
            calls.append("disconnect")

    arm = _Arm()
    monkeypatch.setattr("lyrn_runtime.camera.OpenCVCamera", _Camera)
    monkeypatch.setattr("lyrn_runtime.robot.connect", lambda url: (arm, arm))
    q_list = tmp_path / "q.json"
    low = (np.asarray(Q_HOME) + [0.0, 1.2, 0.0, 0.0, 0.0, 0.0]).tolist()
    q_list.write_text(json.dumps([(np.asarray(Q_HOME) + 0.05).tolist(), low, list(Q_HOME)]))
    _, line = lyrn("calibrate", "--robot", "ur-rtde://10.0.0.2", "--camera", "0", "--q-list", q_list,
                   "--save-dir", tmp_path / "cap")
    assert "move to view 1 (from view 0)" in line and "nothing moved" in line
    assert "moveJ" not in calls and "disconnect" in calls
