"""The velocity control law applied to the network's raw prediction, as pure functions.

Per frame: ``u_hat`` (6,) rad/s (the chosen cluster's mean u) -> momentum
``u_bar_t = eta * u_bar_(t-1) + (1 - eta) * u_hat_t`` (paper, section V, eta = 0.6) -> gain ->
per-joint velocity clamp ``|qd_i| <= qd_max_i`` -> per-joint acceleration clamp
``|qd_i - qd_prev_i| <= qdd_max_i * dt``. Without a target the command decays to zero by ``decay`` per
step from the last command sent, and the momentum state by the same factor (``command``). Every function
returns a new array.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyrn_runtime.kinematics import QD_MAX, QDD_MAX, fk_and_body_jacobian

MOMENTUM_ETA = 0.6  #: the paper's momentum (section V); written into every exported model


def _vec6(name: str, v) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, dtype=float), (6,)).copy()
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be 6 positive finite values, got {a.tolist()}")
    return a


@dataclass
class ControlConfig:
    """Control-law parameters, validated on construction (bounds and units in the messages)."""

    # momentum in [0, 1); 0 = no momentum. None: the model's lyrn.momentum_eta for a network Policy (an
    # explicit value overrides the model), MOMENTUM_ETA otherwise.
    eta: float | None = None
    gain: float = 2.0  # dimensionless multiplier of u_bar, in (0, 10] (2: the oracle reaches in ~3.5 s)
    qd_max: np.ndarray = field(default_factory=lambda: QD_MAX.copy())  # (6,) rad/s, <= UR5 QD_MAX
    qdd_max: np.ndarray = field(default_factory=lambda: QDD_MAX.copy())  # (6,) rad/s^2
    dt: float = 0.02  # s, nominal time between two policy steps (camera frame period, 50 Hz)
    decay: float = 0.5  # per-step factor on the command without a target, in [0, 1)
    zero_below: float = 1e-3  # rad/s: a decaying command below this (max |qd_i|) is set to exactly zero
    # The paper's test: ``converged`` after k_converged frames with V < v_converged (V units: m^2-like).
    # 1e-4 with the shaped cLf is at most 2 cm along the approach axis: the fingertips are then >= 3 cm
    # inside the cavity. The oracle uses it (``run.ORACLE_CONTROL``). v_converged = 0 disables it, the
    # network policy's default: a learned V_hat scatters by ~+-0.002 between cells a few centimetres out
    # (it dips below 0), so the min-V cluster can pass 1e-4 while the arm still moves at 0.2 rad/s, 5-9 cm
    # short. On dev (80 trajectories, not the reported scenes) with edge-dagger2, off: 78.8 -> 86.2 % grasp
    # success; convergence is then the settled-arm rule below (docs/experiments.md names the models).
    v_converged: float = 0.0
    k_converged: int = 5  # consecutive converged frames to report ``converged`` (>= 1)
    # Settled arm: also ``converged`` when V < v_settle and the command's max |qd_i| < qd_settle (rad/s)
    # for k_settle consecutive frames (0.5 s at 50 Hz): a learned u field can bring the arm to rest a
    # little short of V < v_converged, and waiting there only runs out the clock. On the first 40 Table III
    # trajectories with edge-r0: 20 -> 40 % (v_converged 1e-3 alone: 30 %, with more grasps opened while
    # still moving). v_settle = 0 disables the rule.
    v_settle: float = 1e-3
    qd_settle: float = 0.01
    k_settle: int = 25
    # Dwell: also ``converged`` when, over the last k_dwell frames, the mean V_hat is below v_settle and
    # the mean of the command's max |qd_i| is below qd_dwell (rad/s). Near the goal a learned V_hat and u
    # blip (about once a second a command reaches 0.02 rad/s), and each blip restarts the settled-arm
    # count above, so a reach that has arrived waits out the clock 1-2 cm from the goal (table3 67, 87 and
    # 97 traced with ``benchmarks/dynamic_trace.py``).
    # Means over a window ignore the blips. With progress_frames = 50 and k_dwell = 75, chosen on dev
    # (77 -> 79 of 80, timeouts 3 -> 0, none lost) and dev-dynamic (31 -> 35 of 40, timeouts 7 -> 3, none
    # lost). k_dwell = 0 turns it off.
    k_dwell: int = 75  # frames (0: off)
    qd_dwell: float = 0.02  # rad/s
    # Target hysteresis. The paper re-selects the min-V cluster every frame; with several mugs at similar
    # V (far from the goal two mugs' V differ by a median 11 %, and MRE V is ~0.4) the arm dithers
    # between neighbours and runs out the clock. Hysteresis keeps following the cluster nearest (within
    # track_radius grid cells) to the centroid of the one followed last frame while its mean V is at most
    # switch_ratio * |V_min| + switch_margin above the minimum. Chosen on dev with edge-dagger3:
    # 90.0 -> 92.5 % (2 timeouts fixed, none lost). Both 0 restores
    # the paper's rule.
    switch_ratio: float = 0.5  # dimensionless
    switch_margin: float = 0.002  # V units
    track_radius: float = 1.5  # grid cells
    # Confidence in the choice: ioc_power > 0 ranks the clusters by V / (mean IoC)**ioc_power instead of
    # V (``selection.confidence_rank``; the hysteresis above compares the same values), so that a nearer
    # object the network is less sure of does not win over a mug it is sure of. Chosen on dev
    # --shift lookalikes (edge-tower5): 87.5 % at 0 and 1, 90.0 % at 2, 86.2 % at 4. On the reported streams
    # (paired, one machine) 2 gains look-alikes (76.2 -> 80.0 %, +7 / -4) and loses packed mugs (96.2 ->
    # 90.0 %, +0 / -5) and 2 of the first 80 table3 trajectories, so 0 (the paper's min-V rule) is the
    # default; 2 suits scenes with mug-like objects and mugs that stand apart.
    ioc_power: float = 0.0  # dimensionless
    # Position-aware clustering: > 0 appends cluster_position_weight * (row, col) to each kept cell's
    # (V, u) before affinity propagation (V/u units per grid cell). 0 is the paper's 7-vector (default).
    cluster_position_weight: float = 0.0
    # Affinity propagation's preference as a multiple of the median similarity (1 = scikit-learn's and the
    # paper's default). Similarities are negative, so a scale below 1 makes exemplars cheaper: more, smaller
    # clusters, and two adjacent mugs with similar (V, u) less often share one. On dev with edge-dagger3:
    # 92.5 % at 0.5 (4 mugs up from 75 to 85 %, 2 mugs down from 100 to 90 %), 90.0 % at 0.25, against
    # 92.5 % at 1; so it stays at 1.
    cluster_preference_scale: float = 1.0
    # Blocked-motion recovery (on by default). After a mid-reach move the arm, already low, can
    # sweep into the moved mug's wall and push against it while the network's u agrees with the cLf's
    # (benchmarks/dynamic_trace.py). The test is a following error (``blocked``): over the last stall_frames
    # frames the commanded joint displacement (sum of qd dt) reached stall_commanded rad (inf-norm) but the
    # arm covered less than stall_follow of it along the commanded direction. A slow approach (small
    # commands) or a dither (commands that cancel out) does not fire it. Then the tcp lifts straight up (base
    # +z) at lift_speed m/s for lift_frames frames (6 cm) and the network's command resumes. Optional
    # hover: for hover_frames frames after the lift the network's command runs with any tcp descent removed
    # (``no_descent``), ending early once V_hat < hover_release. Chosen on dev-dynamic with edge-dagger4:
    # off 75.0 %, lift 87.5 % (lift 9 cm: 87.5 %), lift + 50-frame hover 82.5 % (the network's
    # command drifts sideways above the mug), window 15 frames: 77.5-80.0 %. Checked on dev: 97.5 %
    # (off: 93.8 %), the dynamic protocol 95.0 % (off: 72.5 %), table3 93.8 % (off: 93.0 %).
    # stall_frames = 0 turns it off (do so when the commands are not sent as returned, e.g. scaled: the
    # test compares them with q).
    stall_frames: int = 25  # frames (0: off)
    stall_commanded: float = 0.1  # rad
    stall_follow: float = 0.25  # dimensionless
    lift_speed: float = 0.1  # m/s
    lift_frames: int = 30
    hover_frames: int = 0  # frames (0: no hover)
    hover_release: float = 0.005  # V units
    # Progress test (``no_progress``, ``recovery.MotionWindow``): the same lift also starts when, over the
    # last progress_frames frames, the arm followed less than stall_follow of a commanded displacement of at
    # least progress_commanded rad while V_hat did not fall by progress_drop of its value and stayed above
    # v_settle: a finger on the rim, whose small commands (~0.045 rad/s) the blocked test above ignores.
    # On by default with the dwell rule above: table3 (400) 96.2 -> 97.8 %, timeouts 15 -> 8; dynamic
    # 77.5 -> 87.5 %. progress_frames = 0 turns it off.
    # No motion without evidence: the followed cluster counts as a target only when it holds at least
    # evidence_cells cells with IoC >= evidence_ioc, and an arm at rest (last command exactly zero) starts
    # only after confirm_frames consecutive frames with such a target (a moving arm follows at once).
    # Measured on edge-dagger4: the followed cluster on simulator frames
    # with mugs holds a median 9 cells above 0.9 (5th percentile 2); on frames
    # of the same scenes without mugs 0 (95th percentile 2) and on uniform-noise frames 0 (95th 1), while
    # 29 noise cells pass IoC > 0.6. With 3 cells and 5 frames (`lyrn evaluate frames`): noise 0 -> 100 %
    # no_target, mug-less frames 55.0 -> 91.6 %. evidence_cells = 0 and confirm_frames = 1: the paper's rule.
    # confirm_frames = 15 (0.3 s) on the shipped model's table3 `empty` shift (80): the same 4 failures, whose
    # phantoms (1-6 cells: a clutter object under the gripper, an object that rolled) persist while the arm
    # is at rest and vanish once it moves, so the default stays 1.
    evidence_cells: int = 0  # cells
    # The same evidence asked only of an arm at rest: it starts on a target whose cluster holds at least
    # start_cells cells with IoC >= evidence_ioc, and once moving follows any kept cluster. Measured on
    # edge-tower5 (table3, first trajectories; the default run loses none of them): evidence_cells = 3,
    # 16 of 27 grasped (11 timeouts with 696-750 of 750 frames without a target); start_cells = 3 keeps
    # the one `empty` phantom start (76) still but loses 5 of the first 23 (three lone mugs, two 2-mug
    # scenes) that never start: from a start pose such a mug often holds fewer than 3 cells at
    # IoC >= 0.9. Off by default (0).
    start_cells: int = 0  # cells
    evidence_ioc: float = 0.9
    confirm_frames: int = 1  # frames
    # A blank frame is no evidence: a network crop whose grey-level standard deviation (every 4th pixel,
    # levels of 255) is below blank_std (a lens cap, a dead or saturated camera) is no target, without
    # inference. What the network makes of one is chance: an IoC tower fine-tuned with hollow tubes among
    # the look-alikes kept cells on every black frame (`lyrn evaluate frames`: black 0 % no_target),
    # edge-tower5 on none. The dimmest simulated crops (the dev `light` stream, the first second of 20
    # reaches: benchmarks/blank_spread.py) keep 6.5 levels, every other dev stream 13.9 or more. 0: off.
    blank_std: float = 3.0  # grey levels
    # Joint readings blended with the commanded motion before the network reads them (``blend_q``): each
    # frame the estimate moves by the last command times dt, then q_weight of the way to the reading. 1 takes
    # every reading as it is (a UR5's encoders); below 1 suits an arm whose joint readings are noisy (the
    # `joint-noise` shift: 0.02 rad per joint: 82.5 -> 97.5 % at 0.1). Without noise 0.1 gains 12 and
    # loses 12 of the suite's trajectories, 5 of them in `packed` (paired on one machine,
    # docs/experiments.md), so 1 is the default. The blocked-motion tests keep the raw readings.
    q_weight: float = 1.0  # dimensionless in (0, 1]
    q_reset: float = 0.2  # rad: a reading this far from the prediction (any joint) restarts the estimate
    progress_frames: int = 50  # frames (0: off)
    progress_commanded: float = 0.015  # rad
    progress_drop: float = 0.1  # dimensionless fraction of V_hat

    def __post_init__(self):
        if self.eta is not None and not 0.0 <= self.eta < 1.0:
            raise ValueError(f"eta must be in [0, 1) (dimensionless momentum), got {self.eta}")
        if not 0.0 < self.gain <= 10.0:
            raise ValueError(f"gain must be in (0, 10] (dimensionless), got {self.gain}")
        self.qd_max = _vec6("qd_max (rad/s)", self.qd_max)
        if np.any(self.qd_max > QD_MAX + 1e-9):
            raise ValueError(
                f"qd_max must not exceed the UR5 limit {QD_MAX.tolist()} rad/s, got {self.qd_max}"
            )
        self.qdd_max = _vec6("qdd_max (rad/s^2)", self.qdd_max)
        if not 1e-4 <= self.dt <= 1.0:
            raise ValueError(f"dt must be in [1e-4, 1] s, got {self.dt}")
        if not 0.0 <= self.decay < 1.0:
            raise ValueError(f"decay must be in [0, 1) (per step), got {self.decay}")
        if not 0.0 <= self.zero_below < 0.1:
            raise ValueError(f"zero_below must be in [0, 0.1) rad/s, got {self.zero_below}")
        if not 0.0 <= self.v_converged:
            raise ValueError(f"v_converged must be >= 0 (cLf value; 0 disables), got {self.v_converged}")
        if self.v_converged == 0.0 and self.v_settle == 0.0:
            raise ValueError("v_converged and v_settle are both 0: no convergence test is left")
        if int(self.k_converged) != self.k_converged or self.k_converged < 1:
            raise ValueError(f"k_converged must be an integer >= 1 (frames), got {self.k_converged}")
        if not 0.0 <= self.v_settle:
            raise ValueError(f"v_settle must be >= 0 (cLf value; 0 disables), got {self.v_settle}")
        if not 0.0 < self.qd_settle < 0.5:
            raise ValueError(f"qd_settle must be in (0, 0.5) rad/s, got {self.qd_settle}")
        if int(self.k_settle) != self.k_settle or self.k_settle < 1:
            raise ValueError(f"k_settle must be an integer >= 1 (frames), got {self.k_settle}")
        if int(self.k_dwell) != self.k_dwell or not 0 <= self.k_dwell <= 1000:
            raise ValueError(f"k_dwell must be an integer in [0, 1000] (frames), got {self.k_dwell!r}")
        if not 0.0 < self.qd_dwell < 0.5:
            raise ValueError(f"qd_dwell must be in (0, 0.5) rad/s, got {self.qd_dwell}")
        if not (0.0 <= self.switch_ratio <= 10.0 and 0.0 <= self.switch_margin <= 1.0):
            raise ValueError(
                f"need 0 <= switch_ratio <= 10 and 0 <= switch_margin <= 1 (V units), got "
                f"{self.switch_ratio}, {self.switch_margin}"
            )
        if not 0.0 <= self.ioc_power <= 10.0:
            raise ValueError(f"ioc_power must be in [0, 10] (dimensionless), got {self.ioc_power}")
        if not 0.0 <= self.cluster_position_weight <= 10.0:
            raise ValueError(
                f"cluster_position_weight must be in [0, 10] (V/u units per grid cell), got "
                f"{self.cluster_position_weight}"
            )
        if not 0.0 <= self.cluster_preference_scale <= 10.0:
            raise ValueError(
                f"cluster_preference_scale must be in [0, 10] (x the median similarity), got "
                f"{self.cluster_preference_scale}"
            )
        if int(self.stall_frames) != self.stall_frames or not 0 <= self.stall_frames <= 1000:
            raise ValueError(f"stall_frames must be an integer in [0, 1000], got {self.stall_frames!r}")
        for name, lo in (("lift_frames", 1), ("hover_frames", 0)):
            v = getattr(self, name)
            if int(v) != v or not lo <= v <= 1000:
                raise ValueError(f"{name} must be an integer in [{lo}, 1000] frames, got {v!r}")
        if not (0.0 < self.stall_commanded < 10.0 and 0.0 < self.stall_follow < 1.0
                and 0.0 < self.lift_speed <= 0.25 and self.hover_release >= 0.0):
            raise ValueError(
                f"need 0 < stall_commanded < 10 rad, 0 < stall_follow < 1, 0 < lift_speed <= 0.25 m/s and "
                f"hover_release >= 0, got {self.stall_commanded}, {self.stall_follow}, {self.lift_speed}, "
                f"{self.hover_release}"
            )
        for name, lo in (("evidence_cells", 0), ("start_cells", 0), ("confirm_frames", 1)):
            v = getattr(self, name)
            if int(v) != v or not lo <= v <= 1000:
                raise ValueError(f"{name} must be an integer in [{lo}, 1000], got {v!r}")
        if not (isinstance(self.q_weight, (int, float)) and 0.0 < self.q_weight <= 1.0):
            raise ValueError(f"q_weight must be in (0, 1] (dimensionless), got {self.q_weight!r}")
        if not (isinstance(self.q_reset, (int, float)) and 0.0 < self.q_reset <= 3.15):
            raise ValueError(f"q_reset must be in (0, 3.15] rad, got {self.q_reset!r}")
        if not (isinstance(self.blank_std, (int, float)) and 0.0 <= self.blank_std <= 128.0):
            raise ValueError(f"blank_std must be a number in [0, 128] grey levels, got {self.blank_std!r}")
        if not 0.0 < self.evidence_ioc < 1.0:
            raise ValueError(f"evidence_ioc must be in (0, 1), got {self.evidence_ioc}")
        if int(self.progress_frames) != self.progress_frames or not 0 <= self.progress_frames <= 1000:
            raise ValueError(f"progress_frames must be an integer in [0, 1000], got {self.progress_frames!r}")
        if not (0.0 < self.progress_commanded < 10.0 and 0.0 < self.progress_drop < 1.0):
            raise ValueError(
                f"need 0 < progress_commanded < 10 rad and 0 < progress_drop < 1, got "
                f"{self.progress_commanded}, {self.progress_drop}"
            )
        if not 0.0 < self.track_radius <= 64.0:
            raise ValueError(f"track_radius must be in (0, 64] grid cells, got {self.track_radius}")

    @property
    def hysteresis(self) -> bool:
        return self.switch_ratio > 0.0 or self.switch_margin > 0.0


#: A step period ``dt`` outside [DT_MIN, DT_MAX] s (or not a finite number) is replaced by the nominal
#: ``ControlConfig.dt``: 0 or a negative value would freeze or invert the acceleration clamp, and a gap of
#: more than 1 s says nothing about the next 20 ms.
DT_MIN, DT_MAX = 1e-4, 1.0


def parse_overrides(items) -> dict:
    """``["v_settle=1e-3", "k_settle=25"]`` -> ``{"v_settle": 0.001, "k_settle": 25}`` (ints stay ints):
    ``ControlConfig`` field overrides as the CLIs take them (``--control FIELD=VALUE``, numbers only);
    ValueError names the item that is not one."""
    out = {}
    for item in items:
        name, sep, value = str(item).partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--control expects FIELD=VALUE, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"--control {name}: {value!r} is not a number") from None
        out[name.strip()] = int(v) if v.is_integer() and "." not in value and "e" not in value.lower() else v
    return out


def blend_q(q_est: np.ndarray | None, q_read: np.ndarray, qd_sent: np.ndarray, dt: float,
            weight: float, reset: float) -> np.ndarray:
    """The joint estimate (6,) rad after a reading ``q_read`` (6,) rad: the previous estimate ``q_est``
    moved by the command sent ``qd_sent`` (6,) rad/s over ``dt`` s, then ``weight`` of the way to the reading
    (a fixed-gain complementary filter: speedJ makes the arm follow its command). The reading itself when
    there is no estimate, when ``weight`` is 1, or when it lies more than ``reset`` rad (any joint) from the
    prediction. For noise of std s on a reading at rest the estimate's std is s * sqrt(w / (2 - w))."""
    q_read = np.asarray(q_read, float)
    if q_est is None or weight >= 1.0:
        return q_read.copy()
    pred = np.asarray(q_est, float) + np.asarray(qd_sent, float) * dt
    if float(np.max(np.abs(q_read - pred))) > reset:
        return q_read.copy()
    return pred + weight * (q_read - pred)


def step_period(dt, cfg: ControlConfig) -> tuple[float, bool]:
    """``(dt s to use, whether the given dt was replaced)``: None means the nominal ``cfg.dt``; a dt that
    is not a finite number in [DT_MIN, DT_MAX] s is replaced by ``cfg.dt``. ``enforce_limits`` caps the
    period it allows at ``cfg.dt``, so a late frame never buys a larger change of speed."""
    if dt is None:
        return cfg.dt, False
    try:
        d = float(dt)
    except (TypeError, ValueError, OverflowError):
        return cfg.dt, True
    if not (np.isfinite(d) and DT_MIN <= d <= DT_MAX):
        return cfg.dt, True
    return d, False


def enforce_limits(qd, qd_prev: np.ndarray, cfg: ControlConfig, dt: float) -> np.ndarray | None:
    """The last line of the safety contract: ``qd`` (6,) rad/s clipped to ``|qd_i| <= qd_max_i`` and to
    ``|qd_i - qd_prev_i| <= qdd_max_i * dt`` (``dt`` s, at most ``cfg.dt``), or None when ``qd`` is not six
    finite numbers (the caller stops). ``qd_prev`` is the command sent last (zero after a stop)."""
    a = np.asarray(qd, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        return None
    a = clamp_velocity(a, cfg.qd_max)
    return clamp_velocity(clamp_acceleration(a, qd_prev, cfg.qdd_max, min(float(dt), cfg.dt)), cfg.qd_max)


def momentum(u_bar_prev: np.ndarray, u_hat: np.ndarray, eta: float) -> np.ndarray:
    """``eta * u_bar_prev + (1 - eta) * u_hat`` (6,) rad/s."""
    return eta * np.asarray(u_bar_prev, float) + (1.0 - eta) * np.asarray(u_hat, float)


def apply_gain(u: np.ndarray, gain: float) -> np.ndarray:
    return gain * np.asarray(u, float)


def clamp_velocity(qd: np.ndarray, qd_max: np.ndarray) -> np.ndarray:
    """Per-joint clip to ``[-qd_max, qd_max]`` rad/s (joints clipped independently)."""
    return np.clip(np.asarray(qd, float), -qd_max, qd_max)


def clamp_acceleration(qd: np.ndarray, qd_prev: np.ndarray, qdd_max: np.ndarray, dt: float) -> np.ndarray:
    """Per-joint clip of the change from ``qd_prev`` to ``[-qdd_max * dt, qdd_max * dt]`` rad/s."""
    qd_prev = np.asarray(qd_prev, float)
    step = np.asarray(qdd_max, float) * float(dt)
    return qd_prev + np.clip(np.asarray(qd, float) - qd_prev, -step, step)


def decay(qd: np.ndarray, factor: float, zero_below: float) -> np.ndarray:
    """``factor * qd``, exactly zero once ``max |qd_i| < zero_below`` rad/s."""
    out = factor * np.asarray(qd, float)
    return np.zeros(6) if float(np.max(np.abs(out))) < zero_below else out


def _base_z_joint_velocity(T: np.ndarray, J: np.ndarray, v_z: float) -> np.ndarray:
    """Least-squares joint velocities (6,) rad/s of the body twist ``(omega, v) = (0, R^T (0, 0, v_z))``:
    the tcp translating along base z at ``v_z`` m/s without turning (``T``, ``J``: tcp pose and body
    Jacobian)."""
    twist = np.concatenate([np.zeros(3), T[:3, :3].T @ np.array([0.0, 0.0, v_z])])
    return np.linalg.lstsq(J, twist, rcond=1e-3)[0]


def lift_command(q: np.ndarray, T_flange_tcp: np.ndarray, speed: float, qd_prev: np.ndarray,
                 cfg: ControlConfig, dt: float | None = None) -> np.ndarray:
    """Joint velocities (6,) rad/s that move the tcp straight up (base +z) at ``speed`` m/s without turning
    it: the body twist ``(omega, v) = (0, R^T (0, 0, speed))`` through the body Jacobian (least squares),
    then the velocity and acceleration clamps."""
    T, J = fk_and_body_jacobian(np.asarray(q, float), T_flange_tcp)
    qd = clamp_velocity(_base_z_joint_velocity(T, J, float(speed)), cfg.qd_max)
    return clamp_acceleration(qd, qd_prev, cfg.qdd_max, cfg.dt if dt is None else float(dt))


def blocked(dq_actual: np.ndarray, dq_commanded: np.ndarray, cfg: ControlConfig) -> bool:
    """Following-error test of blocked motion over a window: ``dq_actual`` (6,) rad is how far the joints
    moved, ``dq_commanded`` (6,) rad the sum of the commands sent times their periods. True when the
    commanded displacement reached ``cfg.stall_commanded`` (inf-norm) and the progress along it,
    ``<dq_actual, dq_commanded> / |dq_commanded|^2``, stayed below ``cfg.stall_follow``."""
    c = np.asarray(dq_commanded, float)
    if float(np.max(np.abs(c))) < cfg.stall_commanded:
        return False
    return float(np.dot(np.asarray(dq_actual, float), c) / np.dot(c, c)) < cfg.stall_follow


def no_progress(dq_actual: np.ndarray, dq_commanded: np.ndarray, V: np.ndarray, cfg: ControlConfig) -> bool:
    """Progress test over a window: ``dq_actual`` (6,) rad moved, ``dq_commanded`` (6,) rad commanded,
    ``V`` (n,) the followed cluster's V_hat per frame (NaN without a target). True when the commanded
    displacement reached ``cfg.progress_commanded`` (inf-norm), the arm covered less than
    ``cfg.stall_follow`` of it, and V_hat neither fell by ``cfg.progress_drop`` (the smallest V_hat of the
    window's second half against its first half) nor reached ``cfg.v_settle``."""
    c = np.asarray(dq_commanded, float)
    if float(np.max(np.abs(c))) < cfg.progress_commanded:
        return False
    if float(np.dot(np.asarray(dq_actual, float), c) / np.dot(c, c)) >= cfg.stall_follow:
        return False
    V = np.asarray(V, float)
    h = V.size // 2
    if h < 1 or not (np.all(np.isfinite(V[:h])) and np.all(np.isfinite(V[h:]))):
        return False  # the target was lost in the window: not a stall against it
    v1, v2 = float(np.min(V[:h])), float(np.min(V[h:]))
    return v2 > cfg.v_settle and v2 > v1 - cfg.progress_drop * abs(v1)


def no_descent(qd: np.ndarray, q: np.ndarray, T_flange_tcp: np.ndarray, qd_prev: np.ndarray,
               cfg: ControlConfig, dt: float | None = None) -> np.ndarray:
    """``qd`` (6,) rad/s with the tcp's downward (base -z) velocity removed: when the tcp twist ``J qd``
    descends at ``v_z < 0`` m/s, the least-squares joint velocities of the body twist
    ``(0, R^T (0, 0, -v_z))`` are added (the rest of the motion is kept); then the velocity and
    acceleration clamps."""
    T, J = fk_and_body_jacobian(np.asarray(q, float), T_flange_tcp)
    qd = np.asarray(qd, float)
    v_z = float((T[:3, :3] @ (J[3:] @ qd))[2])  # m/s, base frame
    if v_z < 0.0:
        qd = qd + _base_z_joint_velocity(T, J, -v_z)
    qd = clamp_velocity(qd, cfg.qd_max)
    return clamp_acceleration(qd, qd_prev, cfg.qdd_max, cfg.dt if dt is None else float(dt))


def command(
    u_hat: np.ndarray | None,
    u_bar_prev: np.ndarray,
    qd_prev: np.ndarray,
    cfg: ControlConfig,
    dt: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One control step: ``(qd (6,) rad/s to send, u_bar (6,) new momentum state)``.

    ``u_hat = None`` (no target): the momentum state and the command decay by ``decay`` per step, each
    on its own: the command falls from the last one sent (``qd_prev``, within the acceleration clamp) and
    never grows. Decaying the momentum alone would not do: while an acceleration-clamped command lags a
    larger momentum state, the decayed state still lies above it and the command kept rising for a frame
    or two after the target was lost (an empty scene's phantom target: 0.9 -> 1.18 rad/s).
    The acceleration clamp uses ``dt`` (s since the previous step; ``cfg.dt`` when None).
    """
    dt = cfg.dt if dt is None else float(dt)
    qd_prev = np.asarray(qd_prev, float)
    if u_hat is None:
        u_bar = decay(u_bar_prev, cfg.decay, cfg.zero_below / cfg.gain)
        qd = clamp_acceleration(cfg.decay * qd_prev, qd_prev, cfg.qdd_max, dt)
        return (np.zeros(6) if float(np.max(np.abs(qd))) < cfg.zero_below else qd), u_bar
    u_bar = momentum(u_bar_prev, u_hat, MOMENTUM_ETA if cfg.eta is None else cfg.eta)
    qd = clamp_velocity(apply_gain(u_bar, cfg.gain), cfg.qd_max)
    return clamp_acceleration(qd, qd_prev, cfg.qdd_max, dt), u_bar
