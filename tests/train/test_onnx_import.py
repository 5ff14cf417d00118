"""Fine-tuning from an exported model: ONNX -> LyrnNet, batch-norm recalibration, ``--init x.onnx``."""

import numpy as np
import pytest
import torch

from lyrn_train.dataset import LyrnDataset
from lyrn_train.export import export_checkpoint
from lyrn_train.onnx_import import OnnxImportError, model_from_onnx, recalibrate_batchnorm
from lyrn_train.train import CheckpointError, TrainConfig, build_model, train


def _cfg(data, out, **kw):
    base = dict(preset="tiny", data=str(data), out=str(out), epochs=1, batch_size=8, threads=1)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def exported(tiny_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx_import")
    torch.set_num_threads(1)
    train(_cfg(tiny_data, d / "run"), show_progress=False)
    export_checkpoint(d / "run" / "last.pt", d / "m.onnx")
    return d


def _outputs(model, ds):
    b = ds.batch(np.arange(6))
    with torch.no_grad():
        return [t.numpy() for t in model.eval()(b["image"], b["q"])]


def test_import_reproduces_the_trained_network(exported, tiny_data):
    ref = build_model(_cfg(tiny_data, exported / "x", init=str(exported / "run" / "last.pt")))
    got = model_from_onnx(exported / "m.onnx")
    ds = LyrnDataset(tiny_data, "val")
    for a, b in zip(_outputs(ref, ds), _outputs(got, ds), strict=True):
        np.testing.assert_allclose(a, b, atol=2e-5)
    # the folded batch norms start as identities; the other tensors are the checkpoint's own
    sd, ck = got.state_dict(), ref.state_dict()
    assert torch.equal(sd["ioc_branch.weight"], ck["ioc_branch.weight"])
    assert torch.all(sd["backbone.bn1.running_mean"] == 0)


def test_recalibration_moves_the_statistics_not_the_function(exported, tiny_data):
    model = model_from_onnx(exported / "m.onnx")
    ds = LyrnDataset(tiny_data, "train")
    before = _outputs(model, ds)
    batch = ds.batch(np.arange(16))
    n = recalibrate_batchnorm(model, [(batch["image"], batch["q"])])
    assert n == 16
    for a, b in zip(before, _outputs(model, ds), strict=True):
        np.testing.assert_allclose(a, b, atol=2e-4, rtol=1e-4)
    assert float(model.backbone.bn1.running_var.mean()) != pytest.approx(1.0, abs=1e-3)
    # train mode normalises by the batch's statistics: on the calibration batch they are the running ones
    with torch.no_grad():
        y_eval = [t.numpy() for t in model.eval()(batch["image"], batch["q"])]
        y_train = [t.numpy() for t in model.train()(batch["image"], batch["q"])]
    for a, b in zip(y_eval, y_train, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="at least one batch"):
        recalibrate_batchnorm(model, [])


def test_training_starts_from_an_onnx_file(exported, tiny_data, tmp_path):
    rows = train(_cfg(tiny_data, tmp_path / "ft", init=str(exported / "m.onnx")), show_progress=False)
    assert len(rows) == 1 and np.isfinite(rows[0]["train"]["total"])
    ck = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)
    assert ck["config"]["train"]["init"] == str(exported / "m.onnx")


def test_bad_onnx_inits_are_named(exported, tiny_data, tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="not a readable ONNX"):
        build_model(_cfg(tiny_data, tmp_path / "o", init=str(junk)))
    with pytest.raises(CheckpointError, match="'tiny' model, not 'edge'"):
        build_model(_cfg(tiny_data, tmp_path / "o", preset="edge", init=str(exported / "m.onnx")))
    with pytest.raises(OnnxImportError):
        model_from_onnx(junk)
