"""``lyrn pipeline RECIPE --out DIR``: re-create a model end to end from a recipe (``recipes/*.toml``).

A recipe is the command list of a model card as data. Each ``[[stage]]`` names a ``lyrn`` command
(``run = "datagen"``, ``run = "evaluate closed-loop"``) and its options, spelt as on the command line
(``samples-per-scene = 5``; ``samples_per_scene`` is the same key); defaults stay with the commands.
Values: a scalar, a list (a repeated option, or an option of several values such as ``mugs = [1, 4]``),
a table for ``FIELD=VALUE`` options (``control = {stall_frames = 0}``), and ``"@STAGE"`` for what an
earlier stage made (``"@STAGE/FILE"`` for a file in its folder). ``use = "NAME"`` starts a stage from
``[templates.NAME]``. ``[defaults]`` holds execution settings (``workers``, ``threads``, ``device``)
given to every command that has the option and does not set it; ``[recipe]`` names the recipe and marks
one that needs a GPU (``requires_gpu = true``).

Each stage writes into ``DIR/<stage>/``: the command's outputs (``PRODUCTS``: a dataset folder, a
training run, ``model.onnx``, or ``result.json`` of an evaluation, with its ``.md`` where the command
writes one) and ``stage.json`` (the equivalent command line, the config digest, the inputs' digests,
wall time, a summary of the result). ``DIR/pipeline.json`` lists every stage's status and wall time.

Resume and skipping: a stage whose ``stage.json`` is complete, with the digest this recipe gives it,
and whose output exists, is skipped. An interrupted stage reruns in its folder (data generation and
DAgger resume their shards, training resumes from ``last.pt``). A stage whose folder holds another
digest is refused: change the recipe's stage name, or remove that folder and the stages after it.
The digest covers the command, its options except the execution settings (``EXECUTION_OPTIONS``: they
do not change what is made) and the digests of the stages it reads, so an edit reruns the stages that
depend on it and no others.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import click

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.errors import LyrnError
from lyrn_train.executor import EXECUTORS, ExecutorConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: options that say where or how fast a command runs, not what it makes: outside every digest
EXECUTION_OPTIONS = ("workers", "threads", "device", "executor", "address")
STAGE_FILE, PIPELINE_FILE = "stage.json", "pipeline.json"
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
    "evaluate offline": Product("json_path", "result.json", "result.json"),
    "evaluate closed-loop": Product("json_path", "result.json", "result.json"),
    "evaluate faults": Product("json_path", "result.json", "result.json"),
    "evaluate frames": Product("json_path", "result.json", "result.json"),
    "bench": Product("json_path", "result.json", "result.json"),
}


class RecipeError(LyrnError, ValueError):
    """A recipe that cannot run as written (the message names the file, the stage and the key)."""


# ----------------------------------------------------------------------------- the recipe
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


# ----------------------------------------------------------------------------- one stage
@dataclass(frozen=True)
class RunSettings:
    """What the pipeline command adds to the recipe's execution settings (None: the recipe's)."""

    workers: int | None = None
    device: str | None = None
    executor: str = ExecutorConfig.kind
    address: str | None = ExecutorConfig.address


def stage_dir(out: Path, stage: Stage) -> Path:
    return out / stage.name


def primary_output(out: Path, stage: Stage) -> Path:
    primary = PRODUCTS[stage.run].primary
    return stage_dir(out, stage) if primary is None else stage_dir(out, stage) / primary


def _resolve(value, out: Path, recipe: Recipe):
    """``@STAGE[/FILE]`` -> the path it names; other values unchanged (lists element-wise)."""
    if isinstance(value, list):
        return [_resolve(v, out, recipe) for v in value]
    if isinstance(value, str) and value.startswith("@"):
        name, _, rel = value[1:].partition("/")
        stage = recipe.stage(name)
        return str(stage_dir(out, stage) / rel) if rel else str(primary_output(out, stage))
    return value


def effective_options(stage: Stage, recipe: Recipe, settings: RunSettings) -> dict:
    """The stage's options with the recipe's defaults and the run's settings where the command has them."""
    params = {p.name for p in _command(stage.run).params}
    opts = dict(stage.options)
    for k, v in recipe.defaults.items():
        if k in params and k not in opts:
            opts[k] = v
    given = {"workers": settings.workers, "device": settings.device}
    if settings.executor != ExecutorConfig.kind:
        given.update(executor=settings.executor, address=settings.address)
    for k, v in given.items():
        if v is not None and k in params:
            opts[k] = v
    return opts


def stage_digest(stage: Stage, digests: dict) -> str:
    """sha256 of the command, its options less ``EXECUTION_OPTIONS`` and the digests of the stages it
    reads (first 16 hex digits)."""
    what = {
        "run": stage.run,
        "options": {k: v for k, v in sorted(stage.options.items()) if k not in EXECUTION_OPTIONS},
        "inputs": {r: digests[r] for r in stage.refs()},
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


def argv(stage: Stage, options: dict, out: Path, recipe: Recipe) -> list[str]:
    """The ``lyrn`` arguments of the stage (options, then positional arguments)."""
    params = {p.name: p for p in _command(stage.run).params}
    product, folder = PRODUCTS[stage.run], stage_dir(out, stage)
    opts = dict(options)
    opts[product.option] = str(folder if product.file is None else folder / product.file)
    for name, file in product.extra:
        opts[name] = str(folder / file)
    args, positional = stage.run.split(), []
    for name, value in opts.items():
        p, value = params[name], _resolve(value, out, recipe)
        if isinstance(p, click.Argument):
            positional += [str(v) for v in (value if isinstance(value, list) else [value])]
            continue
        flag = next((o for o in p.opts if o.startswith("--")), p.opts[0])
        args += _option_args(flag, p, value)
    return args + positional


def _option_args(flag: str, p: click.Option, value) -> list[str]:
    if p.is_flag:
        if not isinstance(value, bool):
            raise RecipeError(f"{flag} is a flag: give true or false, got {value!r}")
        return [flag] if value else []
    if isinstance(value, dict):
        value = [f"{k}={v}" for k, v in value.items()]
    if isinstance(value, list) and p.multiple:
        out = []
        for v in value:
            out += [flag, *map(str, v if isinstance(v, list) else [v])]
        return out
    if isinstance(value, list):
        return [flag, *map(str, value)]
    return [flag, str(value)]


def shell_line(args: list[str]) -> str:
    import shlex

    return "lyrn " + " ".join(shlex.quote(a) for a in args)


def _summary(stage: Stage, out: Path) -> dict | None:
    """A few numbers of what the stage made, for ``stage.json`` and ``pipeline.json``."""
    folder = stage_dir(out, stage)
    try:
        if stage.run in ("datagen", "dagger"):
            m = json.loads((folder / "manifest.json").read_text())
            return {"samples": m["counts"]["samples"], "shards": len(m["shards"])}
        if stage.run == "train":
            rows = [json.loads(ln) for ln in (folder / "log.jsonl").read_text().splitlines() if ln.strip()]
            best = [r for r in rows if r.get("best")][-1]
            return {"epochs": len(rows), "best_epoch": best["epoch"],
                    **{k: best["val"][k] for k in ("score", "V_mae", "u_mae", "diff_error")}}
        if stage.run == "export":
            return json.loads((folder / "export.json").read_text())
        r = json.loads((folder / "result.json").read_text())
        return (r.get("summary") or {}).get("overall") or {k: v for k, v in r.items() if isinstance(v, float)}
    except (OSError, KeyError, IndexError, ValueError, TypeError):
        return None


def stage_state(stage: Stage, out: Path, digest: str) -> str:
    """``done``, ``partial`` (begun with this digest), ``new`` or ``foreign`` (another digest, or files
    that no stage record explains)."""
    folder = stage_dir(out, stage)
    rec_path = folder / STAGE_FILE
    if not rec_path.exists():
        return "foreign" if folder.exists() and any(folder.iterdir()) else "new"
    rec = json.loads(rec_path.read_text())
    if rec.get("digest") != digest:
        return "foreign"
    return "done" if rec.get("complete") and primary_output(out, stage).exists() else "partial"


def run_stage(stage: Stage, recipe: Recipe, out: Path, settings: RunSettings, digests: dict) -> dict:
    """Run one stage (see the module doc for skipping and resuming); its pipeline.json row."""
    from lyrn_runtime.cli import main

    digest = stage_digest(stage, digests)
    folder = stage_dir(out, stage)
    state = stage_state(stage, out, digest)
    args = argv(stage, effective_options(stage, recipe, settings), out, recipe)
    row = {"stage": stage.name, "run": stage.run, "digest": digest, "command": shell_line(args)}
    if state == "foreign":
        raise RecipeError(
            f"{folder} holds another config of stage {stage.name!r} (or files no stage record explains): "
            f"rename the stage in the recipe, or remove {folder} and the stages after it"
        )
    if state == "done":
        rec = json.loads((folder / STAGE_FILE).read_text())
        return {**row, "status": "skipped", "seconds": rec.get("seconds"), "result": rec.get("result")}
    if stage.run == "train" and (folder / "last.pt").exists():
        args = args[:1] + ["--resume"] + args[1:]
    folder.mkdir(parents=True, exist_ok=True)
    rec = {**row, "recipe": recipe.name, "inputs": {r: digests[r] for r in stage.refs()}, "argv": args,
           "complete": False, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write_text(folder / STAGE_FILE, json.dumps(rec, indent=1))
    click.echo(f"== stage {stage.name}: {shell_line(args)}", err=True)
    t0 = time.monotonic()
    try:
        main.main(args=args, prog_name="lyrn", standalone_mode=False)
    except click.ClickException as e:
        raise click.ClickException(f"stage {stage.name} failed: {e.format_message()}") from e
    rec.update(complete=True, seconds=time.monotonic() - t0, result=_summary(stage, out))
    atomic_write_text(folder / STAGE_FILE, json.dumps(rec, indent=1, default=str))
    return {**row, "status": "ran", "seconds": rec["seconds"], "result": rec["result"]}


# ----------------------------------------------------------------------------- the pipeline
def check_device(recipe: Recipe, settings: RunSettings) -> None:
    """A recipe that needs a GPU runs where torch sees one, or where the run names another device."""
    if not recipe.requires_gpu or settings.device is not None:
        return
    import torch

    if not torch.cuda.is_available():
        raise RecipeError(
            f"recipe {recipe.name!r} ({recipe.path}) needs a GPU (requires_gpu = true) and torch "
            f"{torch.__version__} sees none: run it on a CUDA machine, or give --device cpu to run it here"
        )


def run_pipeline(recipe: Recipe, out: str | Path, settings: RunSettings = RunSettings(),
                 until: str | None = None) -> dict:
    """Run the recipe's stages in order (up to ``until``) into ``out``; returns pipeline.json."""
    check_device(recipe, settings)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = list(recipe.stages)
    if until is not None:
        stages = stages[: stages.index(recipe.stage(until)) + 1]
    digests: dict = {}
    rows: list = []
    t0 = time.monotonic()
    doc = {"recipe": recipe.path, "name": recipe.name, "recipe_sha256": recipe.digest(), "out": str(out)}

    def save(complete: bool) -> dict:
        pending = [{"stage": s.name, "run": s.run, "status": "pending"} for s in stages[len(rows):]]
        d = {**doc, "complete": complete, "wall_s": time.monotonic() - t0, "stages": rows + pending}
        atomic_write_text(out / PIPELINE_FILE, json.dumps(d, indent=1, default=str))
        return d

    save(False)
    for stage in stages:
        rows.append(run_stage(stage, recipe, out, settings, digests))
        digests[stage.name] = rows[-1]["digest"]
        save(False)
    return save(len(stages) == len(recipe.stages))


def plan(recipe: Recipe, out: str | Path, settings: RunSettings = RunSettings()) -> list[dict]:
    """Each stage's status (done, partial, new, foreign), digest and command line, running nothing."""
    out, digests, rows = Path(out), {}, []
    for stage in recipe.stages:
        digests[stage.name] = digest = stage_digest(stage, digests)
        args = argv(stage, effective_options(stage, recipe, settings), out, recipe)
        rows.append({"stage": stage.name, "status": stage_state(stage, out, digest), "digest": digest,
                     "command": shell_line(args)})
    return rows


@click.command("pipeline")
@click.argument("recipe", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Folder of the run: one folder per stage, pipeline.json (resumed if it exists).")
@click.option("--workers", type=click.IntRange(1), default=None,
              help="Worker processes (or Ray actors) of every stage that has them [default: the recipe's].")
@click.option("--device", default=None,
              help="Training device of every stage that has one, e.g. cuda [default: the recipe's]; a "
              "recipe marked requires_gpu runs on the CPU only when this says cpu.")
@click.option("--executor", type=click.Choice(EXECUTORS), default=ExecutorConfig.kind, show_default=True,
              help="Where data generation, DAgger and the closed-loop evaluations run (see 'lyrn datagen').")
@click.option("--address", default=ExecutorConfig.address,
              help="Ray cluster to join with --executor ray ('auto', 'ray://HOST:10001').")
@click.option("--until", default=None, help="Stop after this stage.")
@click.option("--dry-run", is_flag=True, help="Print each stage's status and command; run nothing.")
def pipeline_cmd(recipe, out, workers, device, executor, address, until, dry_run):
    """Run a recipe's stages (datagen, training, DAgger, export, evaluations) into OUT, skipping the
    stages already made with the same config (see recipes/)."""
    try:
        ExecutorConfig(kind=executor, address=address)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    r = parse_recipe(recipe)
    settings = RunSettings(workers=workers, device=device, executor=executor, address=address)
    if dry_run:
        for row in plan(r, out, settings):
            click.echo(f"{row['stage']:>18s}  {row['status']:8s} {row['digest']}  {row['command']}")
        return
    doc = run_pipeline(r, out, settings, until)
    for row in doc["stages"]:
        secs = row.get("seconds")
        click.echo(f"{row['stage']:>18s}  {row['status']:8s} {'' if secs is None else f'{secs:8.1f} s'}")
    click.echo(f"recipe {r.name}: {'complete' if doc['complete'] else 'stopped'} in {doc['wall_s']:.0f} s; "
               f"{Path(out) / PIPELINE_FILE}")
