"""``lyrn evaluate pose``: the pose baseline's accuracy (paper V-A, Table II).

- **ADD-S** on a held-out ``lyrn datagen --pose-labels`` set: per sample, the highest-scoring detection's
  PnP pose against the true pose, both in the frame of the camera the image was rendered from (the
  paper's synthetic test: the network is scored, not the calibration); correct when ADD-S is below the
  threshold (12 mm, the paper's). A sample without a detection counts as wrong.
- **Table II** on the Table III scenes (``protocols.PROTOCOLS["table3"]``, the same scenes and start
  poses): the first frame of each trajectory through the calibrated camera, the pose PBVS would follow
  (the smallest cLf value at the start joint angles) correct when it lies within 3 cm of a real mug in the
  base frame's x-y plane, per mug count; and the share of all mugs that some estimate finds within 3 cm.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.pose_decode import detect
from lyrn_runtime.pose_metrics import TRANSLATION_THRESHOLD_M
from lyrn_runtime.pose_points import pose_from_points


def add_s_accuracy(policy, data: str | Path, limit: int | None = None, progress=None) -> dict:
    """ADD-S figures of ``policy`` (a ``PbvsPolicy``) on the samples of ``data`` (both splits): accuracy
    at the paper's 12 mm and at 10 % of this mug's body diameter (``pose_metrics.diameter_threshold_m``)."""
    from lyrn_runtime.pose_metrics import PAPER_THRESHOLD_M, add_s, diameter_threshold_m, mug_model_points

    arrays = _test_arrays(data, limit)
    points = mug_model_points(policy.mug)
    errs, found = [], 0
    rows = range(len(arrays["image"]))
    for i in rows if progress is None else progress(rows, "ADD-S"):
        conf, kp = policy.infer(arrays["image"][i])
        dets = detect(conf, kp, policy.conf_threshold)
        T_true, T_cam = arrays["T_base_mug"][i, 0].astype(float), arrays["T_base_cam"][i].astype(float)
        T_est = None
        if dets:
            T_est = pose_from_points(dets[0].keypoints, policy.calib.K, T_cam, policy.crop_resize, policy.mug)
        found += T_est is not None
        errs.append(np.inf if T_est is None else add_s(T_est, T_true, points))
    e = np.array(errs)
    fin = e[np.isfinite(e)]
    return {
        "samples": len(e),
        "detected": int(found),
        "threshold_mm": PAPER_THRESHOLD_M * 1000,
        "accuracy_percent": float(100.0 * np.mean(e < PAPER_THRESHOLD_M)),
        "diameter_threshold_mm": diameter_threshold_m(policy.mug) * 1000,
        "accuracy_at_diameter_percent": float(100.0 * np.mean(e < diameter_threshold_m(policy.mug))),
        "add_s_mm_median": float(np.median(fin) * 1000) if fin.size else None,
        "add_s_mm_mean": float(np.mean(fin) * 1000) if fin.size else None,
    }


def _test_arrays(data, limit: int | None) -> dict:
    """image, T_base_mug, T_base_cam of every sample of the folder (train and val splits alike)."""
    from lyrn_train.dataset_format import _read, read_manifest

    m = read_manifest(data)
    if int(m.get("K_max", 1)) != 1:
        raise click.ClickException(f"{data} has up to {m['K_max']} mugs per image: the ADD-S test set is the "
                                   "paper's, one mug per image ('lyrn datagen --mugs 1 --pose-labels')")
    parts = {k: [] for k in ("image", "T_base_mug", "T_base_cam")}
    for sh in m["shards"]:
        path = Path(data) / sh["name"]
        with np.load(path, allow_pickle=False) as z:
            if "T_base_cam" not in z.files:
                raise click.ClickException(
                    f"{path} has no pose labels with the rendering camera "
                    "(generate the test set with 'lyrn datagen --pose-labels')"
                )
            for k in parts:
                parts[k].append(_read(z, path, k))
    out = {k: np.concatenate(v) for k, v in parts.items()}
    keep = np.flatnonzero(np.isfinite(out["T_base_mug"][:, 0, 0, 0]))  # samples with a mug
    keep = keep[:limit] if limit else keep
    return {k: v[keep] for k, v in out.items()}


def table2(model: str | Path, limit: int | None = None, progress=None) -> dict:
    """Table II figures on the Table III scenes' start frames (module doc), per mug count and overall."""
    from lyrn_runtime.lyapunov import clf_control
    from lyrn_runtime.objects import mug_goal
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_runtime.preprocess import preprocess
    from lyrn_runtime.sim.scene import SimScene
    from lyrn_train.protocols import PROTOCOLS, trajectories
    from lyrn_train.sampling import StartPoseConfig, sample_start_q

    trs = trajectories(PROTOCOLS["table3"])
    trs = trs[:limit] if limit else trs
    scene = SimScene()
    policy = PbvsPolicy.load(model, calib=scene.camera.calib, threads=1)
    table = scene.camera.calib.table_height
    by = {}
    for tr in trs if progress is None else progress(trs, "Table II"):
        scene.reset(tr.scene_seed, n_mugs=tr.n_mugs)
        rng = np.random.default_rng([tr.scene_seed, tr.start])

        def collides(q):
            scene.set_q(q)
            return scene.in_collision()

        q0 = sample_start_q(rng, StartPoseConfig(), collides, table)
        if q0 is None:
            raise click.ClickException(f"no start pose for table3 trajectory {tr.index}")
        scene.set_q(q0)
        rgb = preprocess(scene.camera.network_frame(policy.crop_resize, True), policy.crop_resize)
        est = [T for _, T in policy.estimate(rgb)]
        true = np.array([T[:2, 3] for T in scene.mug_poses()])
        row = by.setdefault(
            tr.n_mugs, {"frames": 0, "followed_ok": 0, "mugs": 0, "mugs_found": 0, "no_pose": 0}
        )
        row["frames"] += 1
        row["mugs"] += len(true)
        if not est:
            row["no_pose"] += 1
            continue
        xy = np.array([T[:2, 3] for T in est])
        d = np.linalg.norm(xy[:, None] - true[None], axis=2)  # (estimates, mugs) m
        row["mugs_found"] += int(np.sum(d.min(0) < TRANSLATION_THRESHOLD_M))
        Vs = [clf_control(q0, mug_goal(T, policy.mug), tcp=policy.T_flange_tcp)[0] for T in est]
        row["followed_ok"] += int(d[int(np.argmin(Vs))].min() < TRANSLATION_THRESHOLD_M)
    scene.close()
    out = {}
    for n, r in sorted(by.items()):
        out[str(n)] = {
            **r,
            "followed_percent": 100.0 * r["followed_ok"] / r["frames"],
            "mugs_found_percent": 100.0 * r["mugs_found"] / max(r["mugs"], 1),
        }
    tot = {
        k: sum(r[k] for r in by.values()) for k in ("frames", "followed_ok", "mugs", "mugs_found", "no_pose")
    }
    out["overall"] = {
        **tot,
        "followed_percent": 100.0 * tot["followed_ok"] / max(tot["frames"], 1),
        "mugs_found_percent": 100.0 * tot["mugs_found"] / max(tot["mugs"], 1),
        "mean_of_counts_percent": float(np.mean([v["followed_percent"] for k, v in out.items()])),
    }
    return out


def _progress(items, label):
    with click.progressbar(items, label=label, show_pos=True) as bar:
        yield from bar


@click.command("pose")
@click.option(
    "--model",
    required=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Pose model (from 'lyrn pose export').",
)
@click.option(
    "--data",
    type=click.Path(exists=True, file_okay=False),
    help="Held-out 'lyrn datagen --pose-labels' folder for ADD-S (skipped when not given).",
)
@click.option("--limit", type=click.IntRange(1), default=None, help="At most N samples / N trajectories.")
@click.option("--no-table2", is_flag=True, help="Skip the Table II figures on the Table III scenes.")
@click.option(
    "--json", "json_path", type=click.Path(dir_okay=False), default="out/pose.json", show_default=True
)
def pose_eval_cmd(model, data, limit, no_table2, json_path):
    """ADD-S on a synthetic test set and the paper's Table II metric on the Table III scenes."""
    from lyrn_runtime.calibration_file import from_dict
    from lyrn_runtime.pbvs_policy import PbvsPolicy
    from lyrn_train.dataset_format import read_manifest

    t0 = time.perf_counter()
    out = {"model": str(model)}
    if data:
        m = read_manifest(data)
        if "calibration" not in m:
            raise click.ClickException(f"{data}/manifest.json has no calibration (not a 'lyrn datagen' "
                                       "folder)")
        calib = from_dict(m["calibration"], where=f"{data}/manifest.json")
        out["add_s"] = add_s_accuracy(
            PbvsPolicy.load(model, calib=calib, threads=2), data, limit=limit, progress=_progress
        )
        a = out["add_s"]
        click.echo(
            f"ADD-S < {a['threshold_mm']:.0f} mm: {a['accuracy_percent']:.1f} % of {a['samples']}, < "
            f"{a['diameter_threshold_mm']:.1f} mm: {a['accuracy_at_diameter_percent']:.1f} % (median "
            f"{'-' if a['add_s_mm_median'] is None else round(a['add_s_mm_median'], 1)} mm, "
            f"{a['detected']} detected)"
        )
    if not no_table2:
        out["table2"] = table2(model, limit, progress=_progress)
        for n, r in out["table2"].items():
            click.echo(
                f"Table II {n}: followed pose within 3 cm {r['followed_percent']:.1f} %, mugs found "
                f"{r['mugs_found_percent']:.1f} % ({r['frames']} frames)"
            )
    out["wall_s"] = time.perf_counter() - t0
    Path(json_path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json_path, json.dumps(out, indent=1))
    click.echo(f"wrote {json_path}")
