"""``lyrn datagen`` (paper IV-B, IV-C): simulated scenes, start poses, cLf rollouts, exact labels,
written as a sharded dataset folder by several processes, resumable and deterministic by seed.
Format: docs/DESIGN.md.

The parts, whose public names are importable from here: ``datagen_config`` (``DatagenConfig``,
``RolloutConfig``, ``PROFILES``, ``ShardedConfig``: the options and their digest), ``scene_sampler``
(``SceneSampler``: one scene's samples and their labels) and ``dataset_writer`` (the shards, the
manifest and ``generate``: resumable, on an executor). This module holds the click commands
(``lyrn datagen``, ``lyrn datagen inspect``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_bytes
from lyrn_train.datagen_config import IOC_VIEWS, PROFILES, DatagenConfig, RolloutConfig, ShardedConfig
from lyrn_train.dataset_writer import (
    DATASET_VERSION,
    OPTIONAL_KEYS,
    SHARD_KEYS,
    build_manifest,
    generate,
    npz_bytes,
    shard_is_complete,
    shard_name,
    shard_scenes,
    stack_samples,
)
from lyrn_train.executor import executor_from_options, executor_options
from lyrn_train.scene_sampler import MAX_LOOKALIKES, SceneSampler, instance_labels, pose_error, rollout


@click.group("datagen", invoke_without_command=True)
@click.option("--scenes", type=int, default=DatagenConfig.scenes, show_default=True, help="Number of scenes.")
@click.option(
    "--samples-per-scene",
    type=int,
    default=DatagenConfig.samples_per_scene,
    show_default=True,
    help="Samples (start pose + rollout) per scene.",
)
@click.option(
    "--preset",
    type=click.Choice(["tiny", "edge", "paper"]),
    default=DatagenConfig.preset,
    show_default=True,
    help="Input size and grid of the network the data is for.",
)
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@click.option(
    "--seed", type=int, default=DatagenConfig.seed, show_default=True, help="Base seed of the scenes."
)
@click.option(
    "--scenes-per-shard",
    type=int,
    default=DatagenConfig.scenes_per_shard,
    show_default=True,
    help="Scenes per shard file (the unit of resume).",
)
@click.option(
    "--out", type=click.Path(file_okay=False), help="Dataset folder (created; resumed if it exists)."
)
@click.option(
    "--profile",
    type=click.Choice(sorted(PROFILES)),
    default=DatagenConfig.profile,
    show_default=True,
    help="Scene and image options (lyrn_train.datagen.PROFILES): 'robust' adds empty scenes, look-alikes, "
    "camera pose perturbation, wider light and colours, noise textures, occluders, blur, noise and JPEG.",
)
@click.option(
    "--empty-fraction",
    type=click.FloatRange(0.0, 1.0),
    default=None,
    help="Share of scenes without a mug (default: the profile's).",
)
@click.option(
    "--lookalike-prob",
    type=click.FloatRange(0.0, 1.0),
    default=None,
    help="Share of scenes with 1-3 look-alikes, never targets (default: the profile's).",
)
@click.option(
    "--lookalike-exclude",
    multiple=True,
    metavar="NAME",
    help="A look-alike never drawn (repeatable): tube, cylinder, cylinder+handle, can, can+handle, bowl, "
    "box, box+handle (LookalikeConfig.exclude; default: the profile's, none).",
)
@click.option(
    "--camera-perturb-deg",
    type=click.FloatRange(0.0, 5.7),
    default=None,
    help="Rendering camera turned per scene by up to this, deg (default: the profile's).",
)
@click.option(
    "--camera-perturb-cm",
    type=click.FloatRange(0.0, 10.0),
    default=None,
    help="Rendering camera moved per scene by up to this, cm (default: the profile's).",
)
@click.option(
    "--near-miss-prob",
    type=click.FloatRange(0.0, 1.0),
    default=None,
    help="Share of samples rolled out towards a goal 5-12 cm beside the followed mug, the gripper beside "
    "it (lyrn_train.near_miss; labels are the real mugs'; default: the profile's, 0).",
)
@click.option(
    "--mugs",
    default=None,
    help="Mugs per scene, N or LO-HI (1-4; default: 1-3). The pose baseline's data uses 1.",
)
@click.option(
    "--pose-labels/--no-pose-labels",
    default=False,
    show_default=True,
    help="Also write each mug's pose and its 9 control points (the pose baseline's labels).",
)
@executor_options
@click.pass_context
def datagen_cmd(
    ctx, scenes, samples_per_scene, preset, workers, seed, scenes_per_shard, out, profile, empty_fraction,
    lookalike_prob, lookalike_exclude, camera_perturb_deg, camera_perturb_cm, near_miss_prob, mugs,
    pose_labels, executor, address
):
    """Generate a labelled dataset in the simulator (resumes an interrupted run in the same --out)."""
    if ctx.invoked_subcommand is not None:
        return
    if not out:
        raise click.UsageError("--out DIR is required")
    n_val = DatagenConfig.val_every
    if scenes < n_val:
        raise click.UsageError(
            f"--scenes {scenes} gives no validation scene (scene i is validation when i % {n_val} == "
            f"{n_val - 1}; 'lyrn train' needs one): give --scenes >= {n_val}"
        )
    options = {"empty_fraction": empty_fraction, "lookalike_prob": lookalike_prob,
               "mugs": _mug_range(mugs) if mugs else None, "pose_labels": pose_labels or None}
    cfg = DatagenConfig.from_profile(
        profile,
        preset=preset,
        scenes=scenes,
        samples_per_scene=samples_per_scene,
        seed=seed,
        scenes_per_shard=scenes_per_shard,
        **{k: v for k, v in options.items() if v is not None},
    )
    if lookalike_exclude:
        try:
            cfg = replace(cfg, lookalikes=replace(cfg.lookalikes, exclude=tuple(lookalike_exclude)))
        except ValueError as e:
            raise click.UsageError(f"--lookalike-exclude: {e}") from None
    camera = {}
    if camera_perturb_deg is not None:
        camera["camera_perturb_rot"] = float(np.radians(camera_perturb_deg))
    if camera_perturb_cm is not None:
        camera["camera_perturb_pos"] = camera_perturb_cm / 100.0
    if camera:
        cfg = replace(cfg, scene=replace(cfg.scene, **camera))
    if near_miss_prob is not None:
        cfg = replace(cfg, near_miss=replace(cfg.near_miss, prob=near_miss_prob))
    m = generate(cfg, out, executor=executor_from_options(executor, workers, address))
    g = m["generation"]
    size = sum(f.stat().st_size for f in Path(out).glob("shard-*.npz"))
    click.echo(
        f"{m['counts']['samples']} samples in {len(m['shards'])} shards, {g['seconds']:.1f} s "
        f"({g['samples_generated'] / max(g['seconds'], 1e-9):.1f} samples/s with {workers} workers), "
        f"{size / 1e6:.1f} MB ({size / 1e6 / max(m['counts']['samples'], 1) * 1000:.1f} MB per 1000 samples)"
    )


def _mug_range(text: str) -> tuple[int, int]:
    """``"2"`` -> (2, 2), ``"1-3"`` -> (1, 3)."""
    try:
        lo, _, hi = text.partition("-")
        lo, hi = int(lo), int(hi or lo)
    except ValueError:
        raise click.BadParameter(f"expected N or LO-HI, got {text!r}", param_hint="--mugs") from None
    if not 1 <= lo <= hi <= 4:
        raise click.BadParameter(f"mugs per scene must be 1-4 with LO <= HI, got {text!r}",
                                 param_hint="--mugs")
    return lo, hi


@datagen_cmd.command("inspect")
@click.argument("data", type=click.Path(exists=True, file_okay=False))
@click.option("--index", type=int, default=0, show_default=True, help="Sample index over all shards.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="PNG to write.")
@click.option("--scale", type=int, default=4, show_default=True, help="Upscaling of the network image.")
def inspect_cmd(data, index, output, scale):
    """Draw one sample: the image with the grid, IoC shading, cell owners and each instance's V and |u|."""
    from lyrn_train.inspect import load_sample, render_sample

    try:
        sample = load_sample(data, index)
    except (IndexError, FileNotFoundError, KeyError, ValueError) as e:
        raise click.ClickException(f"cannot read sample {index} of {data}: {e}") from e
    img = render_sample(sample, scale)
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise click.ClickException("PNG encoding failed")
    atomic_write_bytes(output, buf.tobytes())
    click.echo(f"wrote {output}")


__all__ = [
    "DATASET_VERSION",
    "IOC_VIEWS",
    "MAX_LOOKALIKES",
    "OPTIONAL_KEYS",
    "PROFILES",
    "SHARD_KEYS",
    "DatagenConfig",
    "RolloutConfig",
    "SceneSampler",
    "ShardedConfig",
    "build_manifest",
    "datagen_cmd",
    "generate",
    "inspect_cmd",
    "instance_labels",
    "npz_bytes",
    "pose_error",
    "rollout",
    "shard_is_complete",
    "shard_name",
    "shard_scenes",
    "stack_samples",
]
