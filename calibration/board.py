"""The ChArUco calibration board: configuration, printable image, detection, corner coordinates.

Board frame (OpenCV's): origin at the top-left corner of the chessboard area of the printed image,
x along the image columns, y along the image rows, z into the board (away from a viewer of the
printed face). The printed face therefore has outward normal ``-z``. Corner ``i`` (ChArUco id) lies
at ``corners_3d()[i]``; ids run along x first, then y.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

_DICTIONARIES = {
    name: getattr(cv2.aruco, name)
    for name in dir(cv2.aruco)
    if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int)
}


@dataclass(frozen=True)
class BoardConfig:
    """A ChArUco board. Sizes in metres; ``squares`` = (columns, rows) of chessboard squares."""

    squares: tuple = (7, 5)
    square_size: float = 0.030  # m
    marker_size: float = 0.022  # m, side of the ArUco marker inside a white square
    dictionary: str = "DICT_4X4_50"
    margin: float = 0.010  # m, white border around the chessboard area on the printed plate
    thickness: float = 0.003  # m, plate thickness (printed face above the table when lying on it)

    def __post_init__(self):
        sq = tuple(int(v) for v in self.squares)
        object.__setattr__(self, "squares", sq)
        if len(sq) != 2 or min(sq) < 3:
            raise ValueError(f"squares must be (columns, rows) with both >= 3, got {self.squares}")
        if not (0.001 <= self.square_size <= 0.5):
            raise ValueError(f"square_size must be in [0.001, 0.5] m, got {self.square_size}")
        if not (0.0 < self.marker_size < self.square_size):
            raise ValueError(
                f"marker_size must be in (0, square_size={self.square_size}) m, got {self.marker_size}"
            )
        if self.dictionary not in _DICTIONARIES:
            raise ValueError(f"dictionary must be one of cv2.aruco's DICT_* names, got {self.dictionary!r}")
        n_markers = (sq[0] * sq[1]) // 2
        dict_size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary[-1].isdigit() else 10**9
        if n_markers > dict_size:
            raise ValueError(
                f"a {sq} board needs {n_markers} markers, {self.dictionary} has only {dict_size}"
            )
        if not (0.0 <= self.margin <= 0.2):
            raise ValueError(f"margin must be in [0, 0.2] m, got {self.margin}")
        if not (0.0 <= self.thickness <= 0.05):
            raise ValueError(f"thickness must be in [0, 0.05] m, got {self.thickness}")

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the chessboard area, m."""
        return self.squares[0] * self.square_size, self.squares[1] * self.square_size

    @property
    def n_corners(self) -> int:
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    @property
    def center(self) -> np.ndarray:
        """Centre of the chessboard area in the board frame (3,), m."""
        w, h = self.size
        return np.array([w / 2.0, h / 2.0, 0.0])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["squares"] = list(self.squares)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> BoardConfig:
        return cls(**{**d, "squares": tuple(d.get("squares", cls.squares))})


def make_board(cfg: BoardConfig) -> cv2.aruco.CharucoBoard:
    dictionary = cv2.aruco.getPredefinedDictionary(_DICTIONARIES[cfg.dictionary])
    return cv2.aruco.CharucoBoard(cfg.squares, cfg.square_size, cfg.marker_size, dictionary)


def corners_3d(cfg: BoardConfig) -> np.ndarray:
    """Inner chessboard corners in the board frame (n_corners, 3), m, indexed by ChArUco id."""
    return np.asarray(make_board(cfg).getChessboardCorners(), float).reshape(-1, 3)


def outline_3d(cfg: BoardConfig) -> np.ndarray:
    """The four corners of the whole plate (including the margin) in the board frame (4, 3), m."""
    w, h = cfg.size
    m = cfg.margin
    return np.array([[-m, -m, 0.0], [w + m, -m, 0.0], [w + m, h + m, 0.0], [-m, h + m, 0.0]])


def render_board(cfg: BoardConfig, px_per_m: float) -> np.ndarray:
    """Image of the plate (chessboard area plus white margin), uint8 grey, at ``px_per_m`` pixels/m.

    The chessboard area spans exactly ``squares * square_size * px_per_m`` pixels, so that board point
    (x, y) lies at pixel-edge coordinate ``((x + margin) * px_per_m, (y + margin) * px_per_m)``.
    """
    sq_px = int(round(cfg.square_size * px_per_m))
    if sq_px < 8:
        raise ValueError(f"{px_per_m:.0f} px/m gives {sq_px} px per square; need at least 8")
    m_px = int(round(cfg.margin * sq_px / cfg.square_size))
    w_px, h_px = cfg.squares[0] * sq_px, cfg.squares[1] * sq_px
    img = make_board(cfg).generateImage((w_px, h_px), marginSize=0, borderBits=1)
    return cv2.copyMakeBorder(img, m_px, m_px, m_px, m_px, cv2.BORDER_CONSTANT, value=255)


def render_board_dpi(cfg: BoardConfig, dpi: float) -> np.ndarray:
    """Printable image at ``dpi`` dots per inch (print at 100 % scale)."""
    return render_board(cfg, dpi / 0.0254)


@dataclass
class Detection:
    """ChArUco corners found in one image: ``ids`` (N,) int, ``uv`` (N, 2) px (pixel-centre origin)."""

    ids: np.ndarray
    uv: np.ndarray
    n_markers: int = 0

    def __len__(self) -> int:
        return int(len(self.ids))


class BoardDetector:
    """Wraps ``cv2.aruco.CharucoDetector`` (with sub-pixel corner refinement)."""

    def __init__(self, cfg: BoardConfig):
        self.cfg = cfg
        self.board = make_board(cfg)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        charuco = cv2.aruco.CharucoParameters()
        charuco.minMarkers = 2
        self.detector = cv2.aruco.CharucoDetector(self.board, charuco, params)

    def detect(self, image: np.ndarray) -> Detection:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        cc, ci, _mc, mi = self.detector.detectBoard(grey)
        n_markers = 0 if mi is None else len(mi)
        if ci is None or len(ci) == 0:
            return Detection(np.zeros(0, int), np.zeros((0, 2)), n_markers)
        return Detection(np.asarray(ci, int).reshape(-1), np.asarray(cc, float).reshape(-1, 2), n_markers)


def detect(image: np.ndarray, cfg: BoardConfig) -> Detection:
    """One-shot detection (builds a detector; reuse ``BoardDetector`` for many images)."""
    return BoardDetector(cfg).detect(image)
