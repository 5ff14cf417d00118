"""Closed-loop evaluation is deterministic: the same model, protocol and trajectories give the same
per-trajectory outcomes with 1 or 2 workers, in any order, and under an artificial CPU load."""

import multiprocessing as mp
from dataclasses import replace
from pathlib import Path

import pytest

from lyrn_train.closed_loop import PROTOCOLS, evaluate_closed_loop

MODEL = Path(__file__).resolve().parents[2] / "exports" / "lyrn-edge.onnx"
KEYS = ("index", "success", "status", "reason", "time_s", "frames", "pos_error_m", "target_switches")


def _burn(stop):
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2**31


def _outcomes(workers, protocol):
    out = evaluate_closed_loop(str(MODEL), False, protocol, workers=workers, limit=3, progress=False)
    return [tuple(t[k] for k in KEYS) for t in out["trajectories"]]


@pytest.mark.slow
@pytest.mark.skipif(not MODEL.is_file(), reason="needs the shipped model")
def test_same_outcomes_with_one_and_two_workers_and_under_load():
    protocol = replace(PROTOCOLS["table3"], max_time=3.0)
    one = _outcomes(1, protocol)
    two = _outcomes(2, protocol)
    ctx = mp.get_context("fork")
    stop = ctx.Event()
    burners = [ctx.Process(target=_burn, args=(stop,), daemon=True) for _ in range(2)]
    for b in burners:
        b.start()
    try:
        loaded = _outcomes(2, protocol)
    finally:
        stop.set()
        for b in burners:
            b.join(5)
    assert one == two == loaded
    assert [o[0] for o in one] == [0, 1, 2]
