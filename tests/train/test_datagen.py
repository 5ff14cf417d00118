"""Data generation: labels re-derived independently, IoC properties, determinism, resume after a kill."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from lyrn_runtime import kinematics as kin  # noqa: E402
from lyrn_runtime.lyapunov import DEFAULT_CLF, Q_DIFF  # noqa: E402
from lyrn_runtime.se3 import exp_se3, vee  # noqa: E402
from lyrn_train.datagen import DatagenConfig, generate  # noqa: E402

CFG = DatagenConfig(preset="tiny", scenes=10, samples_per_scene=2, scenes_per_shard=2, seed=7)  # 1 val scene


def _load_all(d):
    m = json.loads((Path(d) / "manifest.json").read_text())
    shards = [np.load(Path(d) / s["name"], allow_pickle=False) for s in m["shards"]]
    return m, {k: np.concatenate([z[k] for z in shards]) for k in shards[0].files}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    generate(CFG, out, workers=1, progress=False)
    return out


def test_manifest_and_shapes(dataset):
    m, a = _load_all(dataset)
    assert m["complete"] and m["counts"]["samples"] == 20 and m["grid"] == 8 and m["input_size"] == 64
    N, S, K = 20, 8, CFG.k_max
    assert a["image"].shape == (N, 64, 64, 3) and a["image"].dtype == np.uint8
    assert a["V"].shape == (N, K) and a["u"].shape == (N, K, 6) and a["T_base_goal"].shape == (N, K, 4, 4)
    assert a["ioc"].shape == (N, S, S) and a["owner"].dtype == np.int8 and a["JtQJ"].shape == (N, 6, 6)
    for n in range(N):  # NaN padding exactly beyond n_instances
        k = a["n_instances"][n]
        assert np.all(np.isfinite(a["V"][n, :k])) and np.all(np.isnan(a["V"][n, k:]))


W_CLF = np.array([DEFAULT_CLF.w_lateral, DEFAULT_CLF.w_lateral, DEFAULT_CLF.w_axial])


def _V_brute(T_H, T_goal):
    """The shaped cLf at the symmetric goal found by brute force over the rotation about the goal z
    (a 0.5 deg grid, then a 0.003 deg grid around its best)."""

    def costs(angles):
        c, s = np.cos(angles), np.sin(angles)
        Rz = np.zeros((angles.size, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        R_G = T_goal[:3, :3] @ Rz  # (A, 3, 3)
        e = np.einsum("aji,j->ai", R_G, T_H[:3, 3] - T_goal[:3, 3])  # R_G^T (p_H - p_G)
        return 0.5 * (np.sum((T_H[:3, :3] - R_G) ** 2, axis=(1, 2)) + np.sum(W_CLF * e * e, axis=1))

    coarse = np.linspace(-np.pi, np.pi, 721)
    a0 = coarse[np.argmin(costs(coarse))]
    return float(costs(np.linspace(a0 - 0.01, a0 + 0.01, 721)).min())


def _independent_clf(q, T_goal):
    """V and u from first principles: brute-force symmetric goal, finite-difference Jacobian, and the
    se(3) gradient from finite differences of V along body twists (``dV(xi) = g^T Q xi``)."""
    tcp = kin.T_FLANGE_TCP
    T_H = kin.forward_kinematics(q, tcp)
    h = 1e-6
    J = np.zeros((6, 6))
    Tinv = np.linalg.inv(T_H)
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        dT = kin.forward_kinematics(q + e, tcp) - kin.forward_kinematics(q - e, tcp)
        J[:, i] = vee(Tinv @ dT / (2 * h))
    dV = np.zeros(6)
    for i in range(6):
        xi = np.zeros(6)
        xi[i] = 1e-5
        dV[i] = (_V_brute(T_H @ exp_se3(xi), T_goal) - _V_brute(T_H @ exp_se3(-xi), T_goal)) / 2e-5
    g = dV / np.diag(Q_DIFF)
    return _V_brute(T_H, T_goal), -np.linalg.solve(J, g), J


def test_labels_match_independent_derivation(dataset):
    _, a = _load_all(dataset)
    Q = np.diag([2.0, 2, 2, 1, 1, 1])
    for n in range(len(a["q"])):
        q = a["q"][n].astype(float)
        for k in range(a["n_instances"][n]):
            V, u, J = _independent_clf(q, a["T_base_goal"][n, k].astype(float))
            assert abs(V - a["V"][n, k]) < 1e-4 + 1e-3 * V
            if np.linalg.svd(J, compute_uv=False)[-1] > 0.05 and np.abs(u).max() < 3.0:
                np.testing.assert_allclose(a["u"][n, k], u, atol=3e-3, rtol=2e-3)
        np.testing.assert_allclose(a["JtQJ"][n], J.T @ Q @ J, atol=1e-4)


def test_ioc_positive_exactly_over_projected_boxes(dataset):
    from lyrn_runtime.preprocess import CropResize
    from lyrn_runtime.sim.scene import SimScene
    from lyrn_train.labels import mug_box_input
    from lyrn_train.sampling import scene_seed

    _, a = _load_all(dataset)
    assert a["ioc"].min() >= 0 and a["ioc"].max() <= 1 + 1e-6
    scene = SimScene()
    try:
        for n in (0, 5):
            idx = int(a["scene_id"][n])
            scene.reset(scene_seed(CFG.seed, idx), n_mugs=int(a["n_instances"][n]))
            cal = scene.camera.calib
            cr = CropResize(cal.crop, cal.image_size, 64)
            boxes = [mug_box_input(cal.K, cal.T_base_cam, T, cr) for T in scene.mug_poses()]
            cs = 8.0
            for r in range(8):
                for c in range(8):
                    touched = any(
                        b[0] < (c + 1) * cs and b[2] > c * cs and b[1] < (r + 1) * cs and b[3] > r * cs
                        for b in boxes
                    )
                    assert (a["ioc"][n, r, c] > 0) == touched
    finally:
        scene.close()


def test_same_seed_same_dataset(dataset, tmp_path):
    generate(CFG, tmp_path, workers=1, progress=False)
    _, a = _load_all(dataset)
    _, b = _load_all(tmp_path)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_resume_after_kill_matches_uninterrupted(dataset, tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "lyrn_runtime.cli",
        "datagen",
        "--preset",
        "tiny",
        "--scenes",
        str(CFG.scenes),
        "--samples-per-scene",
        "2",
        "--scenes-per-shard",
        "2",
        "--seed",
        "7",
        "--out",
        str(tmp_path),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while not (tmp_path / "shard-00000.npz").exists() and proc.poll() is None and time.monotonic() - t0 < 600:
        time.sleep(0.02)  # a loaded machine can take minutes to start the process
    assert (tmp_path / "shard-00000.npz").exists(), "datagen wrote no shard"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert not m["complete"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, a = _load_all(dataset)
    m2, b = _load_all(tmp_path)
    assert m2["complete"]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_other_config_in_same_folder_is_refused(dataset):
    import click

    with pytest.raises(click.ClickException, match="another config"):
        generate(DatagenConfig(preset="tiny", scenes=7, samples_per_scene=2, seed=7), dataset, progress=False)


def test_inspect_writes_a_picture(dataset, tmp_path):
    import cv2
    from click.testing import CliRunner

    from lyrn_runtime.cli import main

    out = tmp_path / "sample.png"
    r = CliRunner().invoke(main, ["datagen", "inspect", str(dataset), "--index", "3", "-o", str(out)])
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] == 64 * 4 and img.shape[1] > 64 * 4
    r = CliRunner().invoke(main, ["datagen", "inspect", str(dataset), "--index", "999", "-o", str(out)])
    assert r.exit_code == 1 and "out of range" in r.output


#: CFG's output (shards concatenated) and its config digest: the integer arrays by sha1, the images and
#: float arrays by mean and standard deviation (NaN as 0). The options that are off by default (empty
#: scenes, look-alikes, camera perturbation, textures, image degradation) leave the default generator's
#: output and its digest as they are; any change of what is drawn or rendered moves these. Means, not
#: bytes: numpy and OpenCV take other SIMD paths on CPUs with and without AVX-512, which move floats by an
#: ulp and a resized pixel by a grey level (the bytes' hash differed between two CI machines).
GOLDEN_DIGEST = "810834eb78977105"
GOLDEN = {
    "JtQJ": (0.6165516858726848, 1.178424174275877),
    "T_base_goal": (-0.013300606817074368, 0.4319724529829522),
    "V": (0.022523196357887562, 0.035180246898579334),
    "followed": "81a9ee00c51ee8fc76238b9c9ea5ad7d66d4af05",
    "image": (73.28679606119792, 39.114658654007734),
    "ioc": (0.10581043048414358, 0.25525613276255665),
    "n_instances": "eb7b477eb86bf4f41c762832c2b8a476db3f0fd6",
    "owner": "da1013072c929c4ebf863df02cf742a3168c04e0",
    "q": (-0.25307083651423457, 1.568115906820596),
    "scene_id": "1f1ad2868ec06652dbefb10e808ea3086aea082e",
    "split": "4e00f057017b9b751b7a280f0f8eb8be22260484",
    "u": (-0.015002961348277161, 0.31614892824864077),
}


def test_default_output_matches_the_golden_record(dataset):
    import hashlib

    m, a = _load_all(dataset)
    assert m["config_digest"] == GOLDEN_DIGEST and sorted(a) == sorted(GOLDEN)
    for k, want in GOLDEN.items():
        x = a[k]
        if isinstance(want, str):
            assert hashlib.sha1(np.ascontiguousarray(x).tobytes()).hexdigest() == want, k
        else:
            f = np.nan_to_num(x.astype(np.float64), nan=0.0)
            tol = 0.02 if k == "image" else 1e-6  # grey levels; label units (float32 storage)
            assert abs(f.mean() - want[0]) <= tol and abs(f.std() - want[1]) <= tol, (k, f.mean(), f.std())
