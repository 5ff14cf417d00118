"""What ``pip install lyrn`` carries: the package list, the core dependencies (no scipy: only the
simulator and the calibration solver need it, through extras), an embedding runtime that works without
scipy, and the shipped models inside the wheel."""

from __future__ import annotations

import hashlib
import importlib.metadata
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("lyrn_runtime", "lyrn_train", "calibration")


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _requirement_names(reqs: list[str]) -> set[str]:
    return {r.split(";")[0].split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip() for r in reqs}


def test_every_package_of_the_tree_is_listed():
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for src in SOURCES
        for p in (ROOT / src).rglob("__init__.py")
    }
    setuptools = _pyproject()["tool"]["setuptools"]
    assert set(setuptools["packages"]) == found | {"lyrn_models"}
    assert setuptools["package-dir"] == {"lyrn_models": "exports"}
    assert (ROOT / "exports" / "__init__.py").is_file()


def test_scipy_only_in_the_extras_that_need_it():
    project = _pyproject()["project"]
    core = _requirement_names(project["dependencies"])
    assert not core & {"scipy", "torch", "pybullet", "onnx", "scikit-learn"}, core
    extras = {k: _requirement_names(v) for k, v in project["optional-dependencies"].items()}
    assert {k for k, v in extras.items() if "scipy" in v} == {"sim", "calibrate", "train", "dev"}
    assert "pybullet" not in extras["calibrate"]


# scipy is made unimportable in a fresh interpreter, as on an install without extras
_NO_SCIPY = """
import importlib.abc, sys
class NoScipy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "scipy":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, NoScipy())
"""


def _without_scipy(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", _NO_SCIPY + code], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_the_embedding_runtime_needs_no_scipy(tmp_path):
    code = """
import importlib, pkgutil, sys
import lyrn_runtime
mods = [m.name for m in pkgutil.walk_packages(lyrn_runtime.__path__, "lyrn_runtime.")
        if not m.name.startswith("lyrn_runtime.sim")]
for m in mods:
    importlib.import_module(m)
from lyrn_runtime import models
from lyrn_runtime.policy import Policy
import numpy as np
cmd = Policy.load(models.path(), threads=1).step(np.zeros((768, 1280, 3), np.uint8), np.zeros(6))
print(len(mods), cmd.status, sorted(m for m in sys.modules if m.split(".")[0] == "scipy"))
"""
    r = _without_scipy(code, tmp_path)
    assert r.returncode == 0, r.stderr
    n, _, loaded = r.stdout.split(maxsplit=2)
    assert int(n) > 10 and loaded.strip() == "[]"


def _lyrn(args: list[str], cwd: Path, block: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    code = "".join(f"sys.modules[{m!r}] = None\n" for m in block)
    code += f"from lyrn_runtime.cli import main\nmain({args!r}, prog_name='lyrn')\n"
    return _without_scipy(code, cwd)


def test_help_models_and_the_robot_path_run_without_scipy(tmp_path):
    for args in (["--help"], ["run", "--help"], ["models"]):
        r = _lyrn(args, tmp_path)
        assert r.returncode == 0 and "Traceback" not in r.stderr, (args, r.stderr)
    from lyrn_runtime import models
    from lyrn_runtime.calibration_file import DEFAULT_PATH

    # without ur_rtde and a camera it ends at the hardware, with one line that is not about scipy
    args = ["run", "--robot", "ur-rtde://127.0.0.1", "--camera", "no-such-camera.mp4",
            "--calibration", str(DEFAULT_PATH), "--model", str(models.path())]
    r = _lyrn(args, tmp_path, block=("rtde_control", "rtde_receive", "dashboard_client"))
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]
    assert r.returncode == 1 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "ur_rtde" in errors[0] or "camera" in errors[0], errors
    assert "scipy" not in r.stderr


@pytest.mark.parametrize(
    ("args", "hint"),
    [
        (["calibrate", "--from-dir", ".", "-o", "calib.json"], "pip install 'lyrn[calibrate]'"),
        (["sim", "snapshot", "--output", "x.png"], "pip install 'lyrn[sim]'"),
    ],
)
def test_a_command_that_needs_scipy_says_which_extra(args, hint, tmp_path):
    r = _lyrn(args, tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]  # pybullet prints a banner
    assert r.returncode == 1 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0] == f"Error: scipy is not installed (needed by this command): {hint}" or (
        hint.endswith("[sim]'") and lines[0].startswith("Error: pybullet is not installed")
    )


def _can_build_offline() -> str | None:
    """Why a wheel cannot be built here without the network, else None."""
    try:
        version = importlib.metadata.version("setuptools")
    except importlib.metadata.PackageNotFoundError:
        return "setuptools is not installed"
    if int(version.split(".")[0]) < 77:
        return f"setuptools {version} < 77 (the build backend pyproject.toml asks for)"
    return None


def test_the_wheel_carries_the_shipped_models(tmp_path):
    why = _can_build_offline()
    if why:
        pytest.skip(why)
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.so", "*.pyc", "results")
    for name in (*SOURCES, "exports"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "--no-index", "-q",
           "-w", str(tmp_path / "dist"), str(src)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = (tmp_path / "dist").glob("lyrn-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        shipped = sorted(p.name for p in (ROOT / "exports").iterdir() if p.suffix in (".onnx", ".md"))
        assert {f"lyrn_models/{n}" for n in shipped} | {"lyrn_models/__init__.py"} <= names
        assert not [n for n in names if n.startswith("lyrn_models/results")]
        for n in shipped:
            digest = hashlib.sha256(z.read(f"lyrn_models/{n}")).hexdigest()
            assert digest == hashlib.sha256((ROOT / "exports" / n).read_bytes()).hexdigest(), n
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    core = [ln for ln in meta.splitlines() if ln.startswith("Requires-Dist:") and "extra ==" not in ln]
    assert core and not [ln for ln in core if "scipy" in ln], core
