"""Data-parallel training (lyrn_train.distributed): 2 gloo ranks under torchrun follow one process's loss
curve on the same global batches, and their checkpoint loads like any other."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lyrn_train.dataset import LyrnDataset
from lyrn_train.distributed import GlobalBatchNorm2d, convert_batchnorm
from lyrn_train.evaluate import offline_metrics
from lyrn_train.loss import TrainStep
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset
from lyrn_train.train import TrainConfig, load_model, read_checkpoint, train

pytestmark = pytest.mark.skipif(not torch.distributed.is_available(), reason="torch without distributed")

ARGS = dict(preset="tiny", epochs=2, batch_size=8, lr_step_epochs=1, seed=3, threads=1)
#: Measured, 2 gloo ranks against 1 process (this CPU): one step's loss terms agree to 2e-6 relative and
#: its gradient to 1.8e-4 (relative norm). The gradient differs by more than rounding because the L1 terms'
#: signs flip on residuals within rounding of zero; Adam then moves such near-zero-gradient weights by
#: +-lr, so the curves drift apart slowly: epoch means 6e-4 relative after 4 steps, 2.5e-3 after 12.
STEP_TOL, GRAD_TOL, CURVE_TOL, WEIGHT_TOL = 1e-5, 2e-3, 1e-2, 2e-2
HERE = Path(__file__).resolve().parent


def _torchrun(*args, nproc=2):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", *args]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


def _train_args(data, out):
    args = ["train", "--data", str(data), "--out", str(out)]
    for k, v in ARGS.items():
        args += [f"--{'lr-step' if k == 'lr_step_epochs' else k.replace('_', '-')}", str(v)]
    return args


def _rows(out):
    return [json.loads(ln) for ln in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tiny_data, tmp_path_factory):
    base = tmp_path_factory.mktemp("ddp")
    one = train(TrainConfig(data=str(tiny_data), out=str(base / "one"), **ARGS), show_progress=False)
    from ddp_step import global_step

    global_step(str(tiny_data), str(base))
    _torchrun(str(HERE / "ddp_step.py"), str(tiny_data), str(base), *_train_args(tiny_data, base / "two"))
    return one, _rows(base / "two"), base


def test_two_ranks_take_one_process_step_on_a_global_batch(runs):
    base = runs[2]
    one, two = np.load(base / "step-1.npz"), np.load(base / "step-2.npz")
    for k in ("total", "V", "u", "obj", "noobj", "diff"):
        assert float(two[k]) == pytest.approx(float(one[k]), rel=STEP_TOL), k
    g1, g2 = one["grad"], two["grad"]
    assert np.linalg.norm(g2 - g1) / np.linalg.norm(g1) < GRAD_TOL


def test_two_ranks_follow_one_process_loss_curve(runs):
    one, two, _ = runs
    assert [r["epoch"] for r in two] == [r["epoch"] for r in one] == [0, 1]
    assert [r["ranks"] for r in two] == [2, 2] and [r["ranks"] for r in one] == [1, 1]
    for a, b in zip(one, two, strict=True):
        assert a["step"] == b["step"] and a["samples"] == b["samples"]
        for k in ("total", "V", "u", "obj", "noobj", "diff"):
            assert b["train"][k] == pytest.approx(a["train"][k], rel=CURVE_TOL), (a["epoch"], k)
        for k in ("V_mae", "u_mae", "diff_error", "score"):
            assert b["val"][k] == pytest.approx(a["val"][k], rel=CURVE_TOL), (a["epoch"], k)


def test_checkpoints_of_one_and_two_ranks_load_the_same_way(runs):
    _, _, base = runs
    m1, c1 = load_model(base / "one" / "last.pt")
    m2, c2 = load_model(base / "two" / "last.pt")
    assert type(m2.backbone.bn1) is torch.nn.BatchNorm2d
    s1, s2 = m1.state_dict(), m2.state_dict()
    assert list(s1) == list(s2)
    w1, w2 = (torch.cat([s[k].double().flatten() for k in s if s[k].is_floating_point()]) for s in (s1, s2))
    assert float((w2 - w1).norm() / w1.norm()) < WEIGHT_TOL
    assert read_checkpoint(base / "two" / "last.pt")["config"]["train"] == c2["config"]["train"]
    assert c2["epoch"] == c1["epoch"] == 1


def test_global_batchnorm_in_one_process_is_batchnorm():
    torch.manual_seed(0)
    bn = torch.nn.BatchNorm2d(4)
    g = convert_batchnorm(torch.nn.Sequential(bn))[0]
    assert isinstance(g, GlobalBatchNorm2d)
    ref = torch.nn.BatchNorm2d(4)
    x = torch.randn(5, 4, 3, 3) * 3 + 2
    store = torch.distributed.HashStore()
    torch.distributed.init_process_group("gloo", store=store, rank=0, world_size=1)
    try:
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        ya, yb = g(xa), ref(xb)
        (ya * torch.arange(36.0).view(1, 4, 3, 3)).sum().backward()
        (yb * torch.arange(36.0).view(1, 4, 3, 3)).sum().backward()
    finally:
        torch.distributed.destroy_process_group()
    assert torch.allclose(ya, yb, atol=1e-5) and torch.allclose(xa.grad, xb.grad, atol=1e-5)
    assert torch.allclose(g.running_mean, ref.running_mean) and torch.allclose(g.running_var, ref.running_var)


def test_converted_batchnorm_keeps_the_parameters_an_optimiser_holds():
    """The swap happens after the optimiser is built (train_loop): its weight and bias must be the same
    objects, so they are still trained, and a frozen one stays frozen."""
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4))
    net[1].bias.requires_grad_(False)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    before = [id(p) for p in net.parameters()]
    convert_batchnorm(net)
    assert isinstance(net[1], GlobalBatchNorm2d) and [id(p) for p in net.parameters()] == before
    assert {id(p) for g in opt.param_groups for p in g["params"]} == set(before)
    assert net[1].weight.requires_grad and not net[1].bias.requires_grad


def test_bf16_image_path_keeps_the_head_and_the_difference_in_float32(tiny_data):
    ds = LyrnDataset(tiny_data, "train")
    torch.manual_seed(0)
    model = LyrnNet(get_preset("tiny"))
    b = ds.batch(np.arange(8))
    out = TrainStep(model, torch.bfloat16)(b["image"], b["q"], 0.003, b["ioc"] > 0)
    assert all(out[k].dtype == torch.float32 for k in ("ioc", "V", "u", "V_perturbed"))
    ref = TrainStep(model)(b["image"], b["q"], 0.003, b["ioc"] > 0)
    assert float((out["V"] - ref["V"]).abs().max().detach()) < 0.05
    m = offline_metrics(model, LyrnDataset(tiny_data, "val"), batch_size=8)
    assert np.isfinite(m["score"])
    assert TrainConfig(data="d", out="o", precision="auto").autocast_dtype(torch.device("cpu")) is None
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(data="d", out="o", precision="fp16")
