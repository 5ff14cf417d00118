"""A trainable ``LyrnNet`` from an exported ONNX file, so a shipped model can be fine-tuned without its
checkpoint.

The exporter folds each batch norm into the convolution before it (the backbone's and the FPN's fuse
conv appear as anonymous ``onnx::Conv_*`` initialisers, weight and bias) and keeps every other parameter
under its PyTorch name (a ``Linear`` that became a ``MatMul`` is stored transposed). Import reverses it:
named tensors are copied, a folded (weight, bias) pair goes to the next unused conv of the same shape in
the network's registration order, with its batch norm set to the identity plus the folded bias. The
result is checked against onnxruntime on random inputs (``export.parity``), so a mismatch is an error,
never a silently different network.

``recalibrate_batchnorm`` then moves each batch norm's running statistics to those of its input on real
data while keeping the network's function in eval mode unchanged: fine-tuning in train mode normalises
by batch statistics, which an identity batch norm would not survive.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from lyrn_train.network import LyrnNet
from lyrn_train.presets import IOC_HEAD_KEY, get_preset


class OnnxImportError(Exception):
    """The ONNX file cannot become this lyrn's network (not a lyrn model, another preset or layout)."""


def _conv_bn_pairs(model: nn.Module) -> list[tuple[str, nn.Conv2d, nn.BatchNorm2d]]:
    """Every (conv, the batch norm right after it) of ``model``, in registration order."""
    mods = list(model.named_modules())
    pairs = []
    for (name, m), (_, nxt) in zip(mods, mods[1:], strict=False):
        if isinstance(m, nn.Conv2d) and isinstance(nxt, nn.BatchNorm2d) and m.bias is None:
            pairs.append((name, m, nxt))
    return pairs


def _folded_pairs(graph) -> list[tuple[np.ndarray, np.ndarray]]:
    """(weight, bias) of the graph's Conv nodes whose weights are anonymous (folded batch norms), in
    graph order."""
    from onnx import numpy_helper

    init = {i.name: i for i in graph.initializer}
    out = []
    for node in graph.node:
        if node.op_type != "Conv" or len(node.input) < 3:
            continue
        w, b = node.input[1], node.input[2]
        if w.startswith("onnx::") and w in init and b in init:
            out.append((numpy_helper.to_array(init[w]), numpy_helper.to_array(init[b])))
    return out


def model_from_onnx(path: str | os.PathLike, check: bool = True) -> LyrnNet:
    """The ``LyrnNet`` (eval mode) whose export is ``path``; raises ``OnnxImportError``."""
    import onnx
    from onnx import numpy_helper

    try:
        proto = onnx.load(str(path))
    except Exception as e:
        raise OnnxImportError(f"{path}: not a readable ONNX file ({type(e).__name__}: {e})") from None
    meta = {p.key: p.value for p in proto.metadata_props}
    if "lyrn.preset" not in meta:
        raise OnnxImportError(f"{path}: no lyrn.preset in its metadata (not exported by 'lyrn export')")
    try:
        preset = replace(get_preset(meta["lyrn.preset"]), ioc_head=meta.get(IOC_HEAD_KEY, "linear"))
        model = LyrnNet(preset)
    except Exception as e:
        raise OnnxImportError(f"{path}: preset {meta['lyrn.preset']!r} is unknown here ({e})") from None
    sd = model.state_dict()
    named = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer if i.name in sd}
    new = {}
    for k, v in named.items():
        if tuple(v.shape) != tuple(sd[k].shape):
            raise OnnxImportError(f"{path}: {k} has shape {v.shape}, this network's {tuple(sd[k].shape)}")
        new[k] = torch.from_numpy(v.copy())
    # Linear weights exported as MatMul (stored transposed, anonymous names)
    matmuls = [numpy_helper.to_array(i) for i in proto.graph.initializer
               if i.name.startswith("onnx::MatMul")]
    linears = [(n, m) for n, m in model.named_modules() if isinstance(m, nn.Linear)
               and f"{n}.weight" not in named]
    for n, m in linears:
        hit = next((i for i, a in enumerate(matmuls) if a.shape == tuple(m.weight.shape[::-1])), None)
        if hit is None:
            raise OnnxImportError(f"{path}: no MatMul initialiser for {n}.weight {tuple(m.weight.shape)}")
        new[f"{n}.weight"] = torch.from_numpy(matmuls.pop(hit).T.copy())
    folded = _folded_pairs(proto.graph)
    used = [False] * len(folded)
    for name, conv, bn in _conv_bn_pairs(model):
        hit = next((i for i, (w, _) in enumerate(folded)
                    if not used[i] and w.shape == tuple(conv.weight.shape)), None)
        if hit is None:
            raise OnnxImportError(f"{path}: no folded conv for {name} {tuple(conv.weight.shape)}")
        used[hit] = True
        w, b = folded[hit]
        bn_name = next(n for n, m in model.named_modules() if m is bn)
        new[f"{name}.weight"] = torch.from_numpy(w.copy())
        c = w.shape[0]
        # eval-mode identity: (x - 0) / sqrt(1 + eps - eps) * 1 + b
        new[f"{bn_name}.running_mean"] = torch.zeros(c)
        new[f"{bn_name}.running_var"] = torch.full((c,), 1.0 - bn.eps)
        new[f"{bn_name}.weight"] = torch.ones(c)
        new[f"{bn_name}.bias"] = torch.from_numpy(b.copy())
    if not all(used):
        raise OnnxImportError(f"{path}: {used.count(False)} folded convolutions have no place here")
    missing = [k for k in sd if k not in new and not k.endswith("num_batches_tracked")]
    if missing:
        raise OnnxImportError(f"{path}: parameters not found in the file: {missing[:5]}")
    for k in sd:
        if k.endswith("num_batches_tracked"):
            new[k] = sd[k]
    model.load_state_dict({k: v.to(sd[k].dtype) for k, v in new.items()})
    model.eval()
    if check:
        from lyrn_train.export import PARITY_TOL, parity

        diffs = parity(model, proto.SerializeToString(), model.preset)
        worst = max(diffs.values())
        if not np.isfinite(worst) or worst >= PARITY_TOL:
            raise OnnxImportError(f"{path}: the imported network differs from the file ({diffs})")
    return model


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, batches: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Set each batch norm's running mean and variance to its input's over ``batches`` of
    ``(image, q)`` while keeping the eval-mode function: with ``a = w / sqrt(rv + eps)`` and
    ``c = b - a rm`` (the affine map it applies now), the new ``w = a sqrt(v + eps)``, ``b = c + a m``.
    Returns the number of samples seen."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    acc = {id(m): [0.0, 0.0, 0] for m in bns}

    def hook(mod, inp, _out):
        x = inp[0].detach().double()
        a = acc[id(mod)]
        a[0] = a[0] + x.sum(dim=(0, 2, 3))
        a[1] = a[1] + (x * x).sum(dim=(0, 2, 3))
        a[2] += x.numel() // x.shape[1]

    handles = [m.register_forward_hook(hook) for m in bns]
    was_training = model.training
    model.eval()
    n = 0
    try:
        for image, q in batches:
            model(image, q)
            n += int(image.shape[0])
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    if n == 0:
        raise ValueError("recalibrate_batchnorm needs at least one batch")
    for m in bns:
        s, ss, cnt = acc[id(m)]
        mean = s / cnt
        var = (ss / cnt - mean * mean).clamp_min(0.0)
        rm, rv = m.running_mean.double(), m.running_var.double()
        a = m.weight.double() / torch.sqrt(rv + m.eps)
        c = m.bias.double() - a * rm
        m.running_mean.copy_(mean.to(m.running_mean.dtype))
        m.running_var.copy_(var.to(m.running_var.dtype))
        m.weight.copy_((a * torch.sqrt(var + m.eps)).to(m.weight.dtype))
        m.bias.copy_((c + a * mean).to(m.bias.dtype))
    return n
