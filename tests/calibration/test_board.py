import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from calibration.board import BoardConfig, BoardDetector, corners_3d, render_board
from calibration.cli import calibrate


def test_config_validation():
    with pytest.raises(ValueError, match="marker_size"):
        BoardConfig(marker_size=0.04)
    with pytest.raises(ValueError, match="dictionary"):
        BoardConfig(dictionary="DICT_NOPE")
    with pytest.raises(ValueError, match="squares"):
        BoardConfig(squares=(2, 5))
    with pytest.raises(ValueError, match="markers"):
        BoardConfig(squares=(20, 20), dictionary="DICT_4X4_50")
    assert BoardConfig.from_dict(BoardConfig().to_dict()) == BoardConfig()


def test_detection_matches_board_frame():
    """Corner ids and pixels agree with corners_3d under the board frame convention of render_board."""
    cfg = BoardConfig()
    px_per_m = 3000.0
    img = render_board(cfg, px_per_m)
    det = BoardDetector(cfg).detect(cv2.copyMakeBorder(img, 50, 50, 50, 50, cv2.BORDER_CONSTANT, value=255))
    assert len(det) == cfg.n_corners
    m_px = round(cfg.margin * px_per_m)
    expected = corners_3d(cfg)[det.ids, :2] * px_per_m + m_px + 50 - 0.5  # pixel-centre origin
    np.testing.assert_allclose(det.uv, expected, atol=0.3)


def test_board_command_writes_png(tmp_path):
    out = tmp_path / "board.png"
    r = CliRunner().invoke(calibrate, ["board", "-o", str(out), "--dpi", "300"])
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    cfg = BoardConfig()
    assert abs(img.shape[1] - (cfg.size[0] + 2 * cfg.margin) / 0.0254 * 300) < 3
    assert len(BoardDetector(cfg).detect(img)) == cfg.n_corners
