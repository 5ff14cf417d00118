"""The README's quick tour without its traps: each refused mistake is one usage line, and the output
options read the same in every command (``-o``/``--output`` is an output file, ``--out`` a folder)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from click.testing import CliRunner

from lyrn_runtime import cli

COMMANDS = [
    ["bench"], ["bench-preset"], ["calibrate"], ["calibrate", "board"], ["dagger"], ["datagen"],
    ["datagen", "inspect"], ["evaluate", "closed-loop"], ["evaluate", "compare"], ["evaluate", "faults"],
    ["evaluate", "frames"], ["evaluate", "offline"], ["export"], ["run"], ["sim", "snapshot"],
    ["sim", "grasp-check"], ["train"],
]


def invoke(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args])


def usage_error(r) -> str:
    """The result's one usage-error line (exit status 2, no traceback)."""
    assert r.exit_code == 2, (r.output, r.exception)
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1, r.output
    return lines[0]


def test_calibrate_refuses_one_file_for_summary_and_calibration(tmp_path):
    same = tmp_path / "calib.json"
    line = usage_error(invoke("calibrate", "--sim", "--json", same, "-o", same))
    assert "--json" in line and "--output" in line and not same.exists()
    line = usage_error(invoke("calibrate", "--sim", "--json", tmp_path / "." / "calib.json", "-o", same))
    assert "overwrite" in line  # the same file by another spelling


def test_readme_tour_uses_two_calibration_files():
    from pathlib import Path

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    (line,) = [ln for ln in readme.splitlines() if ln.startswith("lyrn calibrate --sim")]
    json_path = re.search(r"--json (\S+)", line).group(1)
    out = re.search(r"-o (\S+)", line).group(1)
    assert json_path != out


def test_datagen_refuses_a_split_without_validation(tmp_path):
    from lyrn_train.datagen import DatagenConfig

    line = usage_error(invoke("datagen", "--scenes", "4", "--preset", "tiny", "--out", tmp_path / "d"))
    assert f"--scenes >= {DatagenConfig.val_every}" in line and not (tmp_path / "d").exists()


def _dataset_without_val(folder) -> None:
    """A minimal valid 'tiny' dataset whose every sample is in the train split."""
    from lyrn_runtime.lyapunov import jtqj
    from lyrn_train.presets import get_preset

    p, n, K = get_preset("tiny"), 4, 1
    q = np.zeros((n, 6), np.float32)
    d = {
        "image": np.full((n, p.input_size, p.input_size, 3), 110, np.uint8),
        "q": q,
        "V": np.full((n, K), 0.1, np.float32),
        "u": np.zeros((n, K, 6), np.float32),
        "T_base_goal": np.tile(np.eye(4, dtype=np.float32), (n, K, 1, 1)),
        "n_instances": np.ones(n, np.int8),
        "ioc": np.zeros((n, p.grid, p.grid), np.float32),
        "owner": np.full((n, p.grid, p.grid), -1, np.int8),
        "JtQJ": np.stack([jtqj(x) for x in q]).astype(np.float32),
        "followed": np.zeros(n, np.int8),
        "scene_id": np.arange(n, dtype=np.int64),
        "split": np.zeros(n, np.uint8),
    }
    d["ioc"][:, 1, 1], d["owner"][:, 1, 1] = 1.0, 0
    folder.mkdir(parents=True)
    np.savez(folder / "shard-00000.npz", **d)
    manifest = {
        "version": "test", "preset": "tiny", "input_size": p.input_size, "grid": p.grid, "K_max": K,
        "channel_order": "RGB", "seed": 0, "n_scenes": n, "samples_per_scene": 1,
        "shards": [{"name": "shard-00000.npz", "n": n, "scene_range": [0, n]}],
        "counts": {"train": n, "val": 0}, "complete": True,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_train_without_val_samples_is_one_line(tmp_path):
    _dataset_without_val(tmp_path / "d")
    d, run = tmp_path / "d", tmp_path / "run"
    r = invoke("train", "--preset", "tiny", "--data", d, "--out", run, "--epochs", 1)
    assert r.exit_code == 1 and "Traceback" not in r.output, (r.output, r.exception)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1 and "'val'" in errors[0], r.stderr


@pytest.mark.parametrize("held", ["last.pt", "best.pt", "log.jsonl"])
def test_train_refuses_an_out_that_holds_a_run(tmp_path, held):
    out = tmp_path / "run"
    out.mkdir()
    (out / held).write_text("x")
    line = usage_error(invoke("train", "--data", tmp_path, "--out", out))
    assert held in line and "--resume" in line and "--overwrite" in line
    assert (out / held).read_text() == "x"  # untouched
    line = usage_error(invoke("train", "--data", tmp_path, "--out", out, "--resume", "--overwrite"))
    assert "one" in line


def test_train_overwrite_starts_over_and_says_where_the_checkpoints_are(tmp_path, monkeypatch):
    import lyrn_train.train as tr

    out = tmp_path / "run"
    out.mkdir()
    (out / "log.jsonl").write_text('{"epoch": 0}\n')
    seen = {}

    def fake_train(cfg, resume=False, show_progress=True):
        seen["log_left"] = (out / "log.jsonl").exists()
        return [{"epoch": 0, "best": True, "val": {"score": 0.25}}]

    monkeypatch.setattr(tr, "train", fake_train)
    r = invoke("train", "--data", tmp_path, "--out", out, "--overwrite")
    assert r.exit_code == 0, (r.output, r.exception)
    assert seen["log_left"] is False  # the old run's log is gone: no second epoch-0 record
    assert f"{out / 'best.pt'} (epoch 0, val score 0.2500)" in r.output and str(out / "last.pt") in r.output


def test_dash_o_is_an_output_file_everywhere():
    """``-o`` is always ``--output`` (a file); folders are ``--out`` without a short name."""
    for cmd in COMMANDS:
        r = invoke(*cmd, "--help")
        assert r.exit_code == 0, (cmd, r.output)
        for ln in r.output.splitlines():
            if re.match(r"\s+-o,", ln):
                assert ln.split()[1].rstrip(",") == "--output", (cmd, ln)
                assert "DIRECTORY" not in ln, (cmd, ln)
            if re.match(r"\s+--out\b", ln):
                assert "DIRECTORY" in ln, (cmd, ln)


def test_export_keeps_its_long_names():
    r = invoke("export", "--help")
    assert "-o, --output, --out FILE" in r.output


def test_grasp_check_times_have_two_decimals():
    from lyrn_runtime.sim.commands import _seconds

    assert _seconds(4.629999999999712) == "4.63 s" and _seconds(None) == "n/a"


def test_inspect_panel_lines_fit():
    import cv2

    from lyrn_train.inspect import render_sample
    from lyrn_train.presets import get_preset

    p = get_preset("tiny")
    s = {
        "image": np.zeros((p.input_size, p.input_size, 3), np.uint8), "grid": p.grid,
        "owner": np.full((p.grid, p.grid), -1), "ioc": np.zeros((p.grid, p.grid)),
        "q": np.array([-1.234, -2.345, -1.567, -3.141, 1.571, -0.123]), "followed": 0, "n_instances": 1,
        "V": np.array([0.0123]), "u": np.full((1, 6), -0.123),
    }
    img = render_sample(s, 4)
    panel = img[:, p.input_size * 4 :]
    assert panel.shape[1] == 260
    w = cv2.getTextSize("q[0:3] = [-1.23, -2.35, -1.57] rad", cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)[0][0]
    assert 8 + w < panel.shape[1]
    assert panel[:, -4:].max() <= 30  # nothing drawn up to the right edge


@pytest.mark.slow
def test_closed_loop_json_defaults_to_out_protocol(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["evaluate", "closed-loop", "--oracle", "--protocol", "table3", "--limit", "1"]
    r = CliRunner().invoke(cli.main, args)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "table3.json").is_file() and (tmp_path / "out" / "table3.md").is_file()
    assert "wrote out/table3.json" in r.output


def test_picture_commands_create_missing_output_folders(tmp_path):
    """A fresh clone has no out/: the tour's first command writes out/scene.png."""
    pytest.importorskip("pybullet")
    png = tmp_path / "out" / "scene.png"
    r = invoke("sim", "snapshot", "--mugs", "1", "-o", png)
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000 and not list(png.parent.glob(".*tmp*"))
    board = tmp_path / "print" / "board.png"
    r = invoke("calibrate", "board", "-o", board)
    assert r.exit_code == 0, r.output
    assert board.stat().st_size > 1000
    r = invoke("sim", "snapshot", "-o", tmp_path / "scene.unknown-ext")
    assert r.exit_code == 1 and "could not write" in r.output and "Traceback" not in r.output
    assert not list(tmp_path.glob("*scene*"))


def test_an_ioc_only_run_reports_the_figure_its_best_checkpoint_was_chosen_by(tmp_path):
    from lyrn_train.train import checkpoint_report

    rows = [{"epoch": 0, "best": True, "val": {"score": 0.25, "ioc_mae": 0.031}},
            {"epoch": 1, "best": False, "val": {"score": 0.25, "ioc_mae": 0.04}}]
    assert "(epoch 0, val IoC MAE 0.0310)" in checkpoint_report(tmp_path, rows, "ioc")
    assert "(epoch 0, val score 0.2500)" in checkpoint_report(tmp_path, rows)
