"""A sample without a mug (all IoC 0, owner -1, V/u NaN) loads, and training on it teaches only absence:
finite loss, no V/u gradient from it, an IoC gradient towards 0."""

import numpy as np
import torch

from lyrn_train.dataset import LyrnDataset
from lyrn_train.loss import LossConfig, TrainStep, lyrn_loss
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset


def _with_empty_sample(folder, dataset_writer, empty=(0,)):
    d = dataset_writer(folder, n=8, shard_size=8)
    for i in empty:
        d["n_instances"][i], d["followed"][i] = 0, -1
        d["ioc"][i], d["owner"][i] = 0.0, -1
        d["V"][i], d["u"][i], d["T_base_goal"][i] = np.nan, np.nan, np.nan
    np.savez(folder / "shard-00000.npz", **d)
    return LyrnDataset(folder, "train")


def _loss_and_outputs(ds, idx, lambda_diff=0.1):
    torch.manual_seed(0)
    batch = ds.batch(np.asarray(idx))
    model = LyrnNet(get_preset("tiny"))
    delta = 0.01
    out = TrainStep(model)(batch["image"], batch["q"], delta, cells=batch["ioc"] > 0)
    for k in ("ioc", "V", "u"):
        out[k].retain_grad()
    total, terms = lyrn_loss(out, batch, LossConfig(lambda_diff=lambda_diff), delta)
    total.backward()
    return model, batch, out, total, terms


def test_training_on_an_empty_sample_gives_finite_loss_and_no_V_u_gradient_from_it(tmp_path, dataset_writer):
    ds = _with_empty_sample(tmp_path / "d", dataset_writer)
    model, batch, out, total, terms = _loss_and_outputs(ds, [0, 1])
    assert float(batch["ioc"][0].sum()) == 0.0 and float(batch["V_cell"][0].abs().sum()) == 0.0
    assert float(batch["u_cell"][0].abs().sum()) == 0.0 and float(batch["ioc"][1].sum()) > 0
    assert torch.isfinite(total) and all(torch.isfinite(v) for v in terms.values())
    assert float(out["V"].grad[0].abs().max()) == 0.0 and float(out["u"].grad[0].abs().max()) == 0.0
    assert float(out["V"].grad[1].abs().max()) > 0.0 and float(out["u"].grad[1].abs().max()) > 0.0
    assert float(out["ioc"].grad[0].abs().max()) > 0.0  # its cells learn IoC 0 (the no-object term)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_a_batch_of_empty_samples_only_is_finite(tmp_path, dataset_writer):
    ds = _with_empty_sample(tmp_path / "d", dataset_writer, empty=(0, 1))
    _, _, out, total, terms = _loss_and_outputs(ds, [0, 1])
    assert torch.isfinite(total) and float(terms["V"]) == 0.0 and float(terms["u"]) == 0.0
    assert float(terms["diff"]) == 0.0 and float(terms["noobj"]) > 0.0
    assert float(out["V"].grad.abs().max()) == 0.0 and float(out["u"].grad.abs().max()) == 0.0
