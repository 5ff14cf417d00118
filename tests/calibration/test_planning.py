"""View planning: every planned move keeps the arm and the board above the table along moveJ's joint-space
line, and the elbow stays in the range a joint move can reach."""

import numpy as np

from calibration.board import BoardConfig
from calibration.planning import PlanConfig, default_T_flange_board, path_clear, plan_views
from lyrn_runtime.calibration_file import load
from lyrn_runtime.kinematics import Q_HOME, joint_frames


def _setup():
    from importlib.resources import files

    calib = load(files("lyrn_runtime") / "default_sim_camera.json")
    board = BoardConfig()
    return calib, board, default_T_flange_board(board)


def test_path_clear_rejects_a_move_that_sweeps_through_the_table():
    _, board, T_fb = _setup()
    low = Q_HOME + np.array([0.0, 1.2, 0.0, 0.0, 0.0, 0.0])  # shoulder down: the forearm below the table
    assert min(F[2, 3] for F in joint_frames(low)[2:]) < 0.0
    assert not path_clear(Q_HOME, low, T_fb, board, 0.05)
    assert path_clear(Q_HOME, Q_HOME + 0.05, T_fb, board, 0.05)
    assert not path_clear(Q_HOME, Q_HOME, T_fb, board, 0.05, path_ok=lambda q: False)


def test_planned_views_keep_every_move_clear_and_the_elbow_in_range():
    calib, board, T_fb = _setup()
    cfg = PlanConfig(n_views=10, seed=3)
    qs = plan_views(calib, board, T_fb, cfg)
    assert len(qs) == 10
    prev = Q_HOME
    for q in qs:  # checked densely and by hand, independently of path_clear's sampling
        assert -np.pi <= q[2] < np.pi
        for s in np.linspace(0.0, 1.0, 200):
            frames = joint_frames(prev + s * (q - prev))
            assert min(F[2, 3] for F in frames[2:]) > calib.table_height + 0.03
        prev = q


def test_first_unsafe_move_names_the_move_and_skips_an_unknown_start():
    from calibration.planning import first_unsafe_move

    _, board, T_fb = _setup()
    low = Q_HOME + np.array([0.0, 1.2, 0.0, 0.0, 0.0, 0.0])
    up = [Q_HOME + 0.05, Q_HOME + 0.1]
    assert first_unsafe_move(Q_HOME, up, T_fb, board, 0.05) is None
    assert first_unsafe_move(low, up, T_fb, board, 0.05) == 0  # from the arm's present pose
    assert first_unsafe_move(None, [low, Q_HOME], T_fb, board, 0.05) == 1
    assert first_unsafe_move(Q_HOME, [Q_HOME, low], T_fb, board, 0.05) == 1
