"""The per-reset look of the scene: colours, table and noise textures, lighting, the rendering camera's
pose (jitter, perturbation, fixed error) and the parked bodies made invisible. ``lyrn_runtime.sim.scene``
documents the options; the draws come in a fixed order whatever the options (stable seeds).

``SceneRandomization`` is a part of ``SimScene``: it reads the scene's ``p``, ``client``, ``config``,
``calib``, ``seed``, ``camera``, its static bodies, textures and pools.
"""

from __future__ import annotations

import numpy as np

from lyrn_runtime.sim.camera import Lighting

_CAMERA_OFFSET_TAG = 31  # the rendering-camera error's stream: default_rng([scene seed, tag])
_CAMERA_PERTURB_TAG = 47  # the rendering camera's per-scene perturbation: default_rng([scene seed, tag])
_TEXTURE_TAG = 53  # the noise textures' draws (noise_textures)


class SceneRandomization:
    """Colours, textures, lighting and rendering-camera pose of a reset (a part of ``SimScene``)."""

    def _randomize(self, rng: np.random.Generator) -> None:
        """Colours, table texture, lighting and camera pose jitter, each by its switch and range (drawn
        even when off, in the same order, for stable seeds), then the rendering camera's fixed error."""
        cfg = self.config
        draws = {
            "mug": _hsv_rgba(rng.uniform(*cfg.mug_hue), rng.uniform(*cfg.mug_saturation),
                             rng.uniform(*cfg.mug_value)),
            "table": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.0, 0.4), rng.uniform(0.55, 1.0)),
            "tex": int(rng.integers(-1, len(self.textures))),
            "floor": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0, 0.5), rng.uniform(0.2, 0.8)),
            "wall": _hsv_rgba(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.4, 0.95)),
            "arm": rng.uniform(0.55, 0.85),
            "clutter": [
                _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.3, 1), rng.uniform(0.3, 1)) for _ in range(6)
            ],
            "light_dir": (rng.uniform(*cfg.light_dir_xy), rng.uniform(*cfg.light_dir_xy),
                          rng.uniform(*cfg.light_dir_z)),
            "light_col": tuple(rng.uniform(*cfg.light_color, 3)),
            "ambient": rng.uniform(*cfg.light_ambient),
            "diffuse": rng.uniform(*cfg.light_diffuse),
            "specular": rng.uniform(*cfg.light_specular),
            "cam_dp": rng.normal(0, cfg.camera_jitter_pos, 3),
            "cam_dr": rng.normal(0, cfg.camera_jitter_rot, 3),
        }
        on = cfg.randomize
        self._apply_colors(draws if on and cfg.randomize_colors else None,
                           draws["tex"] if on and cfg.randomize_texture else -1)
        if on and cfg.randomize_texture and cfg.noise_textures:
            self._apply_noise_textures(np.random.default_rng([int(self.seed), _TEXTURE_TAG]))
        if on and cfg.randomize_light:
            self.camera.lighting = Lighting(draws["light_dir"], draws["light_col"], draws["ambient"],
                                            draws["diffuse"], draws["specular"], cfg.shadows)
        else:
            self.camera.lighting = Lighting(shadow=cfg.shadows)
        self.camera.T_base_cam = self._render_pose(draws if on and cfg.randomize_camera else None)

    def _render_pose(self, draws: dict | None) -> np.ndarray | None:
        """The pose the frames are rendered from: the calibration pose with the jitter of ``draws`` (None:
        none), then the perturbation (an angle uniform in ``[0, camera_perturb_rot]`` about a random axis
        through the camera centre and a distance uniform in ``[0, camera_perturb_pos]`` along a random
        direction) and the fixed error (``camera_offset_rot`` and ``camera_offset_pos``, random axis and
        direction), each from a stream of the scene's own; None when it is the calibration pose itself."""
        cfg = self.config
        moves = (cfg.camera_offset_pos, cfg.camera_offset_rot, cfg.camera_perturb_pos, cfg.camera_perturb_rot)
        if draws is None and not any(moves):
            return None
        from scipy.spatial.transform import Rotation

        T = np.array(self.calib.T_base_cam)
        if draws is not None:
            T[:3, :3] = Rotation.from_rotvec(draws["cam_dr"]).as_matrix() @ T[:3, :3]
            T[:3, 3] += draws["cam_dp"]
        if cfg.camera_perturb_pos or cfg.camera_perturb_rot:
            r = np.random.default_rng([int(self.seed), _CAMERA_PERTURB_TAG])
            axis, direction = (v / np.linalg.norm(v) for v in r.normal(size=(2, 3)))
            angle, distance = r.uniform(0.0, cfg.camera_perturb_rot), r.uniform(0.0, cfg.camera_perturb_pos)
            T[:3, :3] = Rotation.from_rotvec(angle * axis).as_matrix() @ T[:3, :3]
            T[:3, 3] += distance * direction
        if cfg.camera_offset_pos or cfg.camera_offset_rot:
            r = np.random.default_rng([int(self.seed), _CAMERA_OFFSET_TAG])
            axis, direction = (v / np.linalg.norm(v) for v in r.normal(size=(2, 3)))
            T[:3, :3] = Rotation.from_rotvec(cfg.camera_offset_rot * axis).as_matrix() @ T[:3, :3]
            T[:3, 3] += cfg.camera_offset_pos * direction
        return T

    def _hide_parked(self) -> None:
        """Make the parked bodies transparent: TinyRenderer skips bodies of alpha 0, and although the parked
        ones lie outside the view it transforms their vertices on every frame (2.3 ms of a 13 ms frame at
        224x134 with the full pool; the pixels are the same). ``_apply_colors`` restores the active ones."""
        pb_, c = self.p, self.client
        for body in self.mug_pool[len(self.active_mugs) :]:
            self.mug_model.set_color(body, (1.0, 1.0, 1.0, 0.0))
        active = {cl.body for cl in self.active_clutter}
        for cl in self.clutter_pool:
            if cl.body not in active:
                pb_.changeVisualShape(cl.body, -1, rgbaColor=(1.0, 1.0, 1.0, 0.0), physicsClientId=c)

    def _apply_noise_textures(self, rng: np.random.Generator) -> None:
        """``noise_textures``: the table's texture drawn again from the table and noise textures (or plain),
        a noise texture on the floor, the wall and each active distractor (tinted by its colour). Mugs and
        added objects stay plain."""
        pb_, c, pool = self.p, self.client, self.noise_textures
        table = self.textures + pool
        k = int(rng.integers(-1, len(table)))
        tex = table[k] if k >= 0 else -1
        pb_.changeVisualShape(self.table_id, -1, textureUniqueId=tex, physicsClientId=c)
        for body in [self.floor_id, self.wall_id] + [cl.body for cl in self.active_clutter]:
            pb_.changeVisualShape(body, -1, textureUniqueId=pool[int(rng.integers(len(pool)))],
                                  physicsClientId=c)

    def _apply_colors(self, d: dict | None, tex: int) -> None:
        """The colours of ``d`` (None: the fixed ones) and the table texture ``tex`` (-1: plain)."""
        pb_, c = self.p, self.client
        mug = d["mug"] if d else (0.85, 0.85, 0.85, 1.0)
        self._mug_rgba = tuple(float(v) for v in mug)
        for body in self.mug_pool:
            self.mug_model.set_color(body, mug)
        pb_.changeVisualShape(
            self.table_id,
            -1,
            rgbaColor=d["table"] if d else (0.8, 0.7, 0.55, 1.0),
            textureUniqueId=self.textures[tex] if tex >= 0 else -1,
            physicsClientId=c,
        )
        pb_.changeVisualShape(
            self.floor_id, -1, rgbaColor=d["floor"] if d else (0.4, 0.4, 0.4, 1), physicsClientId=c
        )
        pb_.changeVisualShape(
            self.wall_id, -1, rgbaColor=d["wall"] if d else (0.8, 0.8, 0.8, 1), physicsClientId=c
        )
        g = d["arm"] if d else 0.7
        for j in self.arm_joints:
            pb_.changeVisualShape(self.robot_id, j, rgbaColor=(g, g + 0.01, g + 0.03, 1.0), physicsClientId=c)
        for k, cl in enumerate(self.active_clutter):
            rgba = d["clutter"][k] if d else cl.rgba
            pb_.changeVisualShape(cl.body, -1, rgbaColor=rgba, physicsClientId=c)


def _hsv_rgba(h: float, s: float, v: float) -> tuple:
    import colorsys

    return (*colorsys.hsv_to_rgb(h, s, v), 1.0)
