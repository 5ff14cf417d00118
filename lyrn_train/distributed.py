"""Data-parallel training with PyTorch DistributedDataParallel, launched by ``torchrun``.

What makes W ranks train like one process on the same global batch (the contract
``tests/train/test_distributed.py`` checks on the CPU with gloo):
- every rank draws the epoch's order and each global batch's augmentation from the same Generator and
  takes every W-th sample of the batch (``rank_rows``);
- batch norm normalises with the global batch's statistics (``GlobalBatchNorm2d``, an all-reduce of the
  per-channel sums, differentiable, on any backend; torch's ``SyncBatchNorm`` runs on GPUs only);
- the loss divides by the global batch's cell counts (``Dist.all_sum`` of ``loss.cell_counts``) and each
  rank back-propagates W times its part, so DDP's gradient average is the global batch's gradient.

Rank 0 evaluates, logs and saves; the checkpoint holds the bare network's state dict (the same keys as
a one-process run: ``GlobalBatchNorm2d`` is a ``BatchNorm2d``), so it loads the same way.
"""

from __future__ import annotations

import os

import torch
from torch import nn


class _AllSum(torch.autograd.Function):
    """Sum over the ranks; the gradient of each rank's input is the sum of the ranks' output gradients."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        import torch.distributed as dist

        x = x.clone()
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return _AllSum.apply(grad)


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training-mode statistics are those of the samples on all ranks: mean from
    the all-reduced sums, then the biased variance from the all-reduced squared deviations (two passes,
    as exact as one process's). Gradients flow through the all-reduces. Eval mode is plain batch norm
    on the running statistics, with no communication."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        xf = x.float()
        n = torch.tensor([float(x.shape[0] * x.shape[2] * x.shape[3])], device=x.device)
        s = torch.cat([xf.sum(dim=(0, 2, 3)), n])  # (C + 1,)
        s = _AllSum.apply(s)
        count = s[-1]
        mean = s[:-1] / count  # (C,)
        dev = xf - mean[None, :, None, None]
        var = _AllSum.apply((dev * dev).sum(dim=(0, 2, 3))) / count  # (C,) biased
        y = dev * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        if self.track_running_stats:
            self._update_running(mean.detach(), var.detach() * count / (count - 1).clamp(min=1.0))
        return y.to(x.dtype)

    @torch.no_grad()
    def _update_running(self, mean: torch.Tensor, var_unbiased: torch.Tensor) -> None:
        self.num_batches_tracked.add_(1)
        m = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
        self.running_mean.mul_(1 - m).add_(mean, alpha=m)
        self.running_var.mul_(1 - m).add_(var_unbiased, alpha=m)


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every ``BatchNorm2d`` under ``module`` by a ``GlobalBatchNorm2d`` holding the same
    parameter objects (an optimiser over ``module.parameters()`` built before still trains them; their
    ``requires_grad`` stays) and copies of its buffers (in place; returns ``module``)."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            g = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                  child.track_running_stats, device=child.running_mean.device)
            g.load_state_dict(child.state_dict())
            if child.affine:  # the same Parameter objects: an optimiser built before the swap keeps them
                g.weight, g.bias = child.weight, child.bias
            g.train(child.training)
            setattr(module, name, g)
        else:
            convert_batchnorm(child)
    return module


class Dist:
    """Rank, world size and device of this process (``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and
    ``LOCAL_RANK``; a plain start is rank 0 of 1) and the collectives training needs."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.device = torch.device(device)
        if self.world > 1:
            import torch.distributed as dist

            if self.device.type == "cuda":
                self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
                torch.cuda.set_device(self.device)
            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def rank_rows(self, n: int) -> slice:
        """This rank's rows of a global batch of ``n`` samples: every W-th from the rank's index."""
        return slice(self.rank, n, self.world)

    def wrap(self, step: nn.Module) -> nn.Module:
        """``step`` as this process trains it: itself alone, else its network's batch norms made global
        and the step wrapped in DistributedDataParallel."""
        if self.world == 1:
            return step
        from torch.nn.parallel import DistributedDataParallel as DDP

        convert_batchnorm(step)
        return DDP(step, device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        """The sum of ``t`` over the ranks (``t`` itself on one), not differentiated."""
        if self.world == 1:
            return t
        import torch.distributed as dist

        t = t.detach().clone()
        dist.all_reduce(t)
        return t

    def agree(self, flag: bool) -> bool:
        """Rank 0's decision, on every rank."""
        if self.world == 1:
            return flag
        import torch.distributed as dist

        t = torch.tensor([int(flag)], device=self.device)
        dist.broadcast(t, 0)
        return bool(t.item())

    def close(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()

