"""The scene sampler's settings (``SceneConfig``), apart from the simulator so that configs holding one
(``lyrn_train.datagen.DatagenConfig``) import without pybullet. ``lyrn_runtime.sim.scene`` documents the
options and uses them; it re-exports ``SceneConfig``."""

from __future__ import annotations

from dataclasses import dataclass

MAX_MUGS = 4


@dataclass(frozen=True)
class SceneConfig:
    """Scene sampler and physics settings (metres, radians, seconds)."""

    n_mugs: tuple = (1, 4)  # inclusive range when reset() gets n_mugs=None
    n_clutter: tuple = (0, 6)
    workspace_x: tuple = (-0.16, 0.16)  # mug centres, base frame
    workspace_y: tuple = (-0.62, -0.38)
    clutter_x: tuple = (-0.36, 0.36)  # distractor centres
    clutter_y: tuple = (-0.78, -0.26)
    gap: float = 0.008  # m, minimum free space between footprints
    mug_edge_band: float = 0.0  # m; > 0: every mug centre within this of the workspace's boundary
    mug_max_gap: float = 0.0  # m; > 0: each mug after the first at most this (body to body) from another
    randomize: bool = True  # master switch of the four factors below (False: all off, the fixed look)
    randomize_colors: bool = True  # mug, table, floor, wall, arm and distractor colours (off: fixed ones)
    randomize_texture: bool = True  # the table texture (off: plain)
    noise_textures: bool = False  # noise textures on table, floor, wall and distractors (own stream)
    randomize_light: bool = True  # light direction, colour and coefficients (off: ``camera.Lighting()``)
    randomize_camera: bool = True  # the rendering camera's pose jitter (off: the calibration pose)
    mug_hue: tuple = (0.0, 1.0)  # HSV ranges of the mug colour (one colour for all mugs of a scene)
    mug_saturation: tuple = (0.0, 0.9)
    mug_value: tuple = (0.35, 1.0)
    light_dir_xy: tuple = (-1.0, 1.0)  # x and y of the light direction (base frame, not normalised)
    light_dir_z: tuple = (0.6, 1.5)  # its z (up): small values give grazing light
    light_color: tuple = (0.85, 1.0)  # each of r, g, b
    light_ambient: tuple = (0.35, 0.7)  # TinyRenderer coefficients
    light_diffuse: tuple = (0.3, 0.7)
    light_specular: tuple = (0.0, 0.3)
    camera_jitter_pos: float = 0.005  # m, std of the camera position jitter per axis
    camera_jitter_rot: float = 0.004  # rad, std of the camera rotation jitter per axis
    camera_offset_pos: float = 0.0  # m, rendering camera moved by exactly this (random direction per scene)
    camera_offset_rot: float = 0.0  # rad, and turned by exactly this about its centre (random axis)
    camera_perturb_pos: float = 0.0  # m, rendering camera moved by up to this (uniform, random direction)
    camera_perturb_rot: float = 0.0  # rad, and turned by up to this about its centre (uniform, random axis)
    shadows: bool = False  # TinyRenderer shadows double the render time
    time_step: float = 1.0 / 500.0  # s, physics step
    solver_iterations: int = 50
    collision_margin: float = 0.0  # m, in_collision reports pairs closer than this

    def __post_init__(self):
        lo, hi = self.n_mugs
        if not (0 <= lo <= hi <= MAX_MUGS):
            raise ValueError(f"n_mugs range must lie in [0, {MAX_MUGS}], got {self.n_mugs}")
        lo, hi = self.n_clutter
        if not (0 <= lo <= hi <= 6):
            raise ValueError(f"n_clutter range must lie in [0, 6], got {self.n_clutter}")
        for name in ("workspace_x", "workspace_y", "clutter_x", "clutter_y"):
            a, b = getattr(self, name)
            if not a < b:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(a, b)}")
        if not (0.0 < self.time_step <= 0.01):
            raise ValueError(f"time_step must be in (0, 0.01] s, got {self.time_step}")
        if not (0.0 <= self.camera_jitter_pos <= 0.05 and 0.0 <= self.camera_jitter_rot <= 0.05):
            raise ValueError(
                "camera jitter must be in [0, 0.05] (m, rad), got "
                f"{self.camera_jitter_pos}, {self.camera_jitter_rot}"
            )
        if self.solver_iterations < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {self.solver_iterations}")
        ranges = [("mug_hue", 0, 1), ("mug_saturation", 0, 1), ("mug_value", 0, 1), ("light_dir_xy", -5, 5),
                  ("light_dir_z", 0.01, 5), ("light_color", 0, 1), ("light_ambient", 0, 1),
                  ("light_diffuse", 0, 2), ("light_specular", 0, 2)]
        for name, lo, hi in ranges:
            a, b = getattr(self, name)
            if not (lo <= a <= b <= hi):
                raise ValueError(f"{name} must be (low, high) with {lo} <= low <= high <= {hi}, got {(a, b)}")
        if not (0.0 <= self.camera_offset_pos <= 0.1 and 0.0 <= self.camera_offset_rot <= 0.2):
            raise ValueError(
                "camera offset must be in [0, 0.1] m and [0, 0.2] rad, got "
                f"{self.camera_offset_pos}, {self.camera_offset_rot}"
            )
        if not (0.0 <= self.camera_perturb_pos <= 0.1 and 0.0 <= self.camera_perturb_rot <= 0.1):
            raise ValueError(
                "camera perturbation must be in [0, 0.1] m and [0, 0.1] rad, got "
                f"{self.camera_perturb_pos}, {self.camera_perturb_rot}"
            )
        half = min(self.workspace_x[1] - self.workspace_x[0], self.workspace_y[1] - self.workspace_y[0]) / 2
        if not (0.0 <= self.mug_edge_band < half):
            raise ValueError(f"mug_edge_band must be in [0, {half:.3f}) m (half the workspace), "
                             f"got {self.mug_edge_band}")
        if self.mug_max_gap != 0.0 and not (self.gap < self.mug_max_gap <= 0.2):
            raise ValueError(f"mug_max_gap must be 0 (off) or in ({self.gap}, 0.2] m (above gap), "
                             f"got {self.mug_max_gap}")
