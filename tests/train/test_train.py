import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from lyrn_train.dataset import Augment, LyrnDataset
from lyrn_train.evaluate import offline_cmd, offline_metrics
from lyrn_train.loss import LossConfig, TrainStep, lyrn_loss
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset
from lyrn_train.train import (
    CheckpointError,
    TrainConfig,
    build_model,
    load_model,
    make_checkpoint,
    read_checkpoint,
    train,
    train_cmd,
)


@pytest.mark.parametrize("kinematic_head", [True, False])
def test_tiny_model_lowers_its_loss(tiny_data, kinematic_head):
    ds = LyrnDataset(tiny_data, "train")
    torch.manual_seed(0)
    model = LyrnNet(dataclasses.replace(get_preset("tiny"), kinematic_head=kinematic_head))
    step = TrainStep(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng, aug, losses = np.random.default_rng(0), Augment(), []
    for _ in range(60):
        batch = ds.batch(np.sort(rng.choice(len(ds), 16, replace=False)), augment=aug, rng=rng)
        total, _ = lyrn_loss(step(batch["image"], batch["q"], 0.05), batch, LossConfig(), 0.05)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


def _cfg(data, out, **kw):
    base = dict(preset="tiny", data=str(data), out=str(out), epochs=2, batch_size=8, threads=1)
    return TrainConfig(**{**base, **kw})


def test_resume_continues_step_count_schedule_and_weights(tiny_data, tmp_path):
    rows_a = train(_cfg(tiny_data, tmp_path / "a"), show_progress=False)
    train(_cfg(tiny_data, tmp_path / "b", epochs=1), show_progress=False)
    rows_b = train(_cfg(tiny_data, tmp_path / "b"), resume=True, show_progress=False)
    assert [r["epoch"] for r in rows_b] == [1]
    log_b = [json.loads(ln) for ln in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log_b] == [0, 1] and [r["step"] for r in log_b] == [4, 8]
    assert [r["delta"] for r in log_b] == pytest.approx([0.05, 0.048])
    assert rows_a[-1]["step"] == rows_b[-1]["step"] == 8
    ca = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    cb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    assert ca["epoch"] == cb["epoch"] == 1
    for k, v in ca["model"].items():
        assert torch.equal(v, cb["model"][k]), k
    assert rows_a[-1]["val"]["u_mae"] == pytest.approx(rows_b[-1]["val"]["u_mae"])


def test_checkpoint_contents_and_best(tiny_data, tmp_path):
    train(_cfg(tiny_data, tmp_path, epochs=1, lambda_diff=0.0), show_progress=False)
    model, ck = load_model(tmp_path / "best.pt")
    assert ck["config"]["preset"]["name"] == "tiny" and ck["config"]["train"]["lambda_diff"] == 0.0
    assert ck["config"]["loss"]["lambda_diff"] == 0.0 and ck["step"] == 4 and "torch" in ck["versions"]
    assert set(ck["optimizer"]) == {"state", "param_groups"}
    m = offline_metrics(model, LyrnDataset(tmp_path.parent / tiny_data.name, "val"))
    assert m["n_samples"] == 8 and 0 <= m["ioc_precision"] <= 1 and np.isfinite(m["diff_error"])


def test_time_budget_stops_after_one_epoch(tiny_data, tmp_path):
    rows = train(
        _cfg(tiny_data, tmp_path, epochs=5, max_minutes=1e-6, max_samples_per_epoch=8), show_progress=False
    )
    assert len(rows) == 1 and rows[0]["samples"] == 8


def test_config_validation_names_bound_and_value():
    with pytest.raises(ValueError, match="batch_size must be >= 2.*got 1"):
        TrainConfig(batch_size=1)
    with pytest.raises(ValueError, match="lr must be > 0, got -1"):
        TrainConfig(lr=-1)


def test_cli_train_then_evaluate(tiny_data, tmp_path):
    r = CliRunner().invoke(
        train_cmd,
        [
            "--preset",
            "tiny",
            "--data",
            str(tiny_data),
            "--out",
            str(tmp_path / "o"),
            "--epochs",
            "1",
            "--batch-size",
            "8",
            "--threads",
            "1",
            "--seed",
            "3",
        ],
    )
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(
        offline_cmd,
        [
            str(tmp_path / "o" / "last.pt"),
            "--data",
            str(tiny_data),
            "--json",
            str(tmp_path / "m.json"),
            "--threads",
            "1",
        ],
    )
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "m.json").read_text())
    assert {"V_mae", "V_mre", "u_mae", "u_mre", "diff_error", "ioc_precision", "ioc_recall"} <= set(m)
    r = CliRunner().invoke(
        train_cmd, ["--out", str(tmp_path / "o"), "--resume", "--epochs", "2", "--threads", "1"]
    )
    assert r.exit_code == 0, r.output
    assert torch.load(tmp_path / "o" / "last.pt", weights_only=True)["config"]["train"]["seed"] == 3


def test_init_starts_from_a_checkpoint_and_refuses_another_preset(tiny_data, tmp_path):
    train(_cfg(tiny_data, tmp_path / "a", epochs=1), show_progress=False)
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    fresh = build_model(_cfg(tiny_data, tmp_path / "b", seed=5))
    assert any(not torch.equal(v, fresh.state_dict()[k]) for k, v in ck["model"].items())
    init = build_model(_cfg(tiny_data, tmp_path / "b", seed=5, init=str(tmp_path / "a" / "last.pt")))
    for k, v in ck["model"].items():
        assert torch.equal(v, init.state_dict()[k]), k
    other = _cfg(tiny_data, tmp_path / "c", preset="edge", init=str(tmp_path / "a" / "last.pt"))
    with pytest.raises(CheckpointError, match="preset differs"):
        build_model(other)
    with pytest.raises(ValueError, match="not both"):
        TrainConfig(init="x.pt", pretrained="y.pth")


def test_cli_trains_on_two_folders_from_an_init(tiny_data, tmp_path, dataset_writer):
    dataset_writer(tmp_path / "extra", n=20, seed=7)
    train(_cfg(tiny_data, tmp_path / "a", epochs=1), show_progress=False)
    args = ["--preset", "tiny", "--data", str(tiny_data), "--data", str(tmp_path / "extra"),
            "--out", str(tmp_path / "ft"), "--epochs", "1", "--batch-size", "8", "--threads", "1",
            "--init", str(tmp_path / "a" / "last.pt"), "--lambda-hardneg", "0.8"]
    r = CliRunner().invoke(train_cmd, args)
    assert r.exit_code == 0, r.output
    ck = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)
    assert ck["config"]["train"]["lambda_hardneg"] == 0.8 and ck["config"]["loss"]["lambda_hardneg"] == 0.8
    assert ck["config"]["train"]["data"] == (str(tiny_data), str(tmp_path / "extra"))
    assert ck["config"]["train"]["init"] == str(tmp_path / "a" / "last.pt")
    assert [d["seed"] for d in ck["config"]["extra_datasets"]] == [7]
    row = json.loads((tmp_path / "ft" / "log.jsonl").read_text().splitlines()[0])
    assert row["samples"] == 32 + 16  # both training splits
    assert row["lambda_hardneg"] == 0.8 and row["train"]["hardneg"] >= 0.0


# ----------------------------------------------------------------------------- checkpoint loading
@pytest.fixture
def ckpt_file(tmp_path, tiny_data):
    """A real (untrained) tiny checkpoint as ``make_checkpoint`` builds it."""
    from lyrn_train.dataset import read_manifest
    from lyrn_train.network import save_checkpoint

    cfg = _cfg(tiny_data, tmp_path)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters())
    ck = make_checkpoint(model, opt, cfg, 0, 0, {}, float("inf"), read_manifest(tiny_data))
    save_checkpoint(tmp_path / "m.pt", ck)
    return tmp_path / "m.pt"


def test_checkpoint_round_trip(ckpt_file):
    model, ck = load_model(ckpt_file)
    assert ck["format"] == 1 and model.preset.name == "tiny" and not model.training


def test_truncated_checkpoint_is_named(ckpt_file):
    ckpt_file.write_bytes(ckpt_file.read_bytes()[: ckpt_file.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"checkpoint .*m\.pt cannot be loaded: not a zip archive: tr"):
        load_model(ckpt_file)


def test_garbage_checkpoint_is_named(tmp_path):
    (tmp_path / "g.pt").write_bytes(b"\x00garbage" * 64)
    with pytest.raises(CheckpointError, match=r"g\.pt cannot be loaded: not a zip archive"):
        read_checkpoint(tmp_path / "g.pt")
    with open(tmp_path / "z.pt", "wb") as f:
        np.savez(f, a=np.zeros(3))  # a zip archive, but not torch's
    with pytest.raises(CheckpointError, match=r"z\.pt cannot be loaded: torch cannot read it as a checkpo"):
        read_checkpoint(tmp_path / "z.pt")
    with pytest.raises(CheckpointError, match=r"checkpoint .*nothing\.pt does not exist"):
        read_checkpoint(tmp_path / "nothing.pt")


def test_foreign_or_newer_checkpoints_are_refused(ckpt_file, tmp_path):
    ck = torch.load(ckpt_file, weights_only=True)
    torch.save(ck["model"], tmp_path / "sd.pt")  # a bare state dict
    with pytest.raises(CheckpointError, match=r"sd\.pt is not a lyrn checkpoint"):
        load_model(tmp_path / "sd.pt")
    torch.save({**ck, "format": 99}, tmp_path / "new.pt")
    with pytest.raises(CheckpointError, match=r"new\.pt has format 99 .*reads formats 1 to 1"):
        load_model(tmp_path / "new.pt")
    weights = dict(ck["model"])
    weights.pop(next(iter(weights)))
    torch.save({**ck, "model": weights}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt .*does not fit this lyrn's 'tiny' network"):
        load_model(tmp_path / "other.pt")
    torch.save({**ck, "config": {**ck["config"], "preset": {"name": "tiny", "unknown_field": 1}}},
               tmp_path / "preset.pt")
    with pytest.raises(CheckpointError, match=r"preset\.pt .*its preset cannot be rebuilt"):
        load_model(tmp_path / "preset.pt")


def test_init_and_resume_name_a_bad_checkpoint(ckpt_file, tiny_data, tmp_path):
    ckpt_file.write_bytes(b"truncated")
    with pytest.raises(CheckpointError, match=r"m\.pt cannot be loaded"):
        build_model(_cfg(tiny_data, tmp_path / "x", init=str(ckpt_file)))
    r = CliRunner().invoke(train_cmd, ["--out", str(tmp_path / "empty"), "--resume"])
    assert isinstance(r.exception, CheckpointError) and "last.pt does not exist" in str(r.exception)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "last.pt").write_bytes(b"truncated")
    r = CliRunner().invoke(train_cmd, ["--out", str(tmp_path / "bad"), "--resume"])
    assert isinstance(r.exception, CheckpointError) and "last.pt cannot be loaded" in str(r.exception)


def test_export_names_a_bad_checkpoint(ckpt_file, tmp_path):
    from lyrn_train.export import export_checkpoint

    ckpt_file.write_bytes(ckpt_file.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"m\.pt cannot be loaded"):
        export_checkpoint(ckpt_file, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


def test_ioc_only_fine_tune_changes_the_ioc_branch_alone(tiny_data, tmp_path):
    """--trainable ioc: every weight and batch-norm statistic outside the IoC branch stays the init's
    bit for bit (V and u unchanged), the IoC branch learns."""
    train(_cfg(tiny_data, tmp_path / "a", epochs=1), show_progress=False)
    init = tmp_path / "a" / "last.pt"
    train(_cfg(tiny_data, tmp_path / "b", epochs=1, init=str(init), trainable="ioc", lambda_hardneg=0.8),
          show_progress=False)
    before = torch.load(init, weights_only=True)["model"]
    after = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert before.keys() == after.keys()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and changed <= {k for k in before if k.startswith("ioc_branch.")}
    with pytest.raises(ValueError, match="init"):
        _cfg(tiny_data, tmp_path / "c", trainable="ioc")
    with pytest.raises(ValueError, match="trainable"):
        _cfg(tiny_data, tmp_path / "c", trainable="heads", init=str(init))
    with pytest.raises(ValueError, match="init"):
        _cfg(tiny_data, tmp_path / "c", trainable="ioc", pretrained="resnet18.pth")
    assert _cfg(tiny_data, tmp_path / "c", trainable="ioc", init=str(init)).loss_config().lambda_diff == 0.0
    r = CliRunner().invoke(train_cmd, ["--out", str(tmp_path / "b"), "--resume", "--trainable", "all",
                                       "--epochs", "2"])
    assert r.exit_code == 2 and "trains 'ioc'" in r.output


def test_distill_starts_at_zero_from_its_own_teacher_and_is_validated(tiny_data, tmp_path):
    """A run whose teacher is its init starts with the teacher term at zero (the same function on the same
    augmented batch: the term measures drift, not a data error); it logs the term; the options go together."""
    train(_cfg(tiny_data, tmp_path / "a", epochs=1), show_progress=False)
    init = str(tmp_path / "a" / "last.pt")
    model = build_model(_cfg(tiny_data, tmp_path / "x", init=init)).eval()
    from lyrn_train.checkpoints import load_teacher
    from lyrn_train.loss import distill_terms

    teacher = load_teacher(init, model)
    assert not any(p.requires_grad for p in teacher.parameters())
    ds = LyrnDataset(tiny_data, "train")
    batch = ds.batch(np.arange(8), augment=Augment(), rng=np.random.default_rng(0))
    with torch.no_grad():
        _, V, u = model(batch["image"], batch["q"])
        _, V_t, u_t = teacher(batch["image"], batch["q"])
    d = distill_terms({"V": V, "u": u}, {"V": V_t, "u": u_t}, batch)
    assert float(d["distill_V"]) == 0.0 and float(d["distill_u"]) == 0.0
    rows = train(_cfg(tiny_data, tmp_path / "b", epochs=1, init=init, distill=init, lambda_distill=1.0,
                      lr=3e-3), show_progress=False)
    assert rows[0]["lambda_distill"] == 1.0
    assert rows[0]["train"]["distill_V"] > 0.0  # the run drifted from its teacher, and the log shows it
    for bad, msg in ((dict(distill=init), "go together"), (dict(lambda_distill=1.0), "go together"),
                     (dict(distill=init, lambda_distill=1.0, trainable="ioc"), "trainable")):
        with pytest.raises(ValueError, match=msg):
            _cfg(tiny_data, tmp_path / "c", init=init, **bad)
    args = ["--data", str(tiny_data), "--out", str(tmp_path / "d"), "--preset", "tiny",
            "--distill", str(tmp_path / "nope.pt"), "--lambda-distill", "1"]
    r = CliRunner().invoke(train_cmd, args)
    assert r.exit_code == 2 and "nope.pt" in r.output


def test_distill_teacher_is_pinned_across_a_resume_and_cli_errors_are_one_line(tiny_data, tmp_path):
    import shutil

    train(_cfg(tiny_data, tmp_path / "a", epochs=1), show_progress=False)
    teacher = tmp_path / "teacher.pt"
    shutil.copy(tmp_path / "a" / "last.pt", teacher)
    run = tmp_path / "b"
    train(_cfg(tiny_data, run, epochs=1, init=str(teacher), distill=str(teacher), lambda_distill=1.0),
          show_progress=False)
    pinned = torch.load(run / "last.pt", weights_only=True)["config"]["train"]["distill_sha256"]
    from lyrn_runtime.model_meta import file_sha256

    assert pinned == file_sha256(teacher)
    train(_cfg(tiny_data, tmp_path / "c", epochs=1), show_progress=False)
    shutil.copy(tmp_path / "c" / "last.pt", teacher)  # the teacher file changes under the run
    r = CliRunner().invoke(train_cmd, ["--out", str(run), "--resume", "--epochs", "2"])
    assert isinstance(r.exception, CheckpointError) and "teacher changed" in str(r.exception)
    r = CliRunner().invoke(train_cmd, ["--data", str(tiny_data), "--out", str(tmp_path / "d"), "--preset",
                                       "tiny", "--distill", str(teacher)])
    assert r.exit_code == 2 and "go together" in r.output and "Traceback" not in r.output
