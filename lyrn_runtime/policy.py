"""The ONNX edge policy: one camera frame and the joint angles in, a joint-velocity command out.

``Policy.step(image_bgr, q)``: shared preprocessing (crop + resize + RGB) -> onnxruntime ->
cells with IoC > threshold -> affinity propagation over their 7-vectors ``(V, u)`` -> per-cluster
means -> the cluster with minimum V (with hysteresis towards the cluster followed last frame,
``keep_target``; off restores the paper's per-frame argmin) -> momentum -> gain -> velocity and
acceleration clamps (``lyrn_runtime.control``). Everything the policy needs is read from the ONNX file's
``metadata_props`` (keys in docs/DESIGN.md). No threads, no globals, no torch.

``Policy.step`` never raises and never returns an unbounded command (its docstring states the contract):
a bad ``q``, frame or network output gives ``status="stopped"``, zero velocity and a ``reason``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from lyrn_runtime.command import (  # noqa: F401  (re-exported: the policy's public names)
    LIFTING,
    NO_DESCENT,
    Command,
    Phase,
    Status,
    check_q,
    recovery_phase,
    recovery_reason,
)
from lyrn_runtime.control import (
    ControlConfig,
    lift_command,
    no_descent,
)
from lyrn_runtime.control_state import ControlState
from lyrn_runtime.model_meta import (  # noqa: F401  (re-exported: the policy's public names)
    DIGEST_KEY,
    IOC_THRESHOLD,
    REQUIRED_KEYS,
    ModelMeta,
    PolicyLoadError,
    verify_digest,
)
from lyrn_runtime.oracle_policy import OraclePolicy  # noqa: F401  (re-exported)
from lyrn_runtime.ort_options import (  # noqa: F401  (re-exported)
    Feed,
    OrtOptions,
    make_session_options,
    thread_affinities,
)
from lyrn_runtime.preprocess import check_frame, preprocess, to_network_input
from lyrn_runtime.selection import (  # noqa: F401  (re-exported)
    AP_DAMPING,
    AP_MAX_ITER,
    Selection,
    keep_target,
    select_target,
)

#: Where the followed cluster's u comes from: the network's u head (the paper), the q-gradient of the
#: predicted V through eq. 5 (``lyapunov.control_from_value_gradient``; one batch of 7 per frame), or the
#: mean of both.
U_SOURCES = ("network", "gradient", "blend")


def open_model(path: str | Path, threads: int, providers: Sequence[str], ort_options: OrtOptions | None):
    """(onnxruntime session, validated ``ModelMeta``) of the lyrn model at ``path``, its digest checked
    on the very bytes onnxruntime loaded; ``PolicyLoadError`` names a missing, unreadable, corrupt,
    modified or invalid file. Shared by every policy's ``load``."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"model file {path} does not exist (export one with 'lyrn export')")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PolicyLoadError(f"cannot read model file {path}: {e}") from None
    try:
        sess = ort.InferenceSession(
            data, sess_options=make_session_options(threads, ort_options), providers=list(providers)
        )
    except Exception as e:  # onnxruntime raises its own exception types for bad protobufs
        raise PolicyLoadError(f"cannot load {path} as an ONNX model: {e}") from e
    props = dict(sess.get_modelmeta().custom_metadata_map)
    meta = ModelMeta.from_props(props, source=str(path))
    verify_digest(data, props, source=str(path))
    return sess, meta


#: how the reason of a blank frame's ``no_target`` command begins (``ControlConfig.blank_std``)
BLANK_REASON = "blank frame"


class Policy:
    """The LyRN edge policy. Build with ``Policy.load(path)``; ``Policy(meta)`` (no session) gives the
    post-processing path only (``postprocess``), for tests and offline analysis."""

    def __init__(
        self,
        meta: ModelMeta,
        session=None,
        control: ControlConfig | None = None,
        ioc_threshold: float | None = None,
        u_source: str = "network",
        grad_step: float = 0.02,
        ort_options: OrtOptions | None = None,
    ):
        if u_source not in U_SOURCES:
            raise ValueError(f"u_source must be one of {U_SOURCES}, got {u_source!r}")
        if not 1e-4 <= grad_step <= 0.2:
            raise ValueError(f"grad_step must be in [1e-4, 0.2] rad, got {grad_step}")
        self.u_source, self.grad_step = u_source, float(grad_step)
        self.meta = meta
        self.session = session
        self.ort_options = OrtOptions() if ort_options is None else ort_options
        control = control if control is not None else ControlConfig()
        # precedence: an explicit ControlConfig.eta, else the model's lyrn.momentum_eta
        self.control = replace(control, eta=meta.momentum_eta) if control.eta is None else control
        self.ioc_threshold = meta.ioc_threshold if ioc_threshold is None else float(ioc_threshold)
        if not 0.0 <= self.ioc_threshold < 1.0:
            raise ValueError(f"ioc_threshold must be in [0, 1), got {self.ioc_threshold}")
        self.crop_resize = meta.crop_resize
        self._state = ControlState(self.control)
        self._x = self._q = self._binding = None  # pre-allocated feeds, set by _check_session
        if session is not None:
            self._check_session(session)

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def load(
        cls,
        path: str | Path,
        threads: int = 2,
        control: ControlConfig | None = None,
        ioc_threshold: float | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        u_source: str = "network",
        grad_step: float = 0.02,
        ort_options: OrtOptions | None = None,
    ) -> Policy:
        """Open ``path`` with onnxruntime (``threads`` intra-op threads, ``ort_options``), read and validate
        the lyrn metadata and check the model digest (``lyrn.model_sha256``). Raises
        ``PolicyLoadError`` with the reason for a missing, corrupt, modified or invalid file."""
        sess, meta = open_model(path, threads, providers, ort_options)
        return cls(meta, session=sess, control=control, ioc_threshold=ioc_threshold, u_source=u_source,
                   grad_step=grad_step, ort_options=ort_options)

    def _check_session(self, sess) -> None:
        ins = {i.name: i for i in sess.get_inputs()}
        outs = [o.name for o in sess.get_outputs()]
        if set(ins) != {"image", "q"} or not {"ioc", "V", "u"} <= set(outs):
            pose = "keypoints" in outs
            hint = " (a pose model: open it with lyrn_runtime.pose_model.load_policy)" if pose else ""
            raise PolicyLoadError(
                f"model inputs {sorted(ins)} / outputs {outs} are not lyrn's (image, q) -> (ioc, V, u){hint}"
            )
        self._out_names = ["ioc", "V", "u"]
        S_in, S = self.meta.input_size, self.meta.grid
        feed = self.ort_options.feed
        self._x = np.empty((1, 3, S_in, S_in), np.float32) if feed != Feed.RUN else None
        self._q = np.empty((1, 6), np.float32) if feed != Feed.RUN else None
        self._binding = None
        if feed == Feed.BINDING:
            self._outs = [np.empty((1, S, S), np.float32), np.empty((1, S, S), np.float32),
                          np.empty((1, S, S, 6), np.float32)]
            b = sess.io_binding()
            b.bind_cpu_input("image", self._x)
            b.bind_cpu_input("q", self._q)
            for name, a in zip(self._out_names, self._outs, strict=True):
                b.bind_output(name, "cpu", 0, np.float32, a.shape, a.ctypes.data)
            self._binding = b

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the momentum, the last command and the convergence counter."""
        self._state.reset()

    @property
    def T_flange_tcp(self) -> np.ndarray:
        return self.meta.T_flange_tcp

    # -- the step --------------------------------------------------------------------------------
    def infer(self, image_rgb: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Network only: (S_in, S_in, 3) uint8 RGB and q (6,) -> ioc (S,S), V (S,S), u (S,S,6)."""
        if self.session is None:
            raise RuntimeError("this Policy has no onnxruntime session (build it with Policy.load)")
        if self._x is None:
            feeds = {"image": to_network_input(image_rgb), "q": np.asarray(q, np.float32).reshape(1, 6)}
            ioc, V, u = self.session.run(self._out_names, feeds)
            return ioc[0], V[0], u[0]
        to_network_input(image_rgb, out=self._x)
        self._q[0] = q
        if self._binding is None:
            ioc, V, u = self.session.run(self._out_names, {"image": self._x, "q": self._q})
            return ioc[0], V[0], u[0]
        self.session.run_with_iobinding(self._binding)
        return tuple(a[0].copy() for a in self._outs)  # the bound buffers are rewritten next frame

    def step(self, image_bgr: np.ndarray, q: np.ndarray, dt: float | None = None) -> Command:
        """One frame: (H, W, 3) uint8 BGR full camera frame (any scale of ``full_size``) and q (6,) rad
        -> ``Command``. ``dt``: s since the previous step (default ``control.dt``).

        The contract, for any inputs and any sequence of them: ``step`` never raises; ``qd`` is six finite
        numbers with ``|qd_i| <= qd_max_i``; a ``tracking`` or ``no_target`` command differs from the
        previous command by at most ``qdd_max_i * control.dt`` per joint; ``stopped`` and ``converged``
        commands are zero (stop the arm with ``speedStop``) and the next command starts from zero. A dt
        that is not a finite number in [1e-4, 1] s is replaced by ``control.dt`` (``Command.dt`` tells the
        period used). A q that is not six finite numbers inside the UR5 joint range, a frame that is not
        (H, W, 3) uint8 of the model's aspect, a failed inference or a non-finite network output stop
        with a reason, and no bad step leaves state that changes later steps."""
        def body(dt_used: float, qd_sent: np.ndarray, t0: float) -> Command:
            return self._step(image_bgr, q, dt_used, qd_sent, t0)

        return self._state.guarded_step(body, dt)

    def _checked_input(self, image_bgr, q) -> tuple[np.ndarray, np.ndarray] | Command:
        """(q (6,) rad, the network image (S_in, S_in, 3) uint8 RGB), or the ``stopped`` command that a bad
        q or frame gets (the step contract; shared by every policy built on this one)."""
        q_ok, why = check_q(q)
        if why is None:
            why = check_frame(image_bgr)
        if why is not None:
            return self._state.stop(why)
        try:
            return q_ok, preprocess(image_bgr, self.crop_resize)
        except ValueError as e:
            return self._state.stop(f"frame rejected by preprocessing: {e}")

    def _blank(self, rgb: np.ndarray, dt: float) -> Command | None:
        """The ``no_target`` command of a blank network image ``rgb`` (S_in, S_in, 3) uint8
        (``ControlConfig.blank_std``), or None when the image has content."""
        lo = self.control.blank_std
        if lo <= 0.0:
            return None
        spread = float(rgb[::4, ::4].std())
        if spread >= lo:
            return None
        return self._state.advance(None, None, dt, why_none=f"{BLANK_REASON}: grey-level deviation "
                                                             f"{spread:.2f} < {lo:g}, no image to act on")

    def _blank_step(self, rgb: np.ndarray, q: np.ndarray, qd_sent: np.ndarray, dt: float,
                    t0: float) -> Command | None:
        """The whole step of a blank frame (``_blank``): no inference, and a lift in progress ends as on any
        frame without a target; None when the frame has content. Shared by every policy built on this one."""
        cmd = self._blank(rgb, dt)
        if cmd is None:
            return None
        cmd = self._stall_guard(cmd, q, qd_sent, dt)
        cmd.timings.update(preprocess=time.perf_counter() - t0)
        return cmd

    def _step(self, image_bgr, q, dt: float, qd_sent: np.ndarray, t0: float) -> Command:
        checked = self._checked_input(image_bgr, q)
        if isinstance(checked, Command):
            return checked
        q_ok, rgb = checked
        q_net = self._state.estimate_q(q_ok, qd_sent, dt)  # q_ok itself unless ControlConfig.q_weight < 1
        blank = self._blank_step(rgb, q_ok, qd_sent, dt, t0)
        if blank is not None:
            return blank
        t1 = time.perf_counter()
        try:
            if self.u_source == "network":
                ioc, V, u = self.infer(rgb, q_net)
                V_pert = None
            else:
                ioc, V, u, V_pert = self._infer_perturbed(rgb, q_net)
        except Exception as e:  # never raise inside the loop
            return self._state.stop(f"inference failed: {type(e).__name__}: {e}")
        t2 = time.perf_counter()
        cmd = self.postprocess(ioc, V, u, dt=dt, V_perturbed=V_pert, q=q_net)
        t3 = time.perf_counter()
        if self.control.stall_frames > 0 or self.control.progress_frames > 0:
            cmd = self._stall_guard(cmd, q_ok, qd_sent, dt)
        cmd.timings.update(preprocess=t1 - t0, inference=t2 - t1, recovery=time.perf_counter() - t3)
        return cmd

    def _stall_guard(self, cmd: Command, q: np.ndarray, qd_sent: np.ndarray, dt: float) -> Command:
        """Blocked-motion recovery (``ControlConfig.stall_frames``): a tracking arm that does not follow its
        commands (``control.blocked``) is lifted straight up for ``lift_frames`` frames, then tracks with no
        tcp descent for ``hover_frames`` frames. ``q`` (6,) rad now; ``qd_sent`` (6,) rad/s the command sent
        last frame (the acceleration clamp's reference); ``dt`` s since then."""
        c, s = self.control, self._state
        if cmd.status != Status.TRACKING:
            s.motion.reset()
            s.lift_left = s.hover_left = 0
            return cmd
        if s.lift_left == 0 and s.hover_left == 0:
            dq = qd_sent * dt if s.motion.q else None
            if s.motion.update(q, dq, cmd.clf) is not None:
                s.lift_left, s.hover_left = c.lift_frames, c.hover_frames
        if s.lift_left > 0:
            s.lift_left -= 1
            qd = lift_command(q, self.T_flange_tcp, c.lift_speed, qd_sent, c, dt)
            s.u_bar, s.qd_prev = np.zeros(6), qd
            s.dwell.clear()  # the dwell window covers tracking frames only
            return replace(cmd, qd=qd, phase=LIFTING, reason=recovery_reason(LIFTING, s.lift_left))
        if s.hover_left > 0 and cmd.clf is not None and cmd.clf < c.hover_release:
            s.hover_left = 0  # above the goal: descend as the network says
        if s.hover_left > 0:
            s.hover_left -= 1
            qd = no_descent(cmd.qd, q, self.T_flange_tcp, qd_sent, c, dt)
            s.qd_prev = qd
            return replace(cmd, qd=qd, phase=NO_DESCENT, reason=recovery_reason(NO_DESCENT, s.hover_left))
        return cmd

    def _infer_perturbed(self, image_rgb: np.ndarray, q: np.ndarray):
        """One batch of 7: q and ``q + grad_step e_i`` (i = 1..6) on the same image -> ioc, V, u at q and
        V at the perturbed joint angles (6, S, S)."""
        Q = np.repeat(np.asarray(q, np.float32).reshape(1, 6), 7, axis=0)
        Q[1:] += np.float32(self.grad_step) * np.eye(6, dtype=np.float32)
        x = np.repeat(to_network_input(image_rgb), 7, axis=0)
        ioc, V, u = self.session.run(self._out_names, {"image": x, "q": Q})
        return ioc[0], V[0], u[0], V[1:]

    def _u_from_value_gradient(self, sel: Selection, V: np.ndarray, V_perturbed: np.ndarray, q: np.ndarray):
        """u of the chosen cluster from the q-gradient of its mean predicted V (eq. 5 solved for u)."""
        from lyrn_runtime.lyapunov import control_from_value_gradient

        cells = sel.cells[sel.labels == sel.chosen]
        r, c = cells[:, 0], cells[:, 1]
        dV = (V_perturbed[:, r, c].mean(axis=1) - V[r, c].mean()) / self.grad_step  # (6,)
        return control_from_value_gradient(q, dV, self.T_flange_tcp)

    def _confident_cells(self, sel: Selection, ioc: np.ndarray) -> int:
        """Cells of the chosen cluster with IoC >= ``control.evidence_ioc`` (the evidence rule)."""
        cells = sel.cells[sel.labels == sel.chosen]
        return int(np.count_nonzero(ioc[cells[:, 0], cells[:, 1]] >= self.control.evidence_ioc))

    def postprocess(self, ioc: np.ndarray, V: np.ndarray, u: np.ndarray, dt: float | None = None,
                    V_perturbed: np.ndarray | None = None, q: np.ndarray | None = None) -> Command:
        """Network outputs of one frame (ioc (S,S), V (S,S), u (S,S,6)) -> ``Command``, updating the momentum.
        The path ``step`` takes after inference; usable without onnxruntime. With ``V_perturbed`` (6, S, S)
        and ``q`` (``u_source`` 'gradient' or 'blend'), the chosen cluster's u comes from eq. 5 (or is
        averaged with the predicted u)."""
        t0 = time.perf_counter()
        S = self.meta.grid
        ioc, V, u = np.asarray(ioc), np.asarray(V), np.asarray(u)
        if ioc.shape != (S, S) or V.shape != (S, S) or u.shape != (S, S, 6):
            return self._state.stop(
                f"network outputs have shapes {ioc.shape}, {V.shape}, {u.shape}; "
                f"expected ({S},{S}), ({S},{S}), ({S},{S},6)"
            )
        keep = ioc > self.ioc_threshold
        if not (np.all(np.isfinite(ioc)) and np.all(np.isfinite(V[keep])) and np.all(np.isfinite(u[keep]))):
            return self._state.stop("network output contains NaN or inf")
        sel = select_target(ioc, V, u, self.ioc_threshold,
                            position_weight=self.control.cluster_position_weight,
                            preference_scale=self.control.cluster_preference_scale, keep=keep,
                            ioc_power=self.control.ioc_power)
        c = self.control
        if sel.chosen is not None and c.hysteresis:
            k = keep_target(sel.rank, sel.centroids, self._state.target, c.track_radius,
                            c.switch_ratio, c.switch_margin)
            sel = replace(sel, chosen=k)
        if sel.chosen is not None:
            self._state.target = sel.centroids[sel.chosen].copy()
        t1 = time.perf_counter()
        extra = dict(
            n_cells=int(sel.cells.shape[0]),
            clusters=int(sel.cluster_V.size),
            chosen=sel.chosen,
            cluster_V=sel.cluster_V,
            cells=sel.cells,
            labels=sel.labels,
        )
        need = c.evidence_cells
        if c.start_cells > need and not np.any(self._state.qd_prev):  # an arm at rest: the start rule
            need = c.start_cells
        weak = sel.chosen is not None and need > 0 and self._confident_cells(sel, ioc) < need
        if sel.chosen is None or weak:
            why = "no cell above the IoC threshold"
            if weak:
                why = (f"no confident target: fewer than {need} cells with IoC >= "
                       f"{c.evidence_ioc:g} in the followed cluster")
            cmd = self._state.advance(None, None, dt, why_none=why, **extra)
        else:
            u_hat = sel.cluster_u[sel.chosen].copy()
            if V_perturbed is not None and q is not None:
                u_grad = self._u_from_value_gradient(sel, V, V_perturbed, q)
                u_hat = u_grad if self.u_source == "gradient" else 0.5 * (u_hat + u_grad)
            cmd = self._state.advance(u_hat, float(sel.cluster_V[sel.chosen]), dt, **extra)
        cmd.timings.update(postprocess=t1 - t0, control=time.perf_counter() - t1)
        return cmd

