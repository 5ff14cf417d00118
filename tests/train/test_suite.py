"""``lyrn evaluate suite``: paths, resume, the paired table and its refusals (no simulator: the evaluation
itself is replaced by a recorder; ``test_closed_loop`` runs the real one)."""

import json

import click
import pytest
from click.testing import CliRunner

import lyrn_train.closed_loop as cl
import lyrn_train.suite as suite
from lyrn_train.suite import SuiteConfig, parse_models, suite_cmd


def _result(t, success):
    return {"index": t.index, "scene": t.scene, "start": t.start, "n_mugs": t.n_mugs, "success": success,
            "converged": success, "status": "converged" if success else "timeout", "time_s": 1.0,
            "target_switches": 0, "protective_stops": 0, "no_target_frames": 0, "error_frames": 10,
            "V_mae": 0.01, "u_mae": 0.1, "V_mre": 0.5, "u_mre": 1.0, "retarget_frames": None, "moved": False,
            "recoveries": 0}


@pytest.fixture
def fake_eval(monkeypatch):
    """evaluate_closed_loop replaced: model 'a' succeeds on even indices, 'b' on all but index 1."""
    calls = []

    def fake(model, oracle, protocol, limit=None, reuse=None, on_result=None, **kw):
        trs = cl.trajectories(protocol)[:limit]
        done = cl._reusable(trs, reuse or [])
        todo = [t for t in trs if t.index not in done]
        calls.append((model, protocol.shift, [t.index for t in todo]))
        ok = (lambda i: i % 2 == 0) if model.endswith("a.onnx") else (lambda i: i != 1)
        results = sorted(list(done.values()) + [_result(t, ok(t.index)) for t in todo],
                         key=lambda r: r["index"])
        return {"protocol": json.loads(json.dumps(cl.asdict(protocol))), "shift": cl._shift_record(protocol),
                "mode": "network", "model_content_sha256": cl.content_sha256(model), "u_source": "network",
                "control": cl._control_dict({}), "summary": cl.aggregate(results), "trajectories": results}

    monkeypatch.setattr(suite, "evaluate_closed_loop", fake)
    return calls


def test_suite_runs_resumes_and_pairs(tmp_path, fake_eval):
    a, b = tmp_path / "a.onnx", tmp_path / "b.onnx"
    a.write_bytes(b"A")
    b.write_bytes(b"B")
    out = tmp_path / "suite"
    args = ["--model", f"old={a}", "--model", f"new={b}", "--shifts", "empty,colour", "--out", str(out)]
    res = CliRunner().invoke(suite_cmd, args + ["--limit", "4"])
    assert res.exit_code == 0, res.output
    assert [(m[-6:], s, idx) for m, s, idx in fake_eval] == [
        ("a.onnx", "empty", [0, 1, 2, 3]), ("b.onnx", "empty", [0, 1, 2, 3]),
        ("a.onnx", "colour", [0, 1, 2, 3]), ("b.onnx", "colour", [0, 1, 2, 3])]
    assert (out / "old" / "table3-colour-4.json").is_file() and (out / "new" / "table3-colour-4.md").is_file()
    rows = json.loads((out / "suite.json").read_text())["rows"]
    assert [r["shift"] for r in rows] == ["empty", "colour"]
    assert rows[0]["target_percent"] == 100.0 and rows[1]["target_percent"] == 90.0
    assert rows[1]["models"]["old"]["successes"] == 2 and rows[1]["models"]["new"]["successes"] == 3
    p = rows[1]["paired"]["new"]
    assert (p["trajectories"], p["gained"], p["lost"], p["difference_points"]) == (4, 1, 0, 25.0)
    md = (out / "suite.md").read_text()
    assert "75.0 % (3/4" in md and "(missed)" in md and "+25.0 pts on 4 (+1 / -0" in md
    # a longer suite reuses the shorter one's trajectories
    fake_eval.clear()
    assert CliRunner().invoke(suite_cmd, args + ["--limit", "6"]).exit_code == 0
    assert [idx for _, _, idx in fake_eval] == [[4, 5]] * 4
    # a partial file (an interrupted run) is marked as such
    js = out / "new" / "table3-empty-6.json"
    d = json.loads(js.read_text())
    js.write_text(json.dumps({**d, "trajectories": d["trajectories"][:3]}))
    assert CliRunner().invoke(suite_cmd, args + ["--limit", "6", "--table-only"]).exit_code == 0
    assert "(partial: 3 of 6)" in (out / "suite.md").read_text()
    # a result without the scene seed (an older file) pairs with one that records it; another seed does not
    r = {"scene": 1, "start": 0, "n_mugs": 2, "scene_seed": 7}
    assert cl.same_trajectory(r, {**r, "scene_seed": None})
    assert not cl.same_trajectory(r, {**r, "scene_seed": 8})
    assert not cl.same_trajectory(r, {**r, "start": 1})
    # files of different evaluations are not paired; a file of another model file is marked stale
    d = json.loads((out / "old" / "table3-colour-6.json").read_text())
    d["control"]["k_dwell"] += 1
    (out / "old" / "table3-colour-6.json").write_text(json.dumps(d))
    b_file = json.loads((out / "new" / "table3-colour-6.json").read_text())
    stale = {**b_file, "model_content_sha256": "0" * 64}
    (out / "new" / "table3-colour-6.json").write_text(json.dumps(stale))
    CliRunner().invoke(suite_cmd, args + ["--limit", "6", "--table-only"])
    row = json.loads((out / "suite.json").read_text())["rows"][1]
    assert row["paired"]["new"] is None
    assert row["models"]["new"]["stale"] and not row["models"]["old"]["stale"]
    assert "(stale: another model file)" in (out / "suite.md").read_text()
    (out / "new" / "table3-colour-6.json").write_text(json.dumps(b_file))
    # --table-only runs nothing; a model whose file is missing is refused before anything runs
    fake_eval.clear()
    assert CliRunner().invoke(suite_cmd, args + ["--limit", "6", "--table-only"]).exit_code == 0
    assert fake_eval == []
    res = CliRunner().invoke(suite_cmd, ["--model", str(tmp_path / "none.onnx"), "--out", str(out)])
    assert res.exit_code != 0 and "no file" in res.output
    # another model under an existing name: refused before anything runs (not hours into the suite)
    b.write_bytes(b"B2")
    fake_eval.clear()
    res = CliRunner().invoke(suite_cmd, args + ["--limit", "8"])
    assert res.exit_code != 0 and "suite, model 'new', shift 'empty'" in res.output
    assert "model_content_sha256" in res.output and fake_eval == []


def test_suite_options_are_validated(tmp_path):
    m = tmp_path / "m.onnx"
    m.write_bytes(b"m")
    assert parse_models([str(m), f"x={m}"]) == {"m": str(m), "x": str(m)}
    odd = tmp_path / "lr=1e-3"
    odd.mkdir()
    (odd / "m.onnx").write_bytes(b"m")
    assert parse_models([str(odd / "m.onnx")]) == {"m": str(odd / "m.onnx")}  # a path holding "="
    for bad in ([f"x={m}", f"x={m}"], [f"a/b={m}"], []):
        with pytest.raises(click.UsageError):
            parse_models(bad)
    with pytest.raises(ValueError, match="shift"):
        SuiteConfig(shifts=("nope",))
    with pytest.raises(ValueError, match="limit"):
        SuiteConfig(limit=0)
    res = CliRunner().invoke(suite_cmd, ["--model", str(m), "--protocol", "dynamic", "--shifts", "empty"])
    assert res.exit_code != 0 and "empty has no dynamic shape" in res.output
    assert SuiteConfig().path(tmp_path, "m", "far").name == "table3-far-80.json"
