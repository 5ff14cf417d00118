"""A recipe (``recipes/*.toml``) read and checked: ``parse_recipe`` gives a ``Recipe`` of ``Stage``s, each
a ``lyrn`` command of ``PRODUCTS`` with options that command has; a ``RecipeError`` names the file, the
stage and the key.

A recipe is the command list of a model card as data. Each ``[[stage]]`` names a ``lyrn`` command
(``run = "datagen"``, ``run = "evaluate closed-loop"``) and its options, spelt as on the command line
(``samples-per-scene = 5``; ``samples_per_scene`` is the same key); defaults stay with the commands.
Values: a scalar, a list (a repeated option, or an option of several values such as ``mugs = [1, 4]``),
a table for ``FIELD=VALUE`` options (``control = {stall_frames = 0}``), and ``"@STAGE"`` for what an
earlier stage made (``"@STAGE/FILE"`` for a file in its folder). ``use = "NAME"`` starts a stage from
``[templates.NAME]``. ``[defaults]`` holds execution settings (``workers``, ``threads``, ``device``)
given to every command that has the option and does not set it; ``[recipe]`` names the recipe and marks
one that needs a GPU (``requires_gpu = true``).
"""

from __future__ import annotations

import hashlib
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import click

from lyrn_runtime.errors import LyrnError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: options that say where or how fast a command runs, not what it makes: outside every digest
EXECUTION_OPTIONS = ("workers", "threads", "device", "executor", "address")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_LEVEL = ("recipe", "defaults", "templates", "stage")


@dataclass(frozen=True)
class Product:
    """Where a command's output goes: the option the pipeline sets (``None``: the stage folder itself,
    else a file in it), what ``@STAGE`` names, and options the pipeline also sets (name -> file)."""

    option: str
    file: str | None
    primary: str | None  # file in the stage folder that ``@STAGE`` names; None: the folder
    extra: tuple = ()


PRODUCTS = {
    "datagen": Product("out", None, None),
    "dagger": Product("out", None, None),
    "train": Product("out", None, "best.pt"),
    "export": Product("out", "model.onnx", "model.onnx", (("json_path", "export.json"),)),
    "quantize": Product("out", "model-int8.onnx", "model-int8.onnx", (("json_path", "quantize.json"),)),
    "evaluate offline": Product("json_path", "result.json", "result.json"),
    "evaluate closed-loop": Product("json_path", "result.json", "result.json"),
    "evaluate faults": Product("json_path", "result.json", "result.json"),
    "evaluate frames": Product("json_path", "result.json", "result.json"),
    "bench": Product("json_path", "result.json", "result.json"),
    "pose train": Product("out", None, "best.pt"),
    "pose export": Product("out", "model.onnx", "model.onnx"),
    "evaluate pose": Product("json_path", "result.json", "result.json"),
}


class RecipeError(LyrnError, ValueError):
    """A recipe that cannot run as written (the message names the file, the stage and the key)."""


@dataclass(frozen=True)
class Stage:
    name: str
    run: str  # a key of PRODUCTS
    options: dict  # recipe key (a click parameter name) -> value

    def refs(self) -> list[str]:
        """The stages this one reads (``@STAGE`` values), in order of appearance."""
        out = []
        for v in self.options.values():
            for item in v if isinstance(v, list) else [v]:
                if isinstance(item, str) and item.startswith("@"):
                    name = item[1:].split("/", 1)[0]
                    if name not in out:
                        out.append(name)
        return out


@dataclass(frozen=True)
class Recipe:
    path: str
    name: str
    description: str = ""
    requires_gpu: bool = False
    defaults: dict = field(default_factory=dict)
    stages: tuple = ()

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        names = ", ".join(s.name for s in self.stages)
        raise RecipeError(f"{self.path}: no stage {name!r} (stages: {names})")

    def digest(self) -> str:
        return hashlib.sha256(Path(self.path).read_bytes()).hexdigest()[:16]


def _command(run: str) -> click.Command:
    from lyrn_runtime.cli import main

    ctx = click.Context(main)
    cmd: click.Command = main
    for word in run.split():
        cmd = cmd.get_command(ctx, word)  # type: ignore[attr-defined]
    return cmd


def _params(run: str) -> dict:
    """Recipe key -> click parameter of the command ``run``: every long option's spelling with
    underscores, the parameter's own name, and the name of each positional argument."""
    keys = {}
    for p in _command(run).params:
        keys[p.name] = p
        for opt in getattr(p, "opts", []):
            if opt.startswith("--"):
                keys[opt[2:].replace("-", "_")] = p
    return keys


def _key(k: str) -> str:
    return k.replace("-", "_")


def parse_recipe(path: str | Path) -> Recipe:
    """The recipe at ``path``, checked: known tables, unique stage names, commands the pipeline runs,
    options those commands have (not the ones the pipeline sets), templates that exist, and ``@STAGE``
    values that name an earlier stage."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{path}: not valid TOML ({e})") from None
    unknown = sorted(set(doc) - set(_TOP_LEVEL))
    if unknown:
        raise RecipeError(f"{path}: unknown table(s) {unknown}; a recipe has {list(_TOP_LEVEL)}")
    head = doc.get("recipe", {})
    if not isinstance(head.get("name"), str):
        raise RecipeError(f"{path}: [recipe] needs name = \"...\"")
    extra = sorted(set(head) - {"name", "description", "requires_gpu"})
    if extra:
        raise RecipeError(f"{path}: [recipe] has unknown key(s) {extra}")
    defaults = {_key(k): v for k, v in doc.get("defaults", {}).items()}
    bad = sorted(set(defaults) - set(EXECUTION_OPTIONS))
    if bad:
        raise RecipeError(f"{path}: [defaults] holds execution settings {list(EXECUTION_OPTIONS)} only, "
                          f"got {bad}")
    templates = doc.get("templates", {})
    stages: list[Stage] = []
    for i, raw in enumerate(doc.get("stage", [])):
        stages.append(_parse_stage(path, i, dict(raw), templates, [s.name for s in stages]))
    if not stages:
        raise RecipeError(f"{path}: no [[stage]]")
    return Recipe(str(path), head["name"], head.get("description", ""), bool(head.get("requires_gpu", False)),
                  defaults, tuple(stages))


def _parse_stage(path: Path, i: int, raw: dict, templates: dict, earlier: list[str]) -> Stage:
    name, run = raw.pop("name", None), raw.pop("run", None)
    where = f"{path}: stage {i + 1} ({name or 'no name'})"
    if not isinstance(name, str) or not _NAME.match(name):
        raise RecipeError(f"{where}: needs name = \"...\" (letters, digits, '-', '_', '.')")
    if name in earlier:
        raise RecipeError(f"{where}: a stage named {name!r} comes earlier")
    if run not in PRODUCTS:
        raise RecipeError(f"{where}: run = {run!r}; the pipeline runs {sorted(PRODUCTS)}")
    use = raw.pop("use", None)
    if use is not None:
        if use not in templates:
            raise RecipeError(f"{where}: use = {use!r}, but [templates] has {sorted(templates)}")
        raw = {**templates[use], **raw}
    params, product = _params(run), PRODUCTS[run]
    options = {}
    for k, v in raw.items():
        p = params.get(_key(k))
        if p is None:
            raise RecipeError(f"{where}: 'lyrn {run}' has no option {k!r}")
        if p.name in (product.option, *(o for o, _ in product.extra)):
            raise RecipeError(f"{where}: {k!r} is where the pipeline writes the stage's output; leave it out")
        options[p.name] = v
    stage = Stage(name, run, options)
    for ref in stage.refs():
        if ref not in earlier:
            raise RecipeError(f"{where}: '@{ref}' names no earlier stage (earlier: {earlier})")
    return stage

