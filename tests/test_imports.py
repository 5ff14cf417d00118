"""Imports point one way: ``lyrn_train`` -> ``calibration`` -> ``lyrn_runtime``.

``lyrn_runtime`` imports neither ``lyrn_train`` nor ``calibration`` (not even inside a function) and,
outside ``lyrn_runtime/sim``, neither torch nor pybullet; ``calibration`` does not import ``lyrn_train``.
Checked statically (every import statement of every file, parsed with ``ast``) and at run time
(``sys.modules`` of a fresh interpreter).
"""

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import lyrn_runtime

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lyrn_runtime", "calibration", "lyrn_train")
#: package -> the top-level packages it must not import
FORBIDDEN = {"lyrn_runtime": {"lyrn_train", "calibration"}, "calibration": {"lyrn_train"}}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join([*base, name] if name else base)


def imported_modules(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``path``: module level and function-local ``import x`` and
    ``from x import y`` (as ``x``), relative imports resolved against ``path``'s package, and
    ``importlib.import_module`` / ``__import__`` of a literal name."""
    module, is_package = _module_name(path, root), path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = _resolve_relative(module, is_package, node.level, node.module)
            out.append((node.lineno, base))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                out.append((node.lineno, node.args[0].value))
    return out


def wrong_way_imports(root: Path = ROOT) -> list[str]:
    """``file:line: <package> imports <module>`` for every import against ``FORBIDDEN``."""
    bad = []
    for pkg, forbidden in FORBIDDEN.items():
        for path in sorted((root / pkg).rglob("*.py")):
            for line, mod in imported_modules(path, root):
                if mod.split(".")[0] in forbidden:
                    bad.append(f"{path.relative_to(root)}:{line}: {pkg} imports {mod}")
    return bad


def test_imports_point_one_way():
    bad = wrong_way_imports()
    assert not bad, "imports against lyrn_train -> calibration -> lyrn_runtime:\n" + "\n".join(bad)


def test_the_import_walker_sees_local_relative_and_dynamic_imports(tmp_path):
    pkg = tmp_path / "lyrn_runtime" / "sub"
    pkg.mkdir(parents=True)
    (pkg / "m.py").write_text(
        "import os\n"
        "def f():\n"
        "    from calibration.io import load\n"
        "    import lyrn_train.export as e\n"
        "from .. import calibration_file\n"
        "from . import sibling\n"
        "import importlib\n"
        "importlib.import_module('lyrn_train.dagger')\n"
    )
    mods = imported_modules(pkg / "m.py", tmp_path)
    assert (3, "calibration.io") in mods and (4, "lyrn_train.export") in mods
    assert (5, "lyrn_runtime") in mods and (6, "lyrn_runtime.sub") in mods
    assert (8, "lyrn_train.dagger") in mods
    assert wrong_way_imports(tmp_path) == [
        "lyrn_runtime/sub/m.py:3: lyrn_runtime imports calibration.io",
        "lyrn_runtime/sub/m.py:4: lyrn_runtime imports lyrn_train.export",
        "lyrn_runtime/sub/m.py:8: lyrn_runtime imports lyrn_train.dagger",
    ]


def test_every_package_file_is_walked():
    for pkg in PACKAGES:
        files = list((ROOT / pkg).rglob("*.py"))
        assert files and all(imported_modules(f) is not None for f in files)


def _modules(sim: bool = False):
    return [
        m.name
        for m in pkgutil.walk_packages(lyrn_runtime.__path__, "lyrn_runtime.")
        if m.name.startswith("lyrn_runtime.sim") == sim
    ]


def _imported_after(mods: list[str], watch: tuple[str, ...]) -> subprocess.CompletedProcess:
    code = (
        "import sys, importlib\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"bad = [m for m in {watch!r} if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_runtime_imports_no_torch_pybullet_train_or_calibration():
    mods = _modules()
    assert {"lyrn_runtime.policy", "lyrn_runtime.loop", "lyrn_runtime.calibration_file"} <= set(mods)
    watch = ("torch", "pybullet", "lyrn_train", "calibration")
    for group in (["lyrn_runtime"], ["lyrn_runtime.policy"], ["lyrn_runtime", *mods]):
        r = _imported_after(group, watch)
        assert r.returncode == 0, f"{group[-1]}: " + r.stdout + r.stderr


def test_simulator_imports_no_train_or_calibration():
    pytest.importorskip("pybullet")
    r = _imported_after(_modules(sim=True), ("torch", "lyrn_train", "calibration"))
    assert r.returncode == 0, r.stdout + r.stderr


def test_import_lyrn_runtime_is_cheap():
    code = ("import sys, lyrn_runtime\n"
            "print(sorted(m for m in ('numpy', 'onnxruntime', 'cv2', 'torch') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
