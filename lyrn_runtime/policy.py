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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path

import numpy as np

from lyrn_runtime.cluster import affinity_propagation_result
from lyrn_runtime.control import (
    ControlConfig,
    command,
    enforce_limits,
    lift_command,
    no_descent,
    step_period,
)
from lyrn_runtime.kinematics import Q_MAX, Q_MIN
from lyrn_runtime.model_meta import (  # noqa: F401  (re-exported: the policy's public names)
    DIGEST_KEY,
    IOC_THRESHOLD,
    REQUIRED_KEYS,
    ModelMeta,
    PolicyLoadError,
    verify_digest,
)
from lyrn_runtime.preprocess import check_frame, preprocess, to_network_input
from lyrn_runtime.recovery import MotionWindow

#: Where the followed cluster's u comes from: the network's u head (the paper), the q-gradient of the
#: predicted V through eq. 5 (``lyapunov.control_from_value_gradient``; one batch of 7 per frame), or the
#: mean of both.
U_SOURCES = ("network", "gradient", "blend")


class Status(str, Enum):
    """``Command.status`` (str-valued: compares equal to, and serialises as, its value)."""

    TRACKING = "tracking"  # following a target
    NO_TARGET = "no_target"  # no cell above the IoC threshold: the command decays to zero
    CONVERGED = "converged"  # the reach is over: zero command; stop the arm and grasp
    STOPPED = "stopped"  # bad input or an internal fault: zero command; stop the arm (reason says why)

    __str__ = str.__str__
    __format__ = str.__format__


class Phase(str, Enum):
    """``Command.phase``: the blocked-motion recovery's phase while it drives the command."""

    LIFTING = "lifting"
    NO_DESCENT = "no descent"

    __str__ = str.__str__
    __format__ = str.__format__


LIFTING, NO_DESCENT = Phase.LIFTING, Phase.NO_DESCENT


@dataclass
class Command:
    """One policy step's output. ``qd`` is what to send with ``speedJ``."""

    qd: np.ndarray  # (6,) rad/s joint velocity command (zeros unless tracking or decaying)
    clf: float | None  # predicted cLf value V of the followed cluster (None without a target)
    status: Status  # tracking | no_target | converged | stopped
    reason: str = ""  # why (always set for stopped)
    phase: Phase | None = None  # the blocked-motion recovery's phase, None when it is idle
    dt: float = 0.0  # s, the step period the acceleration clamp used (ControlConfig.dt when dt was bad)
    n_cells: int = 0  # cells with IoC > threshold
    clusters: int = 0  # clusters among them
    chosen: int | None = None  # index of the followed cluster
    u_hat: np.ndarray | None = None  # (6,) rad/s raw mean u of the followed cluster (before momentum)
    cluster_V: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) mean V per cluster
    cells: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))  # (n, 2) (row, col)
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (n,) cluster per cell
    timings: dict = field(default_factory=dict)  # stage -> seconds (preprocess, inference, postprocess, ...)


@dataclass(frozen=True)
class Selection:
    """Result of threshold + clustering + min-V selection on one output grid."""

    cells: np.ndarray  # (n, 2) (row, col) of cells with IoC > threshold
    labels: np.ndarray  # (n,) cluster of each kept cell
    cluster_V: np.ndarray  # (M,) mean V
    cluster_u: np.ndarray  # (M, 6) mean u, rad/s
    chosen: int | None  # argmin cluster_V, None when n = 0
    centroids: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2) mean (row, col), cells


#: Affinity-propagation damping used by the policy. scikit-learn's default 0.5 oscillates on the tight
#: groups of >= 40 near-identical cells a mug produces (200 iterations, 16 clusters for 3 groups,
#: measured); 0.6 converges in ~25 iterations to the 3 groups. ``max_iter`` bounds the latency.
AP_DAMPING = 0.6
AP_MAX_ITER = 100


def select_target(
    ioc: np.ndarray,
    V: np.ndarray,
    u: np.ndarray,
    threshold: float,
    damping: float = AP_DAMPING,
    max_iter: int = AP_MAX_ITER,
    position_weight: float = 0.0,
    preference_scale: float = 1.0,
) -> Selection:
    """Keep cells with ``ioc > threshold``, cluster their ``(V, u)`` 7-vectors by affinity propagation,
    average each cluster and choose the one with the smallest mean V. ``ioc``, ``V`` (S, S), ``u`` (S, S, 6).
    If affinity propagation finds no exemplar (non-convergence), every cell is its own cluster.
    ``position_weight`` > 0 appends ``position_weight * (row, col)`` (grid cells) to the clustered vectors
    (9-vectors), so that two adjacent mugs with similar (V, u) are less likely to share a cluster; 0 is
    the paper's 7-vector. The means are of (V, u) either way. ``preference_scale`` multiplies affinity
    propagation's median preference (1: the paper's; below 1: more, smaller clusters)."""
    rows, cols = np.nonzero(ioc > threshold)
    n = rows.size
    if n == 0:
        return Selection(
            np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 6)), None,
            np.zeros((0, 2)),
        )
    X = np.empty((n, 9 if position_weight > 0.0 else 7))
    X[:, 0] = V[rows, cols]
    X[:, 1:7] = u[rows, cols]
    if position_weight > 0.0:
        X[:, 7] = position_weight * rows
        X[:, 8] = position_weight * cols
    labels = affinity_propagation_result(X, damping=damping, max_iter=max_iter,
                                         preference_scale=preference_scale).labels
    if labels.size and labels[0] < 0:
        labels = np.arange(n)
    M = int(labels.max()) + 1
    onehot = (labels[None, :] == np.arange(M)[:, None]).astype(np.float64)  # (M, n)
    counts = onehot.sum(axis=1, keepdims=True)
    means = (onehot @ X[:, :7]) / counts  # (M, 7)
    cells = np.stack([rows, cols], 1).astype(np.int64)
    centroids = (onehot @ cells) / counts  # (M, 2) grid cells
    chosen = int(np.argmin(means[:, 0]))
    return Selection(cells, labels, means[:, 0], means[:, 1:], chosen, centroids)


def keep_target(
    cluster_V: np.ndarray,
    centroids: np.ndarray,
    prev: np.ndarray | None,
    radius: float,
    ratio: float,
    margin: float,
) -> int:
    """Target hysteresis: the cluster to follow, given the centroid ``prev`` (2,) (grid cells) of the one
    followed last frame. The cluster whose centroid is nearest ``prev``, if within ``radius`` cells and
    its V is at most ``ratio * |V_min| + margin`` above the minimum; otherwise the min-V cluster.
    ``cluster_V`` (M,), ``centroids`` (M, 2), M >= 1."""
    best = int(np.argmin(cluster_V))
    if prev is None:
        return best
    d = np.hypot(centroids[:, 0] - prev[0], centroids[:, 1] - prev[1])
    k = int(np.argmin(d))
    if d[k] <= radius and cluster_V[k] <= cluster_V[best] + ratio * abs(cluster_V[best]) + margin:
        return k
    return best


def check_q(q) -> tuple[np.ndarray | None, str | None]:
    """``(q (6,) float64, None)`` when usable, else ``(None, reason)``."""
    try:
        a = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as e:
        return None, f"q is not numeric: {e}"
    if a.shape != (6,):
        return None, f"q must have shape (6,) rad, got {a.shape}"
    if not np.all(np.isfinite(a)):
        return None, f"q contains NaN or inf: {a.tolist()}"
    out = (a < Q_MIN) | (a > Q_MAX)
    if np.any(out):
        i = int(np.argmax(out))
        return None, (f"q[{i}] = {a[i]:.4g} rad is outside the UR5 joint range "
                      f"[{Q_MIN[i]:.4g}, {Q_MAX[i]:.4g}]")
    return a, None


def _recovery_reason(phase: Phase, frames_left: int) -> str:
    return f"blocked-motion recovery: {phase.value} ({frames_left} frames left)"


def recovery_phase(cmd: Command) -> Phase | None:
    """``Phase.LIFTING`` or ``Phase.NO_DESCENT`` while the blocked-motion recovery drives ``cmd``, else
    None."""
    return cmd.phase


class _ControlState:
    """Momentum and convergence bookkeeping shared by the network policy and the oracle."""

    def __init__(self, control: ControlConfig):
        self.control = control
        self.reset()

    def reset(self) -> None:
        self.u_bar = np.zeros(6)  # (6,) rad/s momentum state
        self.qd_prev = np.zeros(6)  # (6,) rad/s last command
        self.n_below = 0  # consecutive frames with V < v_converged
        self.n_settled = 0  # consecutive frames with V < v_settle and a command below qd_settle
        self.target = None  # (2,) grid-cell centroid of the cluster followed last (target hysteresis)
        self.motion = MotionWindow(self.control)  # blocked-motion and progress tests (recovery.py)
        self.lift_left = 0  # frames of lifting left
        self.hover_left = 0  # frames of no-descent tracking left after the lift

    def stop(self, reason: str, **kw) -> Command:
        self.reset()
        return Command(qd=np.zeros(6), clf=None, status=Status.STOPPED, reason=reason, **kw)

    def _converged(self, u_hat: np.ndarray, clf: float, reason: str, **kw) -> Command:
        """Zero command and cleared momentum: the reach is over."""
        self.u_bar, self.qd_prev = np.zeros(6), np.zeros(6)
        return Command(qd=np.zeros(6), clf=clf, status=Status.CONVERGED, u_hat=u_hat, reason=reason, **kw)

    def advance(self, u_hat: np.ndarray | None, clf: float | None, dt: float | None, **kw) -> Command:
        cfg = self.control
        if u_hat is None:
            self.n_below = self.n_settled = 0
            qd, self.u_bar = command(None, self.u_bar, self.qd_prev, cfg, dt)
            self.qd_prev = qd
            return Command(
                qd=qd, clf=None, status=Status.NO_TARGET, reason="no cell above the IoC threshold", **kw
            )
        self.n_below = self.n_below + 1 if cfg.v_converged > 0.0 and clf < cfg.v_converged else 0
        if self.n_below >= cfg.k_converged:
            return self._converged(u_hat, clf, f"V < {cfg.v_converged:g} for {self.n_below} frames", **kw)
        qd, self.u_bar = command(u_hat, self.u_bar, self.qd_prev, cfg, dt)
        settled = cfg.v_settle > 0.0 and clf < cfg.v_settle and float(np.max(np.abs(qd))) < cfg.qd_settle
        self.n_settled = self.n_settled + 1 if settled else 0
        if self.n_settled >= cfg.k_settle:
            reason = (f"settled: V < {cfg.v_settle:g} and max|qd| < {cfg.qd_settle:g} rad/s "
                      f"for {self.n_settled} frames")
            return self._converged(u_hat, clf, reason, **kw)
        self.qd_prev = qd
        return Command(qd=qd, clf=clf, status=Status.TRACKING, u_hat=u_hat, **kw)

    def finish(self, cmd: Command, qd_sent: np.ndarray, dt: float, dt_replaced: bool) -> Command:
        """Enforce the step contract on ``cmd`` (``control.enforce_limits`` against ``qd_sent``, the
        command returned last step): a moving command within the speed and acceleration limits, or a stop.
        ``dt`` s is the period the clamps used; ``dt_replaced`` whether the caller's dt was unusable."""
        cmd.dt = float(dt)
        if dt_replaced and not cmd.reason:
            cmd.reason = f"dt replaced by the nominal {self.control.dt:g} s (not a number in range)"
        if cmd.status in (Status.STOPPED, Status.CONVERGED):
            return cmd
        qd = enforce_limits(cmd.qd, qd_sent, self.control, dt)
        if qd is None:
            return self.stop(f"non-finite command {np.asarray(cmd.qd).tolist()}", timings=cmd.timings, dt=dt)
        self.qd_prev = qd
        cmd.qd = qd
        return cmd


def make_session_options(threads: int):
    """onnxruntime options tuned for one small model at batch 1 on a few CPU cores."""
    import onnxruntime as ort

    if int(threads) < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.enable_mem_pattern = True
    so.enable_cpu_mem_arena = True
    so.log_severity_level = 3
    return so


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
    ):
        if u_source not in U_SOURCES:
            raise ValueError(f"u_source must be one of {U_SOURCES}, got {u_source!r}")
        if not 1e-4 <= grad_step <= 0.2:
            raise ValueError(f"grad_step must be in [1e-4, 0.2] rad, got {grad_step}")
        self.u_source, self.grad_step = u_source, float(grad_step)
        self.meta = meta
        self.session = session
        self.control = control if control is not None else ControlConfig(eta=meta.momentum_eta)
        self.ioc_threshold = meta.ioc_threshold if ioc_threshold is None else float(ioc_threshold)
        if not 0.0 <= self.ioc_threshold < 1.0:
            raise ValueError(f"ioc_threshold must be in [0, 1), got {self.ioc_threshold}")
        self.crop_resize = meta.crop_resize
        self._state = _ControlState(self.control)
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
    ) -> Policy:
        """Open ``path`` with onnxruntime (``threads`` intra-op threads, all graph optimisations), read and
        validate the lyrn metadata and check the model digest (``lyrn.model_sha256``). Raises
        ``PolicyLoadError`` with the reason for a missing, corrupt, modified or invalid file."""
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
                data, sess_options=make_session_options(threads), providers=list(providers)
            )
        except Exception as e:  # onnxruntime raises its own exception types for bad protobufs
            raise PolicyLoadError(f"cannot load {path} as an ONNX model: {e}") from e
        props = dict(sess.get_modelmeta().custom_metadata_map)
        meta = ModelMeta.from_props(props, source=str(path))
        verify_digest(data, props, source=str(path))  # the very bytes onnxruntime loaded
        return cls(meta, session=sess, control=control, ioc_threshold=ioc_threshold, u_source=u_source,
                   grad_step=grad_step)

    def _check_session(self, sess) -> None:
        ins = {i.name: i for i in sess.get_inputs()}
        outs = [o.name for o in sess.get_outputs()]
        if set(ins) != {"image", "q"} or not {"ioc", "V", "u"} <= set(outs):
            raise PolicyLoadError(
                f"model inputs {sorted(ins)} / outputs {outs} are not lyrn's (image, q) -> (ioc, V, u)"
            )
        self._out_names = ["ioc", "V", "u"]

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
        feeds = {"image": to_network_input(image_rgb), "q": np.asarray(q, np.float32).reshape(1, 6)}
        ioc, V, u = self.session.run(self._out_names, feeds)
        return ioc[0], V[0], u[0]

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
        t0 = time.perf_counter()
        qd_sent = self._state.qd_prev.copy()  # what went out last step (the clamps' reference)
        dt_used, replaced = step_period(dt, self.control)
        try:
            cmd = self._step(image_bgr, q, dt_used, qd_sent, t0)
        except Exception as e:  # a bug must not escape into a control loop
            cmd = self._state.stop(f"internal error: {type(e).__name__}: {e}")
        cmd = self._state.finish(cmd, qd_sent, dt_used, replaced)
        cmd.timings["total"] = time.perf_counter() - t0
        return cmd

    def _step(self, image_bgr, q, dt: float, qd_sent: np.ndarray, t0: float) -> Command:
        q_ok, why = check_q(q)
        if why is None:
            why = check_frame(image_bgr)
        if why is not None:
            return self._state.stop(why)
        try:
            rgb = preprocess(image_bgr, self.crop_resize)
        except ValueError as e:
            return self._state.stop(f"frame rejected by preprocessing: {e}")
        t1 = time.perf_counter()
        try:
            if self.u_source == "network":
                ioc, V, u = self.infer(rgb, q_ok)
                V_pert = None
            else:
                ioc, V, u, V_pert = self._infer_perturbed(rgb, q_ok)
        except Exception as e:  # never raise inside the loop
            return self._state.stop(f"inference failed: {type(e).__name__}: {e}")
        t2 = time.perf_counter()
        cmd = self.postprocess(ioc, V, u, dt=dt, V_perturbed=V_pert, q=q_ok)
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
            return replace(cmd, qd=qd, phase=LIFTING, reason=_recovery_reason(LIFTING, s.lift_left))
        if s.hover_left > 0 and cmd.clf is not None and cmd.clf < c.hover_release:
            s.hover_left = 0  # above the goal: descend as the network says
        if s.hover_left > 0:
            s.hover_left -= 1
            qd = no_descent(cmd.qd, q, self.T_flange_tcp, qd_sent, c, dt)
            s.qd_prev = qd
            return replace(cmd, qd=qd, phase=NO_DESCENT, reason=_recovery_reason(NO_DESCENT, s.hover_left))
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
                            preference_scale=self.control.cluster_preference_scale)
        c = self.control
        if sel.chosen is not None and c.hysteresis:
            k = keep_target(sel.cluster_V, sel.centroids, self._state.target, c.track_radius,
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
        if sel.chosen is None:
            cmd = self._state.advance(None, None, dt, **extra)
        else:
            u_hat = sel.cluster_u[sel.chosen].copy()
            if V_perturbed is not None and q is not None:
                u_grad = self._u_from_value_gradient(sel, V, V_perturbed, q)
                u_hat = u_grad if self.u_source == "gradient" else 0.5 * (u_hat + u_grad)
            cmd = self._state.advance(u_hat, float(sel.cluster_V[sel.chosen]), dt, **extra)
        cmd.timings.update(postprocess=t1 - t0, control=time.perf_counter() - t1)
        return cmd


class OraclePolicy:
    """Follows the ground-truth cLf control (the ``--oracle`` mode) with the same momentum, gain, clamps and
    statuses as ``Policy``. ``goals()`` returns the current goal frames ``T_base_goal`` (4, 4); the image is
    only checked, not used.

    By default (``approach=0``) it follows the real goals directly, choosing the min-V mug each frame, as the
    network does: the approach-shaped cLf (``lyapunov.DEFAULT_CLF``) already aligns the tcp over the mug
    before it descends. Optional pre-grasp waypoint: with ``approach > 0`` the oracle first follows the goal
    ``approach`` m above each goal (along the goal's -z), and once that V drops below ``approach_V`` it
    follows the mug's real goal down into the cavity (needed with the paper's unshaped cLf, whose straight
    path lets the fingers hit the rim).
    ``Command.clf`` is always V of the real goal of the followed mug.
    """

    def __init__(
        self,
        goals: Callable[[], Sequence[np.ndarray]],
        tcp: np.ndarray | None = None,
        control: ControlConfig | None = None,
        approach: float = 0.0,
        approach_V: float = 2e-4,
    ):
        from lyrn_runtime.kinematics import T_FLANGE_TCP

        if not 0.0 <= approach <= 0.3:
            raise ValueError(f"approach must be in [0, 0.3] m, got {approach}")
        self.goals = goals
        self.tcp = T_FLANGE_TCP if tcp is None else np.asarray(tcp, float)
        self.control = control if control is not None else ControlConfig()
        self.approach, self.approach_V = float(approach), float(approach_V)
        self._state = _ControlState(self.control)
        self.T_flange_tcp = self.tcp
        self.reset()

    def reset(self) -> None:
        self._state.reset()
        self._descending: int | None = None  # mug index once the approach point was reached

    def _lifted(self, T: np.ndarray) -> np.ndarray:
        A = np.array(T, float)
        A[:3, 3] -= self.approach * A[:3, 2]
        return A

    def step(self, image_bgr: np.ndarray | None, q: np.ndarray, dt: float | None = None) -> Command:
        """One step under the same contract as ``Policy.step`` (never raises; bounded, finite commands)."""
        t0 = time.perf_counter()
        qd_sent = self._state.qd_prev.copy()
        dt_used, replaced = step_period(dt, self.control)
        try:
            cmd = self._step(image_bgr, q, dt_used)
        except Exception as e:  # a bug must not escape into a control loop
            self._descending = None
            cmd = self._state.stop(f"internal error: {type(e).__name__}: {e}")
        cmd = self._state.finish(cmd, qd_sent, dt_used, replaced)
        cmd.timings["total"] = time.perf_counter() - t0
        return cmd

    def _step(self, image_bgr: np.ndarray | None, q: np.ndarray, dt: float) -> Command:
        from lyrn_runtime.lyapunov import clf_control

        q_ok, why = check_q(q)
        if why is None and image_bgr is not None:
            why = check_frame(image_bgr)
        if why is not None:
            self._descending = None
            return self._state.stop(why)
        goals = [np.asarray(T, float) for T in self.goals()]
        if not goals:
            return self._state.advance(None, None, dt)
        real = [clf_control(q_ok, T, tcp=self.tcp) for T in goals]
        Vs = np.array([v for v, _ in real])
        if self.approach <= 0:
            k, u = int(np.argmin(Vs)), real[int(np.argmin(Vs))][1]
        elif self._descending is not None and self._descending < len(goals):
            k = self._descending
            u = real[k][1]
        else:
            pre = [clf_control(q_ok, self._lifted(T), tcp=self.tcp) for T in goals]
            Va = np.array([v for v, _ in pre])
            k = int(np.argmin(Va))
            u = pre[k][1]
            if Va[k] < self.approach_V:
                self._descending = k
        return self._state.advance(
            np.asarray(u, float),
            float(Vs[k]),
            dt,
            n_cells=len(goals),
            clusters=len(goals),
            chosen=k,
            cluster_V=Vs,
        )
