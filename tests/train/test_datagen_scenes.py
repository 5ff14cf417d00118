"""Scene options of data generation: scenes without a mug (``empty_fraction``) and look-alikes
(``lookalike_prob``, ``lookalikes``) change what they say and nothing else, seeded."""

import json
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("pybullet")

from _datagen_variants import BASE, LABELS, _generate, _same  # noqa: E402


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return _generate(BASE, tmp_path_factory.mktemp("base"))[1]


def test_empty_scenes_have_no_mug_no_label_and_leave_the_other_scenes_alone(base, tmp_path):
    m, a = _generate(replace(BASE, empty_fraction=0.5), tmp_path)
    assert m["config"]["empty_fraction"] == 0.5 and m["config_digest"] != BASE.digest()
    empty = a["n_instances"] == 0
    assert 0 < empty.sum() < len(empty)
    assert np.all(a["ioc"][empty] == 0) and np.all(a["owner"][empty] == -1)
    assert np.all(a["followed"][empty] == -1)
    for k in ("V", "u", "T_base_goal"):
        assert np.isnan(a[k][empty]).all(), k
    assert len(set(a["scene_id"][empty])) >= 1 and not np.array_equal(a["q"][empty][0], a["q"][empty][1])
    for scene in set(a["scene_id"][~empty].tolist()):  # scenes with mugs: the default's samples, bit for bit
        _same(a, base, (*LABELS, "image"), a["scene_id"] == scene, base["scene_id"] == scene)


def test_a_dataset_of_empty_scenes_loads_and_inspect_draws_no_owner(tmp_path):
    import cv2
    from click.testing import CliRunner

    from lyrn_runtime.cli import main
    from lyrn_train.dataset import LyrnDataset

    cfg = replace(BASE, empty_fraction=1.0, scenes=10, samples_per_scene=1)
    _, a = _generate(cfg, tmp_path / "d")
    assert np.all(a["n_instances"] == 0)
    ds = LyrnDataset(tmp_path / "d", "train")
    b = ds.batch(np.arange(len(ds)))
    assert float(b["ioc"].sum()) == 0.0 and float(b["V_cell"].abs().sum()) == 0.0
    out = tmp_path / "s.png"
    r = CliRunner().invoke(main, ["datagen", "inspect", str(tmp_path / "d"), "--index", "0", "-o", str(out)])
    assert r.exit_code == 0, r.output
    img, scale = cv2.imread(str(out)), 4
    plain = cv2.resize(cv2.cvtColor(a["image"][0], cv2.COLOR_RGB2BGR), (64 * scale, 64 * scale),
                       interpolation=cv2.INTER_NEAREST)
    off_grid = np.ones((64 * scale, 64 * scale), bool)
    off_grid[:: 8 * scale], off_grid[:, :: 8 * scale] = False, False
    off_grid[8 * scale - 1 :: 8 * scale], off_grid[:, 8 * scale - 1 :: 8 * scale] = False, False
    picture = img[: 64 * scale, : 64 * scale][off_grid].astype(int)
    assert np.abs(picture - plain[off_grid]).max() <= 1  # no owner shading


def _cells(box, S=8, cs=8.0):
    """(S, S) bool: the cells a box (x0, y0, x1, y1, input px) touches."""
    c = np.arange(S) * cs
    cols = (box[0] < c + cs) & (box[2] > c)
    rows = (box[1] < c + cs) & (box[3] > c)
    return rows[:, None] & cols[None, :]


def test_lookalikes_are_never_labelled_and_change_only_the_image(base, tmp_path):
    m, a = _generate(replace(BASE, lookalike_prob=1.0), tmp_path)
    assert m["config"]["lookalikes"]["count"] == [1, 3] and m["config_digest"] != BASE.digest()
    boxes = a["lookalike_box"]  # (N, 6, 4)
    placed = np.isfinite(boxes).all(-1)
    assert placed.any(axis=1).mean() >= 0.8
    unlabelled, same_q = 0, 0
    for n in range(len(a["q"])):
        ref = np.flatnonzero(base["scene_id"] == a["scene_id"][n])[0]
        _same(a, base, ("ioc", "owner", "n_instances"), n, ref)  # the mugs' labels, with look-alikes beside
        for box in boxes[n][placed[n]]:
            unlabelled += int((_cells(box) & (a["ioc"][n] == 0)).sum())
        match = np.flatnonzero((base["q"] == a["q"][n]).all(1))
        if match.size and placed[n].any():  # the same arm pose: the image changes where a look-alike stands
            same_q += 1
            _same(a, base, ("V", "u", "JtQJ"), n, match[0])
            diff = np.abs(a["image"][n].astype(int) - base["image"][match[0]]).sum(-1) > 30
            inside = np.zeros_like(diff)
            for x0, y0, x1, y1 in boxes[n][placed[n]].astype(int):
                inside[y0 : y1 + 1, x0 : x1 + 1] = True
            assert diff.any() and diff[inside].mean() > diff[~inside].mean()
    assert unlabelled > 0 and same_q > 0


def test_lookalikes_in_empty_scenes_stand_in_view_with_every_ioc_zero(tmp_path):
    la = replace(BASE.lookalikes, beside_prob=0.5)
    _, a = _generate(replace(BASE, empty_fraction=1.0, lookalike_prob=1.0, lookalikes=la), tmp_path)
    placed = np.isfinite(a["lookalike_box"]).all(-1)
    assert placed.any(axis=1).mean() >= 0.8 and np.all(a["ioc"] == 0) and np.all(a["owner"] == -1)


def test_training_lookalikes_anywhere_in_the_workspace_in_the_mug_colour_on_a_size_grid():
    from lyrn_runtime.sim.distractors import LookalikeConfig, in_crop, place_lookalikes
    from lyrn_runtime.sim.scene import SimScene

    cfg = LookalikeConfig(count=(3, 3), beside_prob=0.0, size_step=0.002)
    scene = SimScene()
    try:
        kinds, placed = set(), 0
        for seed in range(6):
            scene.reset(seed, n_mugs=seed % 2)
            handles = place_lookalikes(scene, cfg, np.random.default_rng([seed, 1]))
            placed += len(handles)
            assert len(handles) >= 1  # up to 6 distractors crowd the workspace
            ws = scene.config
            for h in handles:
                o, T = scene.objects[h], scene.object_pose(h)
                kinds.add(o.kind)
                assert ws.workspace_x[0] <= T[0, 3] <= ws.workspace_x[1]
                assert ws.workspace_y[0] <= T[1, 3] <= ws.workspace_y[1]
                assert in_crop(scene, T[:3, 3]) and o.rgba == scene.mug_color()
                assert np.allclose(np.asarray(o.size) / 0.002, np.round(np.asarray(o.size) / 0.002))
            assert not scene.in_collision() and len(scene.mug_goals()) == seed % 2
        assert len(kinds) >= 3 and placed >= 12
    finally:
        scene.close()
    with pytest.raises(ValueError, match="beside_prob"):
        LookalikeConfig(beside_prob=1.5)


def test_excluded_lookalikes_are_never_drawn():
    """``LookalikeConfig.exclude``: the bare tube and cylinder (a mug with its handle turned away, from one
    view) never stand in the scene, the other kinds still do; unknown names and an empty family refused."""
    from lyrn_runtime.sim.distractors import (
        LOOKALIKE_NAMES,
        LookalikeConfig,
        lookalike_name,
        place_lookalikes,
    )
    from lyrn_runtime.sim.scene import SimScene

    cfg = LookalikeConfig(count=(3, 3), beside_prob=0.0, exclude=["tube", "cylinder"])
    assert cfg.exclude == ("tube", "cylinder")  # a JSON list becomes the tuple
    scene = SimScene()
    try:
        names = []
        for seed in range(5):
            scene.reset(seed, n_mugs=1)
            for h in place_lookalikes(scene, cfg, np.random.default_rng([seed, 2])):
                o = scene.objects[h]
                names.append(lookalike_name(o.kind, o.handle))
        assert names and not {"tube", "cylinder"} & set(names) and len(set(names)) >= 3
    finally:
        scene.close()
    with pytest.raises(ValueError, match="unknown"):
        LookalikeConfig(exclude=("mug",))
    with pytest.raises(ValueError, match="no look-alike"):
        LookalikeConfig(exclude=LOOKALIKE_NAMES)


def test_the_lookalikes_shift_keeps_its_scenes():
    """The shift and the training data share ``place_lookalikes``; the shift's scenes stay fixed: its
    look-alikes (kind, handle, size, position to 1 um) for four seeds, against their golden hash."""
    import hashlib

    from lyrn_train.shifts import get_shift

    s = get_shift("lookalikes").scene_factory()
    try:
        rows = []
        for seed in range(4):
            s.reset(seed, n_mugs=1 + seed % 4)
            for h in s.lookalikes:
                o, T = s.objects[h], s.object_pose(h)
                rows.append([o.kind, o.handle, [round(v, 6) for v in o.size],
                             [round(float(v), 6) for v in T[:2, 3]]])
    finally:
        s.close()
    assert len(rows) == 9
    assert hashlib.sha1(json.dumps(rows).encode()).hexdigest() == "f40fc8b5f6bdcde94ed4c64e6e7dcf5dc99cf166"
