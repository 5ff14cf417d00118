"""``lyrn pose train`` and ``lyrn pose export``: the pose baseline's training and its ONNX file
(``pose_train``, ``pose_export``); ``lyrn evaluate pose`` scores it (``pose_evaluate``)."""

from __future__ import annotations

from dataclasses import replace

import click

from lyrn_train.pose_train import PoseTrainConfig


@click.group("pose")
def pose_cmd():
    """The pose-estimation baseline (PBVS): train, export."""


@pose_cmd.command("train")
@click.argument("data", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder (log, checkpoints).")
@click.option(
    "--preset",
    type=click.Choice(["tiny", "edge", "paper"]),
    default=PoseTrainConfig.preset,
    show_default=True,
    help="Backbone and grid (must match the data's input size and grid).",
)
@click.option("--epochs", type=click.IntRange(1), default=PoseTrainConfig.epochs, show_default=True)
@click.option("--batch-size", type=click.IntRange(2), default=PoseTrainConfig.batch_size, show_default=True)
@click.option("--lr", type=click.FloatRange(0, min_open=True), default=PoseTrainConfig.lr, show_default=True)
@click.option("--seed", type=int, default=PoseTrainConfig.seed, show_default=True)
@click.option(
    "--init",
    type=click.Path(exists=True, dir_okay=False),
    help="A LyRN model (ONNX or checkpoint) of the same preset whose backbone and FPN start the network.",
)
@click.option("--no-augment", is_flag=True, help="Train without the augmentation.")
@click.option("--threads", type=click.IntRange(1), default=PoseTrainConfig.threads, show_default=True)
@click.option(
    "--max-samples", type=click.IntRange(16), default=None, help="Use only the first N training samples."
)
@click.option("--resume", is_flag=True, help="Continue after the last finished epoch in --out.")
def train_cmd(
    data, out, preset, epochs, batch_size, lr, seed, init, no_augment, threads, max_samples, resume
):
    """Train the pose network on 'lyrn datagen --pose-labels' folders."""
    from lyrn_train.pose_train import train

    cfg = replace(
        PoseTrainConfig(),
        data=tuple(data),
        preset=preset,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        init=init,
        augment=not no_augment,
        threads=threads,
        max_samples=max_samples,
    )

    def progress(items, label):
        with click.progressbar(items, label=label, show_pos=True) as bar:
            yield from bar

    row = train(cfg, out, resume=resume, progress=progress)
    if row:
        click.echo(
            f"epoch {row['epoch'] + 1}: validation keypoint error {row['val_kp_px_mean']:.2f} px mean, "
            f"{row['val_kp_px_median']:.2f} px median; checkpoints in {out}"
        )


@pose_cmd.command("export")
@click.argument("ckpt", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "-o", "--output", "out", required=True, type=click.Path(dir_okay=False), help="ONNX file to write."
)
@click.option("--model-version", type=click.IntRange(1), default=1, show_default=True)
def export_cmd(ckpt, out, model_version):
    """Export a pose checkpoint to ONNX with its metadata (parity-checked, written atomically)."""
    from lyrn_train.pose_export import export_pose
    from lyrn_train.pose_train import load_pose_checkpoint

    model, ck = load_pose_checkpoint(ckpt)
    config = {**ck["config"], "dataset": ck.get("dataset") or {}, "epoch": ck.get("epoch"),
              "version": ck.get("version", "0")}
    try:
        rep = export_pose(model, out, config, model_version=model_version)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {rep.path} ({rep.bytes / 1e6:.1f} MB), parity {rep.max_abs_diff}")
