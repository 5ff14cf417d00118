"""The closed-loop protocol: fixed seeds disjoint from training, balanced prefixes, a two-trajectory run."""

import numpy as np
import pytest

from lyrn_train.closed_loop import PROTOCOLS, aggregate, markdown_table, trajectories
from lyrn_train.sampling import PURPOSE_DAGGER, PURPOSE_TRAIN, StartPoseConfig, sample_start_q, scene_seed


def test_table3_has_400_trajectories_10_scenes_per_count():
    trs = trajectories(PROTOCOLS["table3"])
    assert len(trs) == 400
    scenes = {(t.scene, t.n_mugs, t.scene_seed) for t in trs}
    assert len(scenes) == 40
    for n in (1, 2, 3, 4):
        assert sum(1 for s in scenes if s[1] == n) == 10
    assert [t.index for t in trs] == list(range(400))
    assert trajectories(PROTOCOLS["table3"]) == trs  # fixed


def test_prefix_is_balanced_over_mug_counts():
    trs = trajectories(PROTOCOLS["table3"])[:8]
    assert sorted(t.n_mugs for t in trs) == [1, 1, 2, 2, 3, 3, 4, 4]


def test_evaluation_seeds_never_meet_training_seeds():
    eval_seeds = {t.scene_seed for t in trajectories(PROTOCOLS["table3"])}
    eval_seeds |= {t.scene_seed for t in trajectories(PROTOCOLS["dynamic"])}
    dev_seeds = {t.scene_seed for t in trajectories(PROTOCOLS["dev"])}
    dev_dyn_seeds = {t.scene_seed for t in trajectories(PROTOCOLS["dev-dynamic"])}
    assert len(dev_seeds) == 40 and not dev_seeds & eval_seeds
    assert len(dev_dyn_seeds) == 40 and not dev_dyn_seeds & (eval_seeds | dev_seeds)
    assert PROTOCOLS["dev-dynamic"].moves_mug and PROTOCOLS["dynamic"].moves_mug
    assert not PROTOCOLS["dev"].moves_mug and not PROTOCOLS["table3"].moves_mug
    dev_seeds |= dev_dyn_seeds
    train = {scene_seed(base, i, PURPOSE_TRAIN) for base in range(3) for i in range(20000)}
    train |= {scene_seed(base, i, PURPOSE_DAGGER) for base in range(3) for i in range(5000)}  # lyrn dagger
    assert not eval_seeds & train and not dev_seeds & train


def test_shift_streams_are_disjoint_from_training_every_protocol_and_each_other():
    from lyrn_train.sampling import PURPOSE_FAULTS, PURPOSE_SHIFTS
    from lyrn_train.shifts import SHIFTS, shifted_protocol

    purposes = [p for by_protocol in PURPOSE_SHIFTS.values() for p in by_protocol.values()]
    base = [PROTOCOLS[n].purpose for n in PROTOCOLS] + [PURPOSE_TRAIN, PURPOSE_DAGGER, PURPOSE_FAULTS]
    assert len(set(purposes)) == len(purposes) and not set(purposes) & set(base)
    assert set(SHIFTS) == set(PURPOSE_SHIFTS)
    streams = {n: {t.scene_seed for t in trajectories(PROTOCOLS[n])} for n in ("table3", "dev")}
    for name in SHIFTS:  # the dynamic shape's seeds come from the same streams (move plans aside)
        cfg = shifted_protocol("table3", name)
        seeds = {t.scene_seed for t in trajectories(cfg)}
        assert len(seeds) == 40 and cfg.shift == name, name
        streams[name] = seeds
        dev = shifted_protocol("dev", name)  # the stream models are chosen on
        streams[f"dev-{name}"] = {t.scene_seed for t in trajectories(dev)}
        assert len(trajectories(dev)) == 80 and dev.purpose == PURPOSE_SHIFTS[name]["dev"], name
    train = {scene_seed(base, i, PURPOSE_TRAIN) for base in range(3) for i in range(20000)}
    train |= {scene_seed(base, i, PURPOSE_DAGGER) for base in range(3) for i in range(5000)}
    names = list(streams)
    for i, a in enumerate(names):
        assert not streams[a] & train, a
        for b in names[i + 1 :]:
            assert not streams[a] & streams[b], (a, b)
    for name, by_protocol in PURPOSE_SHIFTS.items():  # the dynamic shapes seed their own first scenes
        for shape in ("dynamic", "dev-dynamic"):
            if shape in by_protocol:
                first = {scene_seed(2026, i, by_protocol[shape]) for i in range(40)}
                assert not first & set().union(*streams.values()), (name, shape)


def test_start_poses_are_reproducible():
    a = sample_start_q(np.random.default_rng([123, 4]), StartPoseConfig())
    b = sample_start_q(np.random.default_rng([123, 4]), StartPoseConfig())
    np.testing.assert_array_equal(a, b)


def test_aggregate_and_table():
    rs = [
        dict(
            n_mugs=n,
            success=s,
            converged=s,
            time_s=3.0,
            target_switches=0,
            protective_stops=0,
            no_target_frames=1,
            error_frames=10,
            V_mae=0.01,
            u_mae=0.1,
            V_mre=0.5,
            u_mre=1.0,
            retarget_frames=None,
            moved=False,
            recoveries=2 * (not s),
        )
        for n, s in [(1, True), (1, False), (2, True)]
    ]
    summ = aggregate(rs)
    assert summ["overall"]["recoveries"] == 2 and summ["overall"]["trajectories_with_recovery"] == 1
    assert "2 lifts in 1 trajectories" in markdown_table(summ, "t")
    assert summ["per_mug_count"]["1"]["GSS_percent"] == 50.0
    assert summ["overall"]["successes"] == 2 and np.isclose(summ["overall"]["u_mae"], 0.1)
    assert "| All |" in markdown_table(summ, "t")


@pytest.mark.slow
def test_two_trajectory_oracle_run_and_scene_reuse():
    """Two trajectories through the full path; a re-run on the reused simulator gives the same result
    (regression: a cached camera frame of the previous episode once drove the arm into the table)."""
    pytest.importorskip("pybullet")
    from lyrn_train.closed_loop import Evaluator, evaluate_closed_loop

    first = evaluate_closed_loop(None, True, PROTOCOLS["table3"], workers=1, limit=1, progress=False)
    out = evaluate_closed_loop(None, True, PROTOCOLS["table3"], workers=1, limit=2, progress=False,
                               reuse=first["trajectories"])  # runs trajectory 1 only
    assert out["reused"] == 1 and out["complete"] and out["model_content_sha256"] is None
    assert [r["index"] for r in out["trajectories"]] == [0, 1]
    assert out["trajectories"][0] == first["trajectories"][0] and out["trajectories"][1]["scene_seed"] > 0
    assert len(out["trajectories"]) == 2
    assert all(r["success"] for r in out["trajectories"]), out["trajectories"]
    assert out["summary"]["overall"]["GSS_percent"] == 100.0
    assert [r["recoveries"] for r in out["trajectories"]] == [0, 0]  # the oracle is never blocked
    again = evaluate_closed_loop(None, True, PROTOCOLS["table3"], workers=1, limit=2, progress=False,
                                 reuse=out["trajectories"])  # nothing left to run
    assert again["reused"] == 2 and again["complete"] and again["trajectories"] == out["trajectories"]
    ev = Evaluator(None, True, PROTOCOLS["table3"])
    tr = trajectories(PROTOCOLS["table3"])[1]
    seen = []  # the diagnostic hook sees every policy step, with the followed mug
    r1 = ev.run(tr, on_frame=lambda follow, cmd, k, q, t: seen.append((k, cmd.chosen, q.shape)))
    r2 = ev.run(tr)
    assert r1.success and r2.success and r1.frames == r2.frames and r1.protective_stops == 0
    assert len(seen) == r1.frames and all(k == c and s == (6,) for k, c, s in seen)


def test_control_overrides_parse_and_validate(tmp_path):
    import click
    from click.testing import CliRunner

    from lyrn_train.closed_loop import closed_loop_cmd, parse_control_overrides

    assert parse_control_overrides(["v_settle=1e-3", "k_settle=25", "qd_settle=0.02"]) == {
        "v_settle": 1e-3,
        "k_settle": 25,
        "qd_settle": 0.02,
    }
    assert isinstance(parse_control_overrides(["k_settle=25"])["k_settle"], int)
    for bad in (["v_settle"], ["=1"], ["v_settle=abc"]):
        with pytest.raises(click.UsageError):
            parse_control_overrides(bad)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    for args in (["--control", "nope=1"], ["--control", "qd_settle=-1"]):
        argv = ["--model", str(model), "--json", str(tmp_path / "o.json"), *args]
        r = CliRunner().invoke(closed_loop_cmd, argv)
        assert r.exit_code == 2 and "--control" in r.output, r.output
    assert not (tmp_path / "o.json").exists()


def test_dynamic_move_keeps_clear_of_mugs_distractors_and_the_arm():
    """The dynamic protocol's move: 10-20 cm, inside the workspace, clear of the other mugs and of every
    distractor (the contact solver throws a mug teleported into one off the table), and the mug is really
    moved."""
    pytest.importorskip("pybullet")
    from lyrn_runtime.objects import MUG
    from lyrn_runtime.sim.scene import SimScene
    from lyrn_train.closed_loop import free_spot

    r_mug = MUG.outer_radius + MUG.handle_reach
    with SimScene() as scene:
        moved = 0
        for seed in range(10):
            scene.reset(seed, n_mugs=2, n_clutter=4)
            before = scene.mug_poses()
            T = free_spot(scene, 0, np.random.default_rng(seed), (0.10, 0.20))
            if T is None:
                np.testing.assert_allclose(scene.mug_poses()[0][:3, 3], before[0][:3, 3], atol=1e-6)
                continue
            moved += 1
            np.testing.assert_allclose(scene.mug_poses()[0][:2, 3], T[:2, 3], atol=1e-6)
            assert 0.10 - 1e-9 <= np.hypot(*(T[:2, 3] - before[0][:2, 3])) <= 0.20 + 1e-9
            for P in before[1:]:
                assert np.hypot(*(T[:2, 3] - P[:2, 3])) >= 2 * r_mug + 0.01 - 1e-9
            for c, rc in scene.clutter_footprints():
                assert np.hypot(*(T[:2, 3] - c)) >= r_mug + rc + 0.01 - 1e-9
            assert "mug0" not in scene.collisions()
        assert moved >= 3


def test_dynamic_plan_gives_every_trajectory_somewhere_to_move():
    """Both dynamic protocols: 40 trajectories on 40 distinct seeds; for every mug of every scene at least
    ``move_spots_min`` planned spots 10-20 cm away, inside the workspace, with no other mug or distractor
    within half the clearance of the moved mug's real geometry (PyBullet's closest points on a fresh
    simulator, independent of the footprint discs of the plan); the redrawn seeds are recorded and never
    used; the plan is reproducible."""
    pytest.importorskip("pybullet")
    from lyrn_runtime.sim.scene import SimScene
    from lyrn_train.closed_loop import move_plans

    with SimScene() as scene:
        p, c = scene.p, scene.client
        for name in ("dynamic", "dev-dynamic"):
            cfg = PROTOCOLS[name]
            trs = trajectories(cfg)
            used = {t.scene_seed for t in trs}
            assert len(trs) == 40 and len(used) == 40
            assert not {s for t in trs for s in t.redrawn_from} & used
            assert move_plans.__wrapped__(cfg) == move_plans(cfg)
            ws = scene.config
            for t in trs:
                scene.reset(t.scene_seed, n_mugs=t.n_mugs)
                poses = scene.mug_poses()
                assert len(t.move_spots) == t.n_mugs
                for i, spots in enumerate(t.move_spots):
                    assert cfg.move_spots_min <= len(spots) <= cfg.move_spots, (name, t.index, i)
                    for x, y in spots:
                        assert 0.10 - 1e-9 <= np.hypot(x - poses[i][0, 3], y - poses[i][1, 3]) <= 0.20 + 1e-9
                        assert ws.workspace_x[0] <= x <= ws.workspace_x[1]
                        assert ws.workspace_y[0] <= y <= ws.workspace_y[1]
                        T = poses[i].copy()
                        T[0, 3], T[1, 3] = x, y
                        scene.move_mug(i, T)
                        others = [b for k, b in enumerate(scene.active_mugs) if k != i]
                        others += [cl.body for cl in scene.active_clutter]
                        for b in others:
                            near = p.getClosestPoints(scene.active_mugs[i], b, cfg.move_clearance / 2,
                                                      physicsClientId=c)
                            assert not near, (name, t.index, i, (x, y))
                    scene.move_mug(i, poses[i])


@pytest.mark.slow
def test_dynamic_oracle_moves_the_followed_mug_in_crowded_scenes():
    """The first two 4-mug dynamic trajectories (both on redrawn seeds) through the full path: the followed
    mug moves to a planned spot mid-reach, and each result carries the move and the judge's details."""
    pytest.importorskip("pybullet")
    from lyrn_train.closed_loop import Evaluator

    cfg = PROTOCOLS["dynamic"]
    trs = [t for t in trajectories(cfg) if t.n_mugs == 4][:2]
    ev = Evaluator(None, True, cfg)
    for tr in trs:
        assert tr.redrawn_from
        r = ev.run(tr)
        m = r.move
        assert r.moved and m["moved"] and m["planned"] and m["scene_seed"] == tr.scene_seed, m
        assert m["t_s"] >= m["t_move_s"] and 0.09 <= m["distance_m"] <= 0.21
        assert tuple(m["to_xy"]) == pytest.approx(tr.move_spots[m["mug"]][m["spot"]])
        assert set(r.judge) >= {"success", "failures", "contacts", "max_tilt_deg", "min_height_m"}
        assert r.summary()["judge"] == r.judge


def test_host_record_names_the_machine_and_packages():
    import importlib.metadata

    import onnxruntime

    import lyrn_train.closed_loop as cl

    h = cl.host_record()
    assert set(cl.HOST_RESUME_KEYS) <= set(h) and h["onnxruntime"] == onnxruntime.__version__
    assert h["numpy"] == importlib.metadata.version("numpy") and isinstance(h["python"], str)
    assert cl.host_mismatches(None) == [] and cl.host_mismatches(dict(h)) == []
    bad = cl.host_mismatches({**h, "onnxruntime": "0.1", "numpy": "1.0"})
    assert len(bad) == 2 and bad[0].startswith("host onnxruntime: '0.1' in the file")
    out = cl._output([], {"mode": "oracle"}, None, None, {}, 0.0, 0)
    assert out["host"] == h and out["host"] is not h  # a copy: the record cannot be edited through it


def test_resume_reuses_only_results_of_the_same_evaluation(tmp_path, monkeypatch):
    """``--resume`` runs only the trajectories the JSON lacks, and refuses a file of another evaluation
    (another control setting, model content or protocol) before any trajectory runs."""
    import json
    from dataclasses import asdict, replace

    from click.testing import CliRunner

    import lyrn_train.closed_loop as cl

    calls = []

    def fake_evaluate(model, oracle, protocol, limit=None, reuse=None, **kw):
        trs = cl.trajectories(protocol)[:limit]
        done = cl._reusable(trs, reuse or [])
        calls.append(sorted(t.index for t in trs if t.index not in done))
        new = dict(success=True, converged=True, status="converged", time_s=1.0, target_switches=0,
                   protective_stops=0, no_target_frames=0, error_frames=10, V_mae=0.01, u_mae=0.1,
                   V_mre=0.5, u_mre=1.0, retarget_frames=None, moved=False, recoveries=0)
        results = list(done.values()) + [
            {"index": t.index, "scene": t.scene, "start": t.start, "n_mugs": t.n_mugs, **new}
            for t in trs if t.index not in done]
        return {"protocol": asdict(protocol), "mode": "network",
                "model_content_sha256": cl.content_sha256(model),
                "u_source": "network", "control": cl._control_dict(kw.get("control")),
                "shift": cl._shift_record(protocol),
                "wall_s": 0.0, "summary": cl.aggregate(results), "trajectories": results}

    monkeypatch.setattr(cl, "evaluate_closed_loop", fake_evaluate)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"model bytes")
    js = tmp_path / "e.json"
    run = CliRunner().invoke
    base = ["--model", str(model), "--json", str(js)]
    assert run(cl.closed_loop_cmd, base + ["--limit", "2"]).exit_code == 0
    res = run(cl.closed_loop_cmd, base + ["--limit", "5", "--resume"])
    assert res.exit_code == 0, res.output
    assert calls == [[0, 1], [2, 3, 4]]
    assert [r["index"] for r in json.loads(js.read_text())["trajectories"]] == [0, 1, 2, 3, 4]
    res = run(cl.closed_loop_cmd, base + ["--limit", "6", "--resume", "--control", "k_dwell=10"])
    assert res.exit_code != 0 and "another evaluation: control" in res.output
    res = run(cl.closed_loop_cmd, base + ["--limit", "6", "--resume", "--shift", "colour"])
    assert res.exit_code != 0 and "protocol" in res.output
    model.write_bytes(b"other model bytes")
    res = run(cl.closed_loop_cmd, base + ["--limit", "6", "--resume"])
    assert res.exit_code != 0 and "model_content_sha256" in res.output
    assert len(calls) == 2  # the refusals ran nothing
    model.write_bytes(b"model bytes")
    res = run(cl.closed_loop_cmd, base + ["--limit", "3", "--resume"])  # would drop trajectories 3 and 4
    assert res.exit_code != 0 and "2 trajectories past --limit 3" in res.output and "--limit 5" in res.output
    assert len(calls) == 2
    doc = json.loads(js.read_text())  # measured on another machine: its outcomes are that machine's
    doc["host"] = {**cl.host_record(), "cpu": "another CPU"}
    js.write_text(json.dumps(doc))
    res = run(cl.closed_loop_cmd, base + ["--limit", "6", "--resume"])
    assert res.exit_code != 0 and "host cpu: 'another CPU' in the file" in res.output and len(calls) == 2
    doc["host"] = cl.host_record()
    js.write_text(json.dumps(doc))
    assert run(cl.closed_loop_cmd, base + ["--limit", "6", "--resume"]).exit_code == 0 and calls[-1] == [5]
    for bad in ("{not json", '{"trajectories": {"a": 1}}', '{"trajectories": [1, 2]}', "[]"):
        js.write_text(bad)
        res = run(cl.closed_loop_cmd, base + ["--resume"])
        assert res.exit_code != 0 and "is not an evaluation's JSON" in res.output, (bad, res.output)
    # a result of another scene seed under the same index is not reused
    trs = cl.trajectories(cl.PROTOCOLS["table3"])[:2]
    rs = [{"index": t.index, "scene": t.scene, "start": t.start, "n_mugs": t.n_mugs,
           "scene_seed": t.scene_seed} for t in trs]
    assert sorted(cl._reusable(trs, rs)) == [0, 1]
    assert sorted(cl._reusable(trs, [rs[0], {**rs[1], "scene_seed": rs[1]["scene_seed"] + 1}])) == [0]
    # a run's own output header resumes itself; one without the model's digest does not
    out = json.loads(json.dumps(fake_evaluate(str(model), False, cl.PROTOCOLS["table3"], limit=1)))
    assert cl.resume_mismatches(out, out) == []
    assert cl.resume_mismatches({**out, "model_content_sha256": None}, out) != []
    shifted = json.loads(json.dumps(fake_evaluate(str(model), False, cl.PROTOCOLS["table3"], limit=1)))
    shifted["protocol"]["shift"], shifted["shift"] = "colour", cl._shift_record(replace(
        cl.PROTOCOLS["table3"], shift="colour"))
    shifted = json.loads(json.dumps(shifted))
    other_streams = json.loads(json.dumps(shifted))
    other_streams["shift"]["purposes"] = {"table3": shifted["shift"]["purposes"]["table3"]}
    assert cl.resume_mismatches(other_streams, shifted) == []  # another protocol's stream changes nothing
    other_streams["shift"]["purposes"]["table3"] += 1
    assert "shift" in cl.resume_mismatches(other_streams, shifted)[0]
