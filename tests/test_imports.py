"""``import lyrn_runtime`` and every module under it outside sim/ must not import torch or pybullet."""

import pkgutil
import subprocess
import sys

import lyrn_runtime


def _modules():
    return [
        m.name
        for m in pkgutil.walk_packages(lyrn_runtime.__path__, "lyrn_runtime.")
        if not m.name.startswith("lyrn_runtime.sim")
    ]


def test_runtime_imports_no_torch_or_pybullet():
    mods = _modules()
    assert "lyrn_runtime.policy" in mods and "lyrn_runtime.loop" in mods
    code = (
        "import sys, importlib\n"
        f"for m in {['lyrn_runtime', *mods]!r}: importlib.import_module(m)\n"
        "bad = [m for m in ('torch', 'pybullet', 'lyrn_train') if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_import_lyrn_runtime_is_cheap():
    code = ("import sys, lyrn_runtime\n"
            "print(sorted(m for m in ('numpy', 'onnxruntime', 'cv2', 'torch') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
