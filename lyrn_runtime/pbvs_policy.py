"""Position-based visual servoing on the pose baseline (paper V-A): each frame, every mug's pose from the
pose network's control points by PnP with the calibrated camera, the goal frame of each
(``objects.mug_goal``, the symmetric goal the oracle and the LyRN labels use), the mug with the smallest
cLf value V followed with the cLf's control u (``lyapunov.clf_control``), through the LyRN ``Policy``'s
control state: the same momentum, clamps, statuses, convergence rules and blocked-motion recovery, and
the same ``step`` contract (never raises; bounded commands; a bad frame or q stops)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lyrn_runtime.command import Command
from lyrn_runtime.control import ControlConfig
from lyrn_runtime.lyapunov import DEFAULT_CLF, ClfConfig, clf_control
from lyrn_runtime.model_meta import ModelMeta, PolicyLoadError
from lyrn_runtime.objects import MugGeometry, mug_goal
from lyrn_runtime.ort_options import OrtOptions
from lyrn_runtime.policy import Policy, open_model
from lyrn_runtime.pose_decode import CONF_THRESHOLD, Detection, detect
from lyrn_runtime.pose_model import KIND_KEY, POSE_KIND, POSE_OUTPUTS
from lyrn_runtime.pose_points import pose_from_points
from lyrn_runtime.preprocess import to_network_input


@dataclass(frozen=True)
class PbvsConfig:
    """Which PnP poses count as a mug: upright on the table, as every mug of the scenes stands."""

    max_height_error: float = 0.05  # m, |mug origin z - table height|
    max_tilt_deg: float = 30.0  # the mug axis against the base z axis


def _pose_meta(meta: ModelMeta) -> tuple[float, MugGeometry, ClfConfig]:
    """(detection threshold, mug geometry, cLf settings) from a pose model's metadata; ``PolicyLoadError``
    names an invalid entry."""
    x = meta.extra
    try:
        threshold = float(x.get("lyrn.pose.conf_threshold", CONF_THRESHOLD))
        if not (np.isfinite(threshold) and 0.0 <= threshold < 1.0):
            raise ValueError(f"must be in [0, 1), got {threshold}")
    except ValueError as e:
        raise PolicyLoadError(f"lyrn.pose.conf_threshold: {e}") from None
    try:
        mug = json.loads(x.get("lyrn.pose.mug", "{}"))
        mug = MugGeometry(**{k: tuple(v) if isinstance(v, list) else v for k, v in mug.items()})
    except (ValueError, TypeError, AttributeError) as e:
        raise PolicyLoadError(f"lyrn.pose.mug is not a mug geometry: {e}") from None
    try:
        clf = ClfConfig(**json.loads(x["lyrn.clf"])) if "lyrn.clf" in x else DEFAULT_CLF
    except (ValueError, TypeError) as e:
        raise PolicyLoadError(f"lyrn.clf is not a cLf config: {e}") from None
    return threshold, mug, clf


class PbvsPolicy(Policy):
    """The PBVS baseline behind ``Policy.step``'s interface. Build with ``PbvsPolicy.load(path, calib)``;
    ``calib`` (a ``Calibration``) gives K and ``T_base_cam`` for PnP and must share the model's crop."""

    def __init__(
        self,
        meta: ModelMeta,
        calib,
        session=None,
        control: ControlConfig | None = None,
        ort_options: OrtOptions | None = None,
        pbvs: PbvsConfig = PbvsConfig(),
    ):
        super().__init__(meta, session=None, control=control, ort_options=ort_options)
        if meta.extra.get(KIND_KEY) != POSE_KIND:
            raise PolicyLoadError(f"model is not a pose model ({KIND_KEY}={meta.extra.get(KIND_KEY)!r})")
        if calib is None:
            raise PolicyLoadError("PBVS needs the camera calibration (K, T_base_cam) for PnP")
        if tuple(calib.crop) != tuple(meta.crop) or tuple(calib.image_size) != tuple(meta.full_size):
            raise PolicyLoadError(
                f"calibration crop {tuple(calib.crop)} / image size {tuple(calib.image_size)} differ "
                f"from the model's {tuple(meta.crop)} / {tuple(meta.full_size)}"
            )
        self.calib, self.pbvs = calib, pbvs
        self.conf_threshold, self.mug, self.clf = _pose_meta(meta)
        self.session = session
        if session is not None:
            self._check_session(session)

    @classmethod
    def load(
        cls,
        path: str | Path,
        calib=None,
        threads: int = 2,
        control: ControlConfig | None = None,
        providers=("CPUExecutionProvider",),
        ort_options: OrtOptions | None = None,
    ) -> PbvsPolicy:
        """Open a pose model (``lyrn pose export``); ``PolicyLoadError`` names a missing, corrupt, modified
        or non-pose file or a calibration that does not fit it."""
        sess, meta = open_model(path, threads, providers, ort_options)
        return cls(meta, calib, session=sess, control=control, ort_options=ort_options)

    def _check_session(self, sess) -> None:
        ins = [i.name for i in sess.get_inputs()]
        outs = [o.name for o in sess.get_outputs()]
        if ins != ["image"] or not set(POSE_OUTPUTS) <= set(outs):
            raise PolicyLoadError(
                f"model inputs {ins} / outputs {outs} are not the pose model's image -> {POSE_OUTPUTS}"
            )
        self._out_names = list(POSE_OUTPUTS)
        S_in = self.meta.input_size
        self._x = np.empty((1, 3, S_in, S_in), np.float32)

    def infer(self, image_rgb: np.ndarray, q=None) -> tuple[np.ndarray, np.ndarray]:
        """(S_in, S_in, 3) uint8 RGB -> conf (S, S), keypoints (S, S, 9, 2) input px."""
        if self.session is None:
            raise RuntimeError("this PbvsPolicy has no onnxruntime session (build it with PbvsPolicy.load)")
        to_network_input(image_rgb, out=self._x)
        conf, kp = self.session.run(self._out_names, {"image": self._x})
        return conf[0], kp[0]

    def estimate(self, image_rgb: np.ndarray) -> list[tuple[Detection, np.ndarray]]:
        """(detection, ``T_base_mug`` (4, 4)) of every mug found in the network image whose PnP pose stands
        on the table (``PbvsConfig``), highest score first."""
        return self.poses(*self.infer(image_rgb))

    def poses(self, conf: np.ndarray, kp: np.ndarray) -> list[tuple[Detection, np.ndarray]]:
        """``estimate`` from the network's outputs: detections, PnP, the upright-on-the-table test."""
        out = []
        for d in detect(conf, kp, self.conf_threshold):
            T = pose_from_points(d.keypoints, self.calib.K, self.calib.T_base_cam, self.crop_resize, self.mug)
            if T is not None and self._plausible(T):
                out.append((d, T))
        return out

    def postprocess(self, *args, **kwargs):
        """LyRN's post-processing of (ioc, V, u) grids: a pose model has none (``poses`` is its own)."""
        raise TypeError("PbvsPolicy has no IoC/V/u grids to post-process; use poses(conf, keypoints)")

    def _infer_perturbed(self, *args, **kwargs):
        raise TypeError("PbvsPolicy computes u from the cLf of its poses: u_source is 'network' only")

    def _plausible(self, T: np.ndarray) -> bool:
        tilt = np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))
        dz = abs(T[2, 3] - self.calib.table_height)
        return bool(
            np.all(np.isfinite(T)) and dz <= self.pbvs.max_height_error and tilt <= self.pbvs.max_tilt_deg
        )

    def _step(self, image_bgr, q, dt: float, qd_sent: np.ndarray, t0: float) -> Command:
        checked = self._checked_input(image_bgr, q)
        if isinstance(checked, Command):
            return checked
        q_ok, rgb = checked
        q_net = self._state.estimate_q(q_ok, qd_sent, dt)  # the joints the control law reads (q_weight)
        blank = self._blank_step(rgb, q_ok, qd_sent, dt, t0)
        if blank is not None:
            return blank
        t1 = time.perf_counter()
        try:
            conf, kp = self.infer(rgb)
        except Exception as e:  # never raise inside the loop
            return self._state.stop(f"inference failed: {type(e).__name__}: {e}")
        t2 = time.perf_counter()
        S = self.meta.grid
        if conf.shape != (S, S) or kp.shape != (S, S, 9, 2) or not (np.all(np.isfinite(conf))
                                                                    and np.all(np.isfinite(kp))):
            return self._state.stop(f"network output is not finite or not {S}x{S} cells (conf {conf.shape})")
        try:
            poses = self.poses(conf, kp)
        except Exception as e:
            return self._state.stop(f"pose estimation failed: {type(e).__name__}: {e}")
        if not poses:
            cmd = self._state.advance(None, None, dt, why_none="no mug pose estimated")
        else:
            real = [clf_control(q_net, mug_goal(T, self.mug), tcp=self.T_flange_tcp, cfg=self.clf)
                    for _, T in poses]
            Vs = np.array([v for v, _ in real])
            k = int(np.argmin(Vs))
            # each pose's peak cell as its one-cell "cluster": what the overlays and the evaluation's
            # followed-mug lookup read from a LyRN command
            cells = np.array([d.cell for d, _ in poses], np.int64).reshape(-1, 2)
            cmd = self._state.advance(
                np.asarray(real[k][1], float),
                float(Vs[k]),
                dt,
                n_cells=len(poses),
                clusters=len(poses),
                chosen=k,
                cluster_V=Vs,
                cells=cells,
                labels=np.arange(len(poses), dtype=np.int64),
            )
        t3 = time.perf_counter()
        if self.control.stall_frames > 0 or self.control.progress_frames > 0:
            cmd = self._stall_guard(cmd, q_ok, qd_sent, dt)
        # postprocess: detections, PnP and the cLf of every pose (LyRN's: selection and clustering)
        cmd.timings.update(preprocess=t1 - t0, inference=t2 - t1, postprocess=t3 - t2,
                           recovery=time.perf_counter() - t3)
        return cmd
