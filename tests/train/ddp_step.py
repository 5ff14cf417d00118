"""One optimiser step of the tiny preset on a fixed global batch of 8 augmented samples, run alone or as
one rank of a ``torchrun`` world: ``ddp_step.py DATA OUT [LYRN ARGS...]`` writes rank 0's loss terms and
the gradient it applied (DDP's average) to ``OUT/step-<world>.npz``, then runs ``lyrn LYRN ARGS`` in the
same world (one launch for both). ``tests/train/test_distributed.py`` compares them with one process."""

import sys

import numpy as np
import torch

from lyrn_train.dataset import Augment, LyrnDataset
from lyrn_train.distributed import Dist
from lyrn_train.loss import LossConfig, TrainStep
from lyrn_train.train import TrainConfig, _step, build_model


def global_step(data: str, out: str) -> Dist:
    torch.set_num_threads(1)
    cfg = TrainConfig(data=data, out=out, preset="tiny", batch_size=8, seed=3, threads=1)
    dist = Dist("cpu")
    model = build_model(cfg)
    step = dist.wrap(TrainStep(model))
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    ds = LyrnDataset(data, "train", preset=model.preset)
    aug, idx, rows = Augment(), np.arange(8), dist.rank_rows(8)
    draw = aug.draw(np.random.default_rng(0), 8, ds.input_size).take(rows)
    terms = _step(step, opt, ds.batch(idx[rows], augment=aug, draw=draw), LossConfig(), 0.05, dist)
    if dist.main:
        grad = torch.cat([p.grad.flatten() for p in model.parameters()]).numpy()
        np.savez(f"{out}/step-{dist.world}.npz", grad=grad, **{k: float(v) for k, v in terms.items()})
    return dist


if __name__ == "__main__":
    from lyrn_runtime.cli import main

    dist = global_step(sys.argv[1], sys.argv[2])
    if len(sys.argv) > 3:
        main(sys.argv[3:], standalone_mode=False)  # its Dist joins this world and closes it
    else:
        dist.close()
