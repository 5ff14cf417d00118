"""Data generation's options as a config: an option at its default keeps the digest, the profiles hold
their documented values, and ``lyrn datagen --profile`` is seeded and records its options. The options'
effects on the samples: test_datagen_scenes.py, test_datagen_camera.py, test_datagen_image.py."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("pybullet")

from _datagen_variants import BASE, _load_all  # noqa: E402

from lyrn_train.datagen import DatagenConfig  # noqa: E402


def test_an_option_at_its_default_keeps_the_digest_and_a_set_one_changes_it():
    assert replace(BASE, empty_fraction=0.0).digest() == BASE.digest()
    assert replace(BASE, empty_fraction=0.1).digest() != BASE.digest()
    with pytest.raises(ValueError, match="empty_fraction"):
        DatagenConfig(empty_fraction=1.5)


def test_the_robust_profile_holds_its_documented_values():
    r = DatagenConfig.from_profile("robust")
    assert (r.profile, r.empty_fraction, r.lookalike_prob, r.lookalikes.count, r.ioc_view) == (
        "robust", 0.10, 0.5, (1, 3), "render")
    sc = r.scene
    assert np.degrees(sc.camera_perturb_rot) == pytest.approx(2.0) and sc.camera_perturb_pos == 0.02
    assert sc.noise_textures and sc.randomize_camera and sc.light_dir_z == (0.15, 1.5)
    assert r.occluders.prob == 0.2 and (r.sensor.blur_prob, r.sensor.noise_prob, r.sensor.jpeg_prob) == (
        0.3, 0.5, 0.5)
    assert DatagenConfig.from_profile("default") == DatagenConfig()
    assert DatagenConfig.from_profile("robust", empty_fraction=0.3).empty_fraction == 0.3
    with pytest.raises(ValueError, match="profile"):
        DatagenConfig.from_profile("sturdy")


def test_lyrn_datagen_profile_robust_is_seeded_and_self_describing(tmp_path):
    import hashlib

    from click.testing import CliRunner

    from lyrn_runtime.cli import main

    args = ["datagen", "--preset", "tiny", "--scenes", "10", "--samples-per-scene", "2", "--seed", "7",
            "--scenes-per-shard", "5", "--profile", "robust"]
    runs = []
    for name in ("a", "b"):
        r = CliRunner().invoke(main, [*args, "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        runs.append(_load_all(tmp_path / name))
    (m, a), (_, b) = runs
    assert m["config"]["profile"] == "robust" and m["config"]["scene"]["noise_textures"]
    assert m["config"]["ioc_view"] == "render" and m["config"]["sensor"]["jpeg_prob"] == 0.5
    assert m["config_digest"] == DatagenConfig.from_profile(
        "robust", preset="tiny", scenes=10, samples_per_scene=2, seed=7, scenes_per_shard=5).digest()
    assert set(a) >= {"lookalike_box", "camera_error", "occluder", "sensor"}
    for k in a:  # same seed, same arrays and same shard files
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for sh in m["shards"]:
        assert hashlib.sha1((tmp_path / "a" / sh["name"]).read_bytes()).digest() == hashlib.sha1(
            (tmp_path / "b" / sh["name"]).read_bytes()).digest()
    r = CliRunner().invoke(main, [*args[:-2], "--empty-fraction", "1", "--camera-perturb-deg", "1.5",
                                  "--camera-perturb-cm", "1", "--out", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    m, c = _load_all(tmp_path / "c")
    assert m["config"]["profile"] == "default" and np.all(c["n_instances"] == 0)
    assert m["config"]["scene"]["camera_perturb_pos"] == pytest.approx(0.01)
    assert np.all(c["camera_error"][:, 0] <= 1.5 + 1.0) and "lookalike_box" not in c  # + the jitter
