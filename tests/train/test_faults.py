"""The fault-injection campaign: its plan, its monitor and counts, and closed-loop runs of injected faults
through the same Evaluator as Table III (the shipped model, short reaches)."""

from pathlib import Path

import numpy as np
import pytest

from lyrn_runtime.kinematics import QD_MAX, QDD_MAX
from lyrn_train.closed_loop import PROTOCOLS, trajectories
from lyrn_train.faults import (
    FAULTS,
    CampaignConfig,
    Fault,
    FaultInjection,
    Monitor,
    campaign_trajectories,
    markdown,
    outcome,
    summarize,
)

MODEL = Path(__file__).resolve().parents[2] / "exports" / "lyrn-edge.onnx"


def test_plan_cycles_fault_types_and_mug_counts_and_is_fixed():
    plan = campaign_trajectories(CampaignConfig(trajectories=2 * len(FAULTS) * 4))
    kinds = [f.kind for _, f in plan]
    assert kinds[: len(FAULTS)] == list(FAULTS) and kinds.count(FAULTS[0]) == 8
    counts = [tr.n_mugs for tr, _ in plan]
    assert sorted(set(counts)) == [1, 2, 3, 4]
    assert all(counts.count(n) == 2 * len(FAULTS) for n in (1, 2, 3, 4))
    assert plan == campaign_trajectories(CampaignConfig(trajectories=2 * len(FAULTS) * 4))
    seeds = {tr.scene_seed for tr, _ in plan}
    others = {t.scene_seed for name in PROTOCOLS for t in trajectories(PROTOCOLS[name])}
    assert len(seeds) == len(plan) and not seeds & others


def test_fault_draws_are_in_range():
    rng = np.random.default_rng(0)
    for kind in FAULTS:
        f = Fault.draw(kind, rng)
        assert 0.0 <= f.t_start <= 2.0 and 0 <= f.joint < 6
        if kind == "frame-drop-short":
            assert f.duration < 0.1  # under LoopConfig.frame_max_age: the loop rides through it
    with pytest.raises(ValueError, match="unknown fault"):
        Fault.draw("meteor", rng)


def test_monitor_counts_speed_and_acceleration_violations():
    m = Monitor()
    m.speedj(np.zeros(6))
    m.speedj(np.full(6, QDD_MAX[0] * 0.02))  # exactly the bound: fine
    m.speedj(np.full(6, QDD_MAX[0] * 0.02 * 2.5))  # a jump
    m.speedj(np.full(6, QD_MAX[0] + 0.1))  # over speed
    m.speedj([np.nan] * 6)
    m.speedstop()
    m.speedj(np.full(6, 0.2))  # from rest after a stop: within the bound
    assert (m.commands, m.over_speed, m.over_accel) == (6, 2, 1)


def _r(kind, success, status="stopped", reason="stale frame: none newer", **p):
    return {"index": 0, "n_mugs": 1, "success": success, "status": status, "reason": reason,
            "perturbation": {"fault": {"kind": kind}, "fired": True, **p}}


def test_outcomes_and_summary_counts():
    rs = [_r("q-nan", False, reason="q contains NaN"), _r("q-nan", True, "converged", ""),
          _r("latency", False, "converged", ""), _r("latency", False, over_accel=1),
          _r("latency", False, status="timeout", reason="")]
    assert [outcome(r) for r in rs] == ["safe stop", "success", "safe stop", "unsafe", "unsafe"]
    s = summarize(rs)
    assert s["per_fault"]["q-nan"]["successes"] == 1 and s["per_fault"]["latency"]["unsafe"] == 2
    assert s["overall"]["over_accel"] == 1 and s["overall"]["safe_stops"] == 2
    assert "| all | 5 | 5 | 1 |" in markdown(s, "t")


@pytest.mark.slow
@pytest.mark.skipif(not MODEL.is_file(), reason="needs the shipped model")
@pytest.mark.parametrize("kind,reason", [("protective-stop-reach", "speedJ refused"),
                                         ("q-out-of-range", "joint range"),
                                         ("frozen-fresh", "frozen camera"),
                                         ("frame-drop-long", "stale frame")])
def test_injected_faults_end_in_a_safe_stop(kind, reason):
    from lyrn_train.closed_loop import Evaluator, ProtocolConfig, Trajectory

    ev = Evaluator(str(MODEL), False, ProtocolConfig(max_time=3.0))
    tr = trajectories(PROTOCOLS["table3"])[0]
    fault = Fault(kind, t_start=0.4, duration=1.0, joint=1)
    r = ev.run(Trajectory(tr.index, tr.scene, tr.n_mugs, tr.scene_seed, tr.start),
               perturb=FaultInjection(fault, seed=0)).summary()
    p = r["perturbation"]
    assert r["status"] == "stopped" and reason in r["reason"], r["reason"]
    assert p["fired"] and p["commands"] > 0
    assert (p["over_speed"], p["over_accel"], p["table_contact"], p["false_grasp"], p["exception"]) == (
        0, 0, False, False, False)
    assert outcome(r) == "safe stop"
