"""``lyrn pipeline RECIPE --out DIR``: re-create a model end to end from a recipe (``recipes/*.toml``).

Recipes are read and checked in ``recipe`` (the format, ``parse_recipe``); a stage's folder, its digest and
when it is skipped, resumed or refused in ``stage_runner`` (``run_stage``); their public names are
importable from here. This module runs the stages in order (``run_pipeline``; ``plan`` for ``--dry-run``)
and holds the click command. ``DIR/pipeline.json`` lists every stage's status, wall time and CPU time.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from lyrn_runtime.atomic import atomic_write_text
from lyrn_train.executor import EXECUTORS, ExecutorConfig
from lyrn_train.recipe import EXECUTION_OPTIONS, PRODUCTS, Product, Recipe, RecipeError, Stage, parse_recipe
from lyrn_train.stage_runner import (
    STAGE_FILE,
    RunSettings,
    argv,
    effective_options,
    primary_output,
    run_stage,
    shell_line,
    stage_digest,
    stage_dir,
    stage_state,
)

PIPELINE_FILE = "pipeline.json"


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
        secs, cpu = row.get("seconds"), row.get("cpu_s")
        click.echo(f"{row['stage']:>18s}  {row['status']:8s} {'' if secs is None else f'{secs:8.1f} s'}"
                   f"{'' if cpu is None else f'  cpu {cpu:8.1f} s'}")
    click.echo(f"recipe {r.name}: {'complete' if doc['complete'] else 'stopped'} in {doc['wall_s']:.0f} s; "
               f"{Path(out) / PIPELINE_FILE}")


__all__ = [
    "EXECUTION_OPTIONS",
    "PIPELINE_FILE",
    "PRODUCTS",
    "STAGE_FILE",
    "Product",
    "Recipe",
    "RecipeError",
    "RunSettings",
    "Stage",
    "argv",
    "check_device",
    "effective_options",
    "parse_recipe",
    "pipeline_cmd",
    "plan",
    "primary_output",
    "run_pipeline",
    "run_stage",
    "shell_line",
    "stage_digest",
    "stage_dir",
    "stage_state",
]
