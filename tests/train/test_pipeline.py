"""lyrn pipeline: recipes parse into the model card's command lines, the tiny recipe runs end to end, a
rerun skips what is made, an interrupted stage resumes, and an edited stage is refused in its old folder."""

import json
import re
import shutil
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

pytest.importorskip("pybullet")

from lyrn_runtime.cli import main  # noqa: E402
from lyrn_train.pipeline import (  # noqa: E402
    RecipeError,
    RunSettings,
    parse_recipe,
    plan,
    run_pipeline,
)

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _commands(recipe, out="runs/x", **settings):
    rows = plan(parse_recipe(RECIPES / recipe), out, RunSettings(**settings))
    return {r["stage"]: r["command"] for r in rows}


def test_edge_recipe_is_the_model_cards_command_list():
    c = _commands("edge.toml", "runs/edge")
    assert c["data"] == ("lyrn datagen --preset edge --scenes 4000 --samples-per-scene 5 --seed 0 "
                         "--workers 2 --out runs/edge/data")
    assert c["edge-r0"] == ("lyrn train --preset edge --data runs/edge/data --epochs 10 --lr-step 7 "
                            "--lambda-diff 0.1 --seed 0 --threads 2 --out runs/edge/edge-r0")
    assert [s for s in c if s.startswith("dagger-")] == ["dagger-1", "dagger-2", "dagger-3", "dagger-4",
                                                         "dagger-r1", "dagger-r2", "dagger-int8",
                                                         "dagger-t3a", "dagger-t3b", "dagger-t4a"]
    assert "--max-time 12 --mugs 1 4 --move-prob 1.0 --seed 3" in c["dagger-4"]
    assert ("--epochs 3 --lr 0.0003 --lr-step 2 --lambda-diff 0.1 --seed 0 --data runs/edge/data "
            "--data runs/edge/dagger-1 --data runs/edge/dagger-2 --data runs/edge/dagger-3 "
            "--data runs/edge/dagger-4 --init runs/edge/edge-dagger3/best.pt") in c["edge-dagger4"]
    assert c["edge-dagger4-onnx"].startswith("lyrn export --int8 --calib-data runs/edge/data")
    # the IoC head (edge-iocconv1, the shipped file) trained alone over edge-dagger4's export
    assert c["edge-iocconv1"] == (
        "lyrn train --preset edge --init runs/edge/edge-dagger4-onnx/model.onnx --trainable ioc "
        "--ioc-head conv --lambda-hardneg 0.8 --lr 0.001 --lr-step 2 --epochs 2 --data runs/edge/robust "
        "--data runs/edge/robust-neg --data runs/edge/dagger-r1 --data runs/edge/dagger-r2 "
        "--data runs/edge/edge-d --seed 0 --threads 2 --out runs/edge/edge-iocconv1")
    assert c["dagger-r2"].startswith("lyrn dagger --model runs/edge/edge-robust2-onnx/model.onnx "
                                     "--profile robust --empty-fraction 0.2 --lookalike-prob 0.8 --scenes 70")
    assert c["edge-iocconv1-onnx"].endswith("runs/edge/edge-iocconv1/best.pt")
    # the tower IoC head (edge-tower5, the shipped file) trained alone over edge-iocconv1 in three stages
    assert c["edge-tower3"] == (
        "lyrn train --preset edge --init runs/edge/edge-iocconv1-onnx/model.onnx --trainable ioc "
        "--ioc-head tower --lambda-hardneg 0.8 --lr 0.001 --lr-step 6 --epochs 8 --max-samples-per-epoch "
        "20000 --data runs/edge/la3-fixedcam --data runs/edge/robust-t3 --data runs/edge/edge-f --seed 0 "
        "--threads 2 --out runs/edge/edge-tower3")
    assert "--lookalike-exclude tube --lookalike-exclude cylinder" in c["la3-fixedcam"]
    assert "--camera-perturb-deg 0 --camera-perturb-cm 0" in c["la3-fixedcam"]
    assert c["dagger-t3a"].startswith("lyrn dagger --model runs/edge/edge-tower3-onnx/model.onnx "
                                      "--scenes 100")
    assert "--mugs 1 2 --move-prob 0.5 --min-dq 0 --seed 22" in c["dagger-t4a"]
    assert "--model runs/edge/edge-tower4-onnx/model.onnx" in c["dagger-t4a"]
    assert "--near-miss-prob 0.6" in c["near-miss"]
    assert "--init runs/edge/edge-tower4/best.pt" in c["edge-tower5"] and "--epochs 3" in c["edge-tower5"]
    assert c["edge-tower5"].count("--data ") == 8 and "--data runs/edge/dagger-int8" in c["edge-tower5"]
    assert c["lyrn-edge"].endswith("runs/edge/edge-tower5/best.pt")
    assert "--model runs/edge/lyrn-edge/model.onnx" in c["table3"] and "lyrn-edge/model.onnx" in c["bench"]
    assert c["oracle-table3"].startswith("lyrn evaluate closed-loop --oracle --protocol table3 --workers 2")
    assert c["lyrn-edge-int8"] == (
        "lyrn quantize --calib-data runs/edge/dagger-int8 --samples 256 --reduce-range --calibrate "
        "percentile --keep-float /conv1/Conv --threads 2 --output "
        "runs/edge/lyrn-edge-int8/model-int8.onnx --json runs/edge/lyrn-edge-int8/quantize.json "
        "runs/edge/lyrn-edge/model.onnx")
    assert "--model runs/edge/edge-iocconv1-onnx/model.onnx" in c["dagger-int8"]
    assert "--model runs/edge/lyrn-edge-int8/model-int8.onnx" in c["table3-int8"]
    names = list(c)
    i = names.index("table1")
    assert names[i : i + 7] == ["table1", "table3", "dynamic", "table3-int8", "dynamic-int8", "oracle-table3",
                                "bench"]
    # the vanilla twin: each training stage is its edge stage with --lambda-diff 0 and the vanilla inits,
    # on the same data and DAgger states
    twins = {"edge-r0": "vanilla-r0", **{f"edge-dagger{k}": f"vanilla-dagger{k}" for k in range(1, 5)},
             "edge-iocconv1": "vanilla-iocconv1",
             **{f"edge-tower{k}": f"vanilla-tower{k}" for k in (3, 4, 5)}}
    for w, v in twins.items():
        want = re.sub(r"runs/edge/edge-(r0|dagger\d|iocconv1|tower\d)\b", r"runs/edge/vanilla-\1", c[w])
        want = want.replace("--lambda-diff 0.1", "--lambda-diff 0.0")
        assert c[v] == want and ("--lambda-diff 0.0" in c[v] or "--trainable ioc" in c[v])
    assert c["lyrn-edge-vanilla"].endswith("runs/edge/vanilla-tower5/best.pt")
    assert "--model runs/edge/lyrn-edge-vanilla/model.onnx --protocol table3" in c["vanilla-table3"]
    assert not parse_recipe(RECIPES / "edge.toml").requires_gpu


def test_pbvs_recipe_is_the_pose_cards_command_list():
    c = _commands("pbvs.toml", "runs/pbvs")
    assert c["pose-data"] == ("lyrn datagen --scenes 5800 --samples-per-scene 5 --mugs 1 --pose-labels "
                              "--seed 3000 --workers 2 --out runs/pbvs/pose-data")
    assert c["pose"] == ("lyrn pose train --epochs 3 --init exports/lyrn-edge.onnx --threads 2 "
                         "--out runs/pbvs/pose runs/pbvs/pose-data")
    assert c["pose-onnx"].endswith("--output runs/pbvs/pose-onnx/model.onnx runs/pbvs/pose/best.pt")
    assert "--model runs/pbvs/pose-onnx/model.onnx --data runs/pbvs/pose-test" in c["pose-eval"]
    assert [s for s in c if s.endswith("-40")] == ["empty-40", "lookalikes-40", "camera-error-40"]


def test_paper_recipe_needs_a_gpu_and_the_executor_reaches_every_parallel_stage(tmp_path):
    paper = parse_recipe(RECIPES / "paper.toml")
    assert paper.requires_gpu and paper.defaults["device"] == "cuda"
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(RecipeError, match="needs a GPU"):
            run_pipeline(paper, tmp_path)
        assert not any(tmp_path.iterdir())
    c = _commands("paper.toml", executor="ray", address="auto", workers=64, device="cpu")
    for stage in ("data", "dagger-1", "table3"):
        assert "--workers 64 --executor ray --address auto" in c[stage], stage
    assert "--device cpu" in c["paper-r0"] and "--executor" not in c["paper-r0"]


def _recipe(tmp_path, body, head='[recipe]\nname = "t"\n'):
    p = tmp_path / "r.toml"
    p.write_text(head + body)
    return p


@pytest.mark.parametrize("body, message", [
    ('[[stage]]\nname = "a"\nrun = "datagen"\nscenez = 3\n', "no option 'scenez'"),
    ('[[stage]]\nname = "a"\nrun = "datagen"\nout = "x"\n', "where the pipeline writes"),
    ('[[stage]]\nname = "a"\nrun = "dance"\n', "the pipeline runs"),
    ('[[stage]]\nname = "a"\nrun = "train"\ndata = ["@b"]\n', "'@b' names no earlier stage"),
    ('[[stage]]\nname = "a"\nrun = "datagen"\n[[stage]]\nname = "a"\nrun = "datagen"\n', "comes earlier"),
    ('[[stage]]\nname = "a"\nrun = "train"\nuse = "ft"\n', "use = 'ft'"),
    ('[defaults]\nepochs = 3\n[[stage]]\nname = "a"\nrun = "datagen"\n', "execution settings"),
    ('[stages]\n', "unknown table"),
])
def test_recipe_errors_name_the_stage_and_the_key(tmp_path, body, message):
    with pytest.raises(RecipeError, match=message):
        parse_recipe(_recipe(tmp_path, body))


def _run(recipe, out, *extra):
    r = CliRunner().invoke(main, ["pipeline", str(recipe), "--out", str(out), *extra])
    assert r.exit_code == 0, r.output + repr(r.exception)
    return json.loads((Path(out) / "pipeline.json").read_text())


def test_tiny_recipe_runs_skips_resumes_and_refuses_an_edited_stage(tmp_path):
    recipe = tmp_path / "tiny.toml"
    shutil.copy(RECIPES / "tiny.toml", recipe)
    out = tmp_path / "run"
    first = _run(recipe, out)
    assert first["complete"] and [s["status"] for s in first["stages"]] == ["ran"] * 9
    for s in first["stages"]:
        rec = json.loads((out / s["stage"] / "stage.json").read_text())
        assert rec["complete"] and rec["digest"] == s["digest"] and rec["command"].startswith("lyrn ")
        (attempt,) = rec["attempts"]
        assert attempt["complete"] and attempt["seconds"] == rec["seconds"] == s["seconds"] > 0
        assert rec["cpu_s"] == attempt["cpu_s"] == s["cpu_s"] > 0
    assert (out / "r1-onnx" / "model.onnx").is_file() and (out / "faults" / "result.md").is_file()
    int8 = next(s for s in first["stages"] if s["stage"] == "r1-int8")
    assert (out / "r1-int8" / "model-int8.onnx").is_file() and set(int8["result"]) == {"ioc", "V", "u"}
    assert first["stages"][0]["result"]["samples"] == 20

    again = _run(recipe, out)
    assert [s["status"] for s in again["stages"]] == ["skipped"] * 9
    assert [s["digest"] for s in again["stages"]] == [s["digest"] for s in first["stages"]]

    # an interrupted fine-tune resumes from its last.pt; the stages after it are still current
    rec_path = out / "r1" / "stage.json"
    rec = json.loads(rec_path.read_text())
    killed = {**rec["attempts"][0], "seconds": 7.0, "cpu_s": None, "complete": False}
    rec_path.write_text(json.dumps({**rec, "complete": False, "attempts": [killed]}))
    resumed = _run(recipe, out)
    assert [s["status"] for s in resumed["stages"]].count("ran") == 1
    rec2 = json.loads(rec_path.read_text())
    assert rec2["argv"][:2] == ["train", "--resume"]
    # the killed attempt's wall time is kept and added; its CPU time is unknown, so the stage's is too
    assert [a["complete"] for a in rec2["attempts"]] == [False, True]
    assert rec2["seconds"] == pytest.approx(7.0 + rec2["attempts"][1]["seconds"])
    assert rec2["cpu_s"] is None and rec2["attempts"][1]["cpu_s"] > 0

    # an edited stage does not overwrite the folder of its old config
    recipe.write_text(recipe.read_text().replace("max-time = 0.5", "max-time = 0.6"))
    r = CliRunner().invoke(main, ["pipeline", str(recipe), "--out", str(out)])
    assert r.exit_code == 1 and "holds another config of stage 'faults'" in r.output
    part = _run(recipe, tmp_path / "part", "--until", "data")
    assert [s["status"] for s in part["stages"]] == ["ran"] and not part["complete"]


def test_a_killed_stage_keeps_its_wall_time_and_the_next_attempt_adds_to_it(tmp_path, monkeypatch):
    from lyrn_runtime import cli
    from lyrn_train import stage_runner

    recipe = parse_recipe(RECIPES / "tiny.toml")
    stage, out = recipe.stage("data"), tmp_path / "run"
    rec_path = out / "data" / "stage.json"
    monkeypatch.setattr(stage_runner, "HEARTBEAT_S", 0.05)
    seen = []

    def killed(args, prog_name, standalone_mode):
        time.sleep(0.4)
        seen.append(json.loads(rec_path.read_text())["seconds"])  # what a kill now would leave
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.main, "main", killed)
    with pytest.raises(KeyboardInterrupt):
        stage_runner.run_stage(stage, recipe, out, RunSettings(), {})
    first = json.loads(rec_path.read_text())
    assert 0.1 < seen[0] <= first["seconds"] and not first["complete"]
    assert first["attempts"][0]["cpu_s"] is not None  # interrupted, not killed: the finally block ran

    monkeypatch.setattr(cli.main, "main", lambda args, prog_name, standalone_mode: time.sleep(0.1))
    row = stage_runner.run_stage(stage, recipe, out, RunSettings(), {})
    rec = json.loads(rec_path.read_text())
    assert row["status"] == "ran" and rec["complete"] and len(rec["attempts"]) == 2
    assert rec["started"] == first["started"]
    assert rec["seconds"] == pytest.approx(sum(a["seconds"] for a in rec["attempts"]))
    assert rec["seconds"] >= 0.5
    assert rec["cpu_s"] == pytest.approx(sum(a["cpu_s"] for a in rec["attempts"]))
