import numpy as np
import pytest
import torch

from lyrn_runtime.lyapunov import differential_residual, jtqj
from lyrn_train.loss import LossConfig, TrainStep, delta_schedule, lyrn_loss, perturbed_q
from lyrn_train.network import LyrnNet
from lyrn_train.presets import get_preset


def hand_batch(seed=0):
    """B = 2, S = 2: three object cells, five empty ones."""
    r = np.random.default_rng(seed)
    ioc = np.array([[[0.9, 0.0], [0.3, 0.0]], [[0.0, 0.0], [0.0, 1.0]]], np.float32)
    q = r.uniform(-1, 1, (2, 6)).astype(np.float32)
    batch = {
        "ioc": ioc,
        "V_cell": r.uniform(0, 1, (2, 2, 2)).astype(np.float32),
        "u_cell": r.uniform(-1, 1, (2, 2, 2, 6)).astype(np.float32),
        "q": q,
        "JtQJ": np.stack([jtqj(qi) for qi in q]).astype(np.float32),
    }
    batch["V_cell"][ioc == 0] = 0
    batch["u_cell"][ioc == 0] = 0
    out = {
        "ioc": r.uniform(0, 1, (2, 2, 2)).astype(np.float32),
        "V": r.uniform(0, 1, (2, 2, 2)).astype(np.float32),
        "u": r.uniform(-1, 1, (2, 2, 2, 6)).astype(np.float32),
        "V_perturbed": r.uniform(0, 1, (2, 2, 2, 6)).astype(np.float32),
    }
    return out, batch


def test_loss_equals_hand_computation():
    out, batch = hand_batch()
    delta = 0.04
    total, terms = lyrn_loss(
        {k: torch.tensor(v) for k, v in out.items()},
        {k: torch.tensor(v) for k, v in batch.items()},
        LossConfig(),
        delta,
    )
    # by hand, cell by cell (loops, no vectorisation)
    obj_sum, noobj_sum, diff_sum, n_obj, n_noobj = 0.0, 0.0, 0.0, 0, 0
    for b in range(2):
        for y in range(2):
            for x in range(2):
                C, C_hat = batch["ioc"][b, y, x], out["ioc"][b, y, x]
                if C > 0:
                    n_obj += 1
                    obj_sum += 0.2 * abs(batch["V_cell"][b, y, x] - out["V"][b, y, x])
                    obj_sum += (
                        1.0
                        / 6
                        * sum(abs(batch["u_cell"][b, y, x, j] - out["u"][b, y, x, j]) for j in range(6))
                    )
                    obj_sum += 0.8 * abs(C - C_hat)
                    for i in range(6):
                        Ju = sum(batch["JtQJ"][b, i, j] * out["u"][b, y, x, j] for j in range(6))
                        diff_sum += abs(Ju + (out["V_perturbed"][b, y, x, i] - out["V"][b, y, x]) / delta)
                else:
                    n_noobj += 1
                    noobj_sum += abs(C - C_hat)
    expected = obj_sum / n_obj + 0.08 * noobj_sum / n_noobj + 0.1 * diff_sum / (6 * n_obj)
    assert (n_obj, n_noobj) == (3, 5)
    assert float(total) == pytest.approx(expected, rel=1e-5)
    assert float(terms["diff"]) == pytest.approx(diff_sum / (6 * n_obj), rel=1e-5)


def test_vanilla_baseline_skips_diff():
    out, batch = hand_batch()
    out.pop("V_perturbed")
    total, terms = lyrn_loss(
        {k: torch.tensor(v) for k, v in out.items()},
        {k: torch.tensor(v) for k, v in batch.items()},
        LossConfig(lambda_diff=0.0),
    )
    assert "diff" not in terms and float(total) == pytest.approx(float(terms["reg"]))


def test_diff_matches_numpy_reference_through_the_siamese_head():
    p = get_preset("tiny")
    torch.manual_seed(0)
    model = LyrnNet(p).eval()
    x, q = torch.rand(2, 3, 64, 64), torch.rand(2, 6) - 0.5
    d = 0.02
    with torch.no_grad():
        out = TrainStep(model)(x, q, d)
        f = model.features(x)
        for i in range(6):  # the batched Siamese pass = the head at q + d e_i on the same features
            _, Vi, _ = model.head(f, q + d * torch.eye(6)[i])
            assert torch.allclose(out["V_perturbed"][..., i], Vi, atol=1e-6)
    JtQJ = np.stack([jtqj(qi) for qi in q.numpy().astype(float)])
    ioc = torch.zeros(2, p.grid, p.grid)
    ioc[0, 1, 2], ioc[1, 5, 5], ioc[1, 0, 7] = 0.5, 1.0, 0.1
    batch = {
        "ioc": ioc,
        "V_cell": torch.zeros(2, 8, 8),
        "u_cell": torch.zeros(2, 8, 8, 6),
        "JtQJ": torch.tensor(JtQJ, dtype=torch.float32),
    }
    _, terms = lyrn_loss(out, batch, LossConfig(), d)
    ref = [
        differential_residual(
            JtQJ[b],
            out["u"][b, y, x].double().numpy(),
            float(out["V"][b, y, x]),
            out["V_perturbed"][b, y, x].double().numpy(),
            np.full(6, d),
        )
        for b, y, x in [(0, 1, 2), (1, 5, 5), (1, 0, 7)]
    ]
    assert float(terms["diff"]) == pytest.approx(np.mean(np.abs(ref)), rel=1e-4)


def test_gradients_reach_backbone_through_both_branches():
    p = get_preset("tiny")
    torch.manual_seed(0)
    model = LyrnNet(p)
    out = TrainStep(model)(torch.rand(2, 3, 64, 64), torch.rand(2, 6), 0.05)
    w = model.backbone.conv1.weight
    for key in ("V", "V_perturbed"):  # the unperturbed and the perturbed branch
        (g,) = torch.autograd.grad(out[key].sum(), w, retain_graph=True)
        assert torch.isfinite(g).all() and float(g.abs().sum()) > 0, key
    # and the differential term alone reaches the backbone through both
    ioc = torch.zeros(2, 8, 8)
    ioc[:, 2:5, 2:5] = 1.0
    batch = {
        "ioc": ioc,
        "V_cell": torch.zeros(2, 8, 8),
        "u_cell": torch.zeros(2, 8, 8, 6),
        "JtQJ": torch.eye(6).repeat(2, 1, 1),
    }
    cfg = LossConfig(lambda_V=0, lambda_u=0, lambda_obj=0, lambda_noobj=0, lambda_diff=1.0)
    total, _ = lyrn_loss(out, batch, cfg, 0.05)
    (g_full,) = torch.autograd.grad(total, w, retain_graph=True)
    detached = dict(out, V_perturbed=out["V_perturbed"].detach())
    (g_main,) = torch.autograd.grad(lyrn_loss(detached, batch, cfg, 0.05)[0], w)
    assert float(g_full.abs().sum()) > 0 and not torch.allclose(g_full, g_main)


def test_perturbed_q_layout():
    q = torch.arange(12.0).reshape(2, 6)
    pq = perturbed_q(q, 0.1).reshape(6, 2, 6)
    for i in range(6):
        assert torch.allclose(pq[i] - q, 0.1 * torch.eye(6)[i].expand(2, 6))


def test_delta_schedule():
    assert delta_schedule(0) == pytest.approx(0.05)
    assert delta_schedule(1) == pytest.approx(0.048)
    assert delta_schedule(23) == pytest.approx(0.004)
    assert delta_schedule(24) == pytest.approx(0.003) and delta_schedule(100) == pytest.approx(0.003)


def test_loss_config_validates():
    with pytest.raises(ValueError, match="lambda_diff"):
        LossConfig(lambda_diff=-1)


def test_siamese_on_object_cells_only_equals_full_grid():
    p = get_preset("tiny")
    torch.manual_seed(1)
    model = LyrnNet(p).eval()
    x, q = torch.rand(2, 3, 64, 64), torch.rand(2, 6)
    ioc = torch.zeros(2, 8, 8)
    ioc[0, 1:3, 2:5], ioc[1, 6, 0] = 0.7, 0.2
    batch = {
        "ioc": ioc,
        "V_cell": torch.zeros(2, 8, 8),
        "u_cell": torch.zeros(2, 8, 8, 6),
        "JtQJ": torch.rand(2, 6, 6),
    }
    with torch.no_grad():
        full = TrainStep(model)(x, q, 0.03)
        part = TrainStep(model)(x, q, 0.03, ioc > 0)
    m = ioc > 0
    assert torch.allclose(full["V_perturbed"][m], part["V_perturbed"][m], atol=1e-6)
    assert float(part["V_perturbed"][~m].abs().sum()) == 0.0
    lf = lyrn_loss(full, batch, LossConfig(), 0.03)[1]["diff"]
    lp = lyrn_loss(part, batch, LossConfig(), 0.03)[1]["diff"]
    assert float(lf) == pytest.approx(float(lp), rel=1e-6)


def test_hard_negative_term_equals_hand_computation_and_is_off_by_default():
    out, batch = hand_batch(3)
    t_out = {k: torch.tensor(v) for k, v in out.items()}
    t_batch = {k: torch.tensor(v) for k, v in batch.items()}
    margin, lam = 0.3, 0.8
    hard, n_obj = 0.0, 0
    for b in range(2):
        for y in range(2):
            for x in range(2):
                if batch["ioc"][b, y, x] > 0:
                    n_obj += 1
                else:
                    hard += max(0.0, float(out["ioc"][b, y, x]) - margin)
    assert hard > 0  # the draw holds no-object cells above the margin
    paper, t0 = lyrn_loss(t_out, t_batch, LossConfig(lambda_diff=0.0))
    cfg = LossConfig(lambda_diff=0.0, lambda_hardneg=lam, hardneg_margin=margin)
    with_hn, t1 = lyrn_loss(t_out, t_batch, cfg)
    assert float(t1["hardneg"]) == pytest.approx(hard / n_obj, rel=1e-6)
    assert float(with_hn - paper) == pytest.approx(lam * hard / n_obj, rel=1e-5)
    assert LossConfig().lambda_hardneg == 0.0 and float(t0["total"]) == pytest.approx(float(t0["reg"]))


def test_hard_negative_gradient_reaches_only_no_object_cells_above_the_margin():
    out, batch = hand_batch(3)
    ioc = torch.tensor(out["ioc"], requires_grad=True)
    t_out = {k: torch.tensor(v) for k, v in out.items()} | {"ioc": ioc}
    t_batch = {k: torch.tensor(v) for k, v in batch.items()}
    _, terms = lyrn_loss(t_out, t_batch, LossConfig(lambda_diff=0.0, lambda_hardneg=1.0))
    reg = lyrn_loss(t_out, t_batch, LossConfig(lambda_diff=0.0, lambda_hardneg=1.0))[0]
    base = lyrn_loss(t_out, t_batch, LossConfig(lambda_diff=0.0))[0]
    (g,) = torch.autograd.grad(reg - base, ioc)
    hard = (t_batch["ioc"] == 0) & (ioc.detach() > 0.3)
    assert bool((g[hard] > 0).all()) and float(g[~hard].abs().max()) == 0.0
    assert float(terms["hardneg"]) > 0


@pytest.mark.parametrize(
    "bad", [dict(lambda_hardneg=-1.0), dict(hardneg_margin=1.0), dict(hardneg_margin=-0.1)]
)
def test_hard_negative_options_are_validated(bad):
    with pytest.raises(ValueError, match="hardneg"):
        LossConfig(**bad)


def test_distill_term_equals_hand_computation_and_needs_a_teacher():
    out, batch = hand_batch(4)
    t_out = {k: torch.tensor(v) for k, v in out.items()}
    t_batch = {k: torch.tensor(v) for k, v in batch.items()}
    rng = np.random.default_rng(5)
    teacher = {"V": t_out["V"] + torch.tensor(rng.normal(0, 0.1, out["V"].shape)),
               "u": t_out["u"] + torch.tensor(rng.normal(0, 0.1, out["u"].shape))}
    obj = batch["ioc"] > 0
    want_V = np.abs(teacher["V"].numpy() - out["V"])[obj].mean()
    want_u = np.abs(teacher["u"].numpy() - out["u"])[obj].mean()  # mean over the cells and 6 joints
    base = lyrn_loss(t_out, t_batch, LossConfig(lambda_diff=0.0))[0]
    cfg = LossConfig(lambda_diff=0.0, lambda_distill=2.0)
    total, terms = lyrn_loss(t_out, t_batch, cfg, teacher=teacher)
    assert float(terms["distill_V"]) == pytest.approx(want_V, rel=1e-6)
    assert float(terms["distill_u"]) == pytest.approx(want_u, rel=1e-6)
    want = 2.0 * (cfg.lambda_V * want_V + cfg.lambda_u * want_u)
    assert float(total - base) == pytest.approx(want, rel=1e-5)
    same = lyrn_loss(t_out, t_batch, cfg, teacher={"V": t_out["V"], "u": t_out["u"]})[1]
    assert float(same["distill_V"]) == 0.0 and float(same["distill_u"]) == 0.0
    with pytest.raises(ValueError, match="teacher"):
        lyrn_loss(t_out, t_batch, cfg)
    with pytest.raises(ValueError, match="lambda_distill"):
        LossConfig(lambda_distill=-1.0)
