"""The LyRN training loss: ``L = L_reg (eq. 4) + L_diff (eq. 6)``.

Batch tensors (``lyrn_train.dataset``): ``ioc`` (B, S, S) target IoC, ``V_cell`` (B, S, S) and
``u_cell`` (B, S, S, 6) the cLf value and control of each cell's ``owner`` instance, ``JtQJ`` (B, 6, 6),
``q`` (B, 6). Object cells are ``ioc > 0``; all sums run over the whole batch and are divided by the
batch's object-cell (or no-object-cell) count. A data-parallel rank holds part of a global batch and
divides by the global batch's counts (``counts``), so the ranks' losses add up to the global batch's.

- ``L_reg = 1/N_obj sum_obj (lambda_V |V - V^| + lambda_u/6 sum_j |u_j - u^_j| + lambda_obj |C - C^|)
  + lambda_noobj / N_noobj sum_noobj |C - C^|``.
- ``L_hardneg = lambda_hardneg / N_obj sum_noobj max(0, C^ - m)`` (not in the paper; off by default):
  no-object cells predicted above the margin ``m`` (0.3, half the runtime's 0.6 threshold) weigh as much
  as object cells. In eq. 4 the no-object mean runs over some 20 times more cells than the object mean,
  at a tenth of the weight, so a dozen false-positive cells on a look-alike cost ~1e-4 of a loss near 0.1:
  two epochs with a tenth of the scenes empty left the IoC head firing on mug-less scenes.
- ``L_distill = lambda_distill / N_obj sum_obj (lambda_V |V - V_T| + lambda_u/6 sum_j |u_j - u_Tj|)`` (not in
  the paper; off by default): V and u pulled towards a frozen teacher's (``V_T``, ``u_T``) on the same
  augmented image, so a fine-tune that trains the trunk for the IoC (look-alikes, empty scenes) keeps the
  teacher's control field. Full fine-tunes on robust data lost the near-goal precision within two epochs
  (edge-robust2, edge-full1 in docs/experiments.md: dev camera-error 92.5 -> 82.5 %).
- ``L_diff = lambda_diff / (6 N_obj) sum_obj sum_i |e_i^T JtQJ u^ + (V^(q + d e_i) - V^(q)) / d|``:
  the Siamese pass of paper Fig. 2: the head re-evaluated at the six perturbed joint vectors on the SAME
  image features (one batched head call of 6B rows); gradients flow through both branches.
- ``delta_schedule(epoch)``: d = 0.05 rad, minus 0.002 rad per epoch, floor 0.003 rad (paper IV-C).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

DELTA_START = 0.05  # rad, perturbation at epoch 0
DELTA_STEP = 0.002  # rad, decrease per epoch
DELTA_MIN = 0.003  # rad, floor (also the perturbation of the offline differential-error metric)


def delta_schedule(epoch: int) -> float:
    """Joint perturbation d (rad) used by L_diff during epoch ``epoch`` (0-based)."""
    return max(DELTA_MIN, DELTA_START - DELTA_STEP * int(epoch))


@dataclass(frozen=True)
class LossConfig:
    """Weights of eq. 4 and eq. 6 (paper IV-C). ``lambda_diff = 0`` is the vanilla-regression baseline
    and skips the Siamese pass."""

    lambda_V: float = 0.2
    lambda_u: float = 1.0  # divided by 6 in the loss (mean over the joints)
    lambda_obj: float = 0.8
    lambda_noobj: float = 0.08
    lambda_diff: float = 0.1
    lambda_hardneg: float = 0.0  # the hard-negative term (module docstring); 0: the paper's eq. 4
    hardneg_margin: float = 0.3  # IoC above which a no-object cell counts as a hard negative
    lambda_distill: float = 0.0  # the teacher term (module docstring); 0: none

    def __post_init__(self):
        for name in ("lambda_V", "lambda_u", "lambda_obj", "lambda_noobj", "lambda_diff", "lambda_hardneg",
                     "lambda_distill"):
            v = getattr(self, name)
            if not (v >= 0.0 and v < float("inf")):
                raise ValueError(f"LossConfig.{name} must be finite and >= 0, got {v}")
        if not (0.0 <= self.hardneg_margin < 1.0):
            raise ValueError(f"LossConfig.hardneg_margin must be in [0, 1), got {self.hardneg_margin}")


def perturbed_q(q: torch.Tensor, delta: float) -> torch.Tensor:
    """(B, 6) -> (6 * B, 6): row ``i * B + b`` is ``q_b + delta e_i``."""
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    return (q[None] + delta * eye[:, None, :]).reshape(-1, 6)


def siamese_values(
    model, emb: torch.Tensor, q: torch.Tensor, delta: float, cells: torch.Tensor | None = None
):
    """V^ at ``q + delta e_i`` on the same embedding: (B, H, S, S), (B, 6) -> (B, S, S, 6).

    ``cells`` (B, S, S) bool: evaluate only there (zeros elsewhere). The head is pointwise (1x1 convs, q
    tiled per sample), so running it on the gathered cells equals running it on the whole grid; with the
    object cells (~15 % of the grid) this makes the Siamese pass several times cheaper.
    """
    B, H, S, _ = emb.shape
    if cells is None:
        cells = torch.ones(B, S, S, dtype=torch.bool, device=emb.device)
    b, y, x = cells.nonzero(as_tuple=True)  # N object cells
    n = b.numel()
    e = emb.permute(0, 2, 3, 1)[b, y, x][:, :, None, None]  # (N, H, 1, 1)
    _, V6, _ = model.head_embedded(e.repeat(6, 1, 1, 1), perturbed_q(q[b], delta), with_u=False)  # (6N, 1, 1)
    out = emb.new_zeros(B, S, S, 6)
    out[b, y, x] = V6.reshape(6, n).T  # (N, 6)
    return out


class TrainStep(nn.Module):
    """The training-time forward: both Siamese branches in one ``forward`` so DistributedDataParallel
    sees every parameter use. Returns ``{"ioc", "V", "u"[, "V_perturbed"]}``; ``V_perturbed`` (B, S, S, 6)
    is computed where ``cells`` is true (pass the loss's object cells, ``batch["ioc"] > 0``), all cells
    when ``cells`` is None.

    ``autocast_dtype`` (e.g. ``torch.bfloat16``): the image path (backbone, FPN, the embedding) runs under
    autocast in that type; the head, both Siamese branches and the loss stay float32. Both branches share
    the embedding, so its rounding cancels in ``V^(q + d e_i) - V^(q)``; a bfloat16 head does not: on the
    shipped edge model at d = 3 mrad the finite difference is off by 60 % of its size with the whole
    forward in bfloat16 and by 0.9 % with the image path only (``benchmarks/precision_check.py``)."""

    def __init__(self, model, autocast_dtype: torch.dtype | None = None, ioc_only: bool = False):
        super().__init__()
        self.model = model
        self.autocast_dtype = autocast_dtype
        self.ioc_only = ioc_only  # an IoC-only fine-tune: only ``{"ioc"}``, where the head allows it

    def forward(self, image, q, delta: float | None = None, cells: torch.Tensor | None = None) -> dict:
        if self.ioc_only and self.model.preset.ioc_head != "linear":
            if self.autocast_dtype is None:
                return {"ioc": self.model.ioc_only(image)}
            with torch.autocast(image.device.type, dtype=self.autocast_dtype):
                return {"ioc": self.model.ioc_only(image).float()}
        if self.autocast_dtype is None:
            emb, ioc_t = self.model.image_path(image)  # (B, H, S, S), (B, S, S) or None
        else:
            with torch.autocast(image.device.type, dtype=self.autocast_dtype):
                emb, ioc_t = self.model.image_path(image)
            emb, ioc_t = emb.float(), None if ioc_t is None else ioc_t.float()
        ioc, V, u = self.model.head_embedded(emb, q, ioc=ioc_t)
        out = {"ioc": ioc, "V": V, "u": u}
        if delta is not None:
            out["V_perturbed"] = siamese_values(self.model, emb, q, delta, cells)
        return out


def differential_residuals(u_hat, V_hat, V_perturbed, JtQJ, delta: float) -> torch.Tensor:
    """Eq. 6 residuals (B, S, S, 6): ``(JtQJ u^)_i + (V^(q + d e_i) - V^(q)) / d``."""
    Ju = torch.einsum("bij,bxyj->bxyi", JtQJ, u_hat)  # (B, S, S, 6)
    return Ju + (V_perturbed - V_hat[..., None]) / delta


def cell_counts(batch: dict) -> torch.Tensor:
    """(2,) float: the batch's object-cell and no-object-cell counts."""
    obj = (batch["ioc"] > 0).float()
    return torch.stack([obj.sum(), (1.0 - obj).sum()])


def reg_terms(
    out: dict,
    batch: dict,
    counts: torch.Tensor | None = None,
    hardneg_margin: float = LossConfig.hardneg_margin,
) -> dict:
    """Unweighted per-term means of eq. 4 and of the hard-negative term (tensors); ``counts`` (2,)
    divide the sums (default: this batch's ``cell_counts``). An ``out`` without ``V`` (an IoC-only
    ``TrainStep``) gives the IoC terms only."""
    obj = (batch["ioc"] > 0).to(out["ioc"].dtype)  # (B, S, S)
    noobj = 1.0 - obj
    n_obj, n_noobj = (cell_counts(batch) if counts is None else counts).to(obj.dtype).clamp(min=1.0)
    c_err = (batch["ioc"] - out["ioc"]).abs()
    terms = {}
    if "V" in out:
        terms["V"] = (obj * (batch["V_cell"] - out["V"]).abs()).sum() / n_obj
        terms["u"] = (obj[..., None] * (batch["u_cell"] - out["u"]).abs()).sum() / (6.0 * n_obj)
    terms["obj"] = (obj * c_err).sum() / n_obj
    terms["noobj"] = (noobj * c_err).sum() / n_noobj
    terms["hardneg"] = (noobj * (out["ioc"] - hardneg_margin).clamp(min=0.0)).sum() / n_obj
    return terms


def diff_term(out: dict, batch: dict, delta: float, counts: torch.Tensor | None = None) -> torch.Tensor:
    """Mean |eq. 6 residual| over object cells and the 6 joints (without lambda_diff)."""
    obj = (batch["ioc"] > 0).to(out["V"].dtype)
    n_obj = (obj.sum() if counts is None else counts[0].to(obj.dtype)).clamp(min=1.0)
    r = differential_residuals(out["u"], out["V"], out["V_perturbed"], batch["JtQJ"], delta)
    return (obj[..., None] * r.abs()).sum() / (6.0 * n_obj)


def distill_terms(out: dict, teacher: dict, batch: dict, counts: torch.Tensor | None = None) -> dict:
    """Unweighted means of |V - V_T| and |u - u_T| (over the 6 joints) on the object cells (``batch["ioc"]
    > 0``); ``teacher``: the frozen teacher's ``{"V": (B, S, S), "u": (B, S, S, 6)}`` on the same batch."""
    obj = (batch["ioc"] > 0).to(out["V"].dtype)
    n_obj = (obj.sum() if counts is None else counts[0].to(obj.dtype)).clamp(min=1.0)
    return {
        "distill_V": (obj * (teacher["V"] - out["V"]).abs()).sum() / n_obj,
        "distill_u": (obj[..., None] * (teacher["u"] - out["u"]).abs()).sum() / (6.0 * n_obj),
    }


def lyrn_loss(
    out: dict,
    batch: dict,
    cfg: LossConfig = LossConfig(),
    delta: float | None = None,
    counts: torch.Tensor | None = None,
    teacher: dict | None = None,
):
    """(total, terms): ``terms`` holds the unweighted ``V, u, obj, noobj, hardneg, diff`` (and with a
    teacher ``distill_V, distill_u``) means and the weighted ``reg`` and ``total`` (all detached). ``out``
    comes from ``TrainStep``; ``V_perturbed`` (and ``delta``) are needed only when ``cfg.lambda_diff > 0``,
    ``teacher`` (``distill_terms``) only when ``cfg.lambda_distill > 0``. ``counts``: see ``reg_terms``."""
    t = reg_terms(out, batch, counts, cfg.hardneg_margin)
    reg = cfg.lambda_obj * t["obj"] + cfg.lambda_noobj * t["noobj"]
    if "V" in t:  # the paper's order of the sum
        reg = (cfg.lambda_V * t["V"] + cfg.lambda_u * t["u"] + cfg.lambda_obj * t["obj"]
               + cfg.lambda_noobj * t["noobj"])
    if cfg.lambda_hardneg > 0:
        reg = reg + cfg.lambda_hardneg * t["hardneg"]
    if cfg.lambda_distill > 0:
        if teacher is None:
            raise ValueError("lambda_distill > 0 needs the teacher's outputs (teacher={'V': ..., 'u': ...})")
        t.update(distill_terms(out, teacher, batch, counts))
        reg = reg + cfg.lambda_distill * (cfg.lambda_V * t["distill_V"] + cfg.lambda_u * t["distill_u"])
    total = reg
    if cfg.lambda_diff > 0:
        if delta is None or "V_perturbed" not in out:
            raise ValueError(
                "lambda_diff > 0 needs the Siamese outputs: call TrainStep(model)(image, q, delta)"
            )
        t["diff"] = diff_term(out, batch, delta, counts)
        total = reg + cfg.lambda_diff * t["diff"]
    t["reg"], t["total"] = reg, total
    return total, {k: v.detach() for k, v in t.items()}
