"""Fiducial boards: the JSON definition (**contract**), the OpenCV board, and a true-scale image.

A board JSON is one of (lengths in metres)::

    {"type": "charuco", "squares_x": 5, "squares_y": 7, "square_length": 0.04,
     "marker_length": 0.02, "dictionary": "DICT_6X6_250"}
    {"type": "grid", "markers_x": 4, "markers_y": 5, "marker_length": 0.04,
     "marker_separation": 0.01, "dictionary": "DICT_6X6_250"}

Optional keys: `"legacy_pattern": true` (ChArUco boards printed by OpenCV < 4.6 with an even
number of rows), `"first_id"` (id of the first marker; default 0).

Board frame (= OpenCV's board object points, which is what `T_cam_board` from solvePnP maps):
origin at the top-left corner of the printed image, x along the image columns (squares_x /
markers_x), y along the image rows (squares_y / markers_y), so z = x cross y points *into* the
printed face. The image of `board_image(spec, ppm)` covers exactly [0, W] x [0, H] metres:
pixel (col, row) covers x in [col/ppm, (col+1)/ppm), y in [row/ppm, (row+1)/ppm); a board point
(x, y) is at OpenCV sub-pixel coordinate (x*ppm - 0.5, y*ppm - 0.5).

Because that z points into the table for a board lying face up, the scanner works in the
"board-up" frame `T_up_board(spec)`: origin at the board centre, x along the board's x, y along
the board's -y, z up out of the printed face. Seen from above (+z_up), the image reads
normally: column -> +x_up, row -> -y_up (top edge of the image towards +y_up).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.validate import number

_TYPES = ("charuco", "grid")


@dataclass(frozen=True)
class BoardSpec:
    """A fiducial board; lengths in metres. Fields unused by a type keep their defaults."""

    type: str
    """'charuco' or 'grid'."""
    dictionary: str = "DICT_6X6_250"
    """Name of an OpenCV predefined ArUco dictionary (cv2.aruco.DICT_*)."""
    squares_x: int = 0
    squares_y: int = 0
    square_length: float = 0.0
    marker_length: float = 0.0
    markers_x: int = 0
    markers_y: int = 0
    marker_separation: float = 0.0
    legacy_pattern: bool = False
    first_id: int = 0

    def __post_init__(self) -> None:
        if self.type not in _TYPES:
            raise AppError(f"board type {self.type!r} is unknown; use one of {list(_TYPES)}")
        import cv2

        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise AppError(
                f"board dictionary {self.dictionary!r} is unknown; use an OpenCV name such as "
                "'DICT_6X6_250' or 'DICT_4X4_50'"
            )
        if self.marker_length <= 0:
            raise AppError("board marker_length must be > 0 (metres)")
        if self.type == "charuco":
            if self.squares_x < 2 or self.squares_y < 2:
                raise AppError("a charuco board needs squares_x >= 2 and squares_y >= 2")
            if not 0 < self.marker_length < self.square_length:
                raise AppError(
                    "charuco marker_length must be > 0 and smaller than square_length (metres); "
                    f"got marker_length={self.marker_length}, square_length={self.square_length}"
                )
            if self.square_length > 2.0:
                raise AppError(f"square_length {self.square_length} looks like millimetres; give metres")
        else:
            if self.markers_x < 1 or self.markers_y < 1:
                raise AppError("a grid board needs markers_x >= 1 and markers_y >= 1")
            if self.marker_separation <= 0:
                raise AppError("grid marker_separation must be > 0 (metres)")
            if self.marker_length > 2.0:
                raise AppError(f"marker_length {self.marker_length} looks like millimetres; give metres")
        if self.n_markers + self.first_id > _dictionary_size(self.dictionary):
            raise AppError(
                f"the board needs {self.n_markers} markers from id {self.first_id} but "
                f"{self.dictionary} has only {_dictionary_size(self.dictionary)}; choose a larger dictionary"
            )

    @property
    def n_markers(self) -> int:
        if self.type == "charuco":
            return (self.squares_x * self.squares_y) // 2
        return self.markers_x * self.markers_y

    def to_json(self) -> dict:
        """The contract JSON (only the keys of this type, plus non-default options)."""
        d = asdict(self)
        keys = (
            ["type", "squares_x", "squares_y", "square_length", "marker_length", "dictionary"]
            if self.type == "charuco"
            else ["type", "markers_x", "markers_y", "marker_length", "marker_separation", "dictionary"]
        )
        out = {k: d[k] for k in keys}
        if self.legacy_pattern:
            out["legacy_pattern"] = True
        if self.first_id:
            out["first_id"] = self.first_id
        return out


def _dictionary_size(name: str) -> int:
    import cv2

    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


_ALLOWED = {
    "charuco": {"type", "squares_x", "squares_y", "square_length", "marker_length", "dictionary",
                "legacy_pattern", "first_id"},
    "grid": {"type", "markers_x", "markers_y", "marker_length", "marker_separation", "dictionary",
             "first_id"},
}
_REQUIRED = {
    "charuco": ("squares_x", "squares_y", "square_length", "marker_length"),
    "grid": ("markers_x", "markers_y", "marker_length", "marker_separation"),
}


def load_board(source: str | Path | dict | BoardSpec) -> BoardSpec:
    """Read a board definition from a JSON file or a dict; AppError says what is wrong."""
    if isinstance(source, BoardSpec):
        return source
    where = "board definition"
    if isinstance(source, (str, Path)):
        path = Path(source)
        where = str(path)
        if not path.is_file():
            raise AppError(f"board file {path} does not exist; pass --board with a board JSON "
                           "(e.g. assets/boards/charuco_5x7.json)")
        try:
            source = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise AppError(f"board file {path} is not valid JSON ({e}); fix it or use "
                           "assets/boards/charuco_5x7.json as a template") from None
    if not isinstance(source, dict):
        raise AppError(f"{where}: expected a JSON object with a 'type' key")
    btype = source.get("type")
    if btype not in _TYPES:
        raise AppError(f"{where}: 'type' must be one of {list(_TYPES)}, got {btype!r}")
    unknown = set(source) - _ALLOWED[btype]
    if unknown:
        raise AppError(f"{where}: unknown keys {sorted(unknown)} for a {btype} board; "
                       f"allowed: {sorted(_ALLOWED[btype])}")
    missing = [k for k in _REQUIRED[btype] if k not in source]
    if missing:
        raise AppError(f"{where}: missing keys {missing} for a {btype} board")
    kw = dict(source)
    for k in ("squares_x", "squares_y", "markers_x", "markers_y", "first_id"):
        if k in kw:
            kw[k] = number(kw, k, f"{where} (counts are integers)", lo=0, integer=True)
    for k in ("square_length", "marker_length", "marker_separation"):
        if k in kw:
            kw[k] = number(kw, k, f"{where} (lengths in metres)", lo=0.0, lo_open=True)
    if not isinstance(kw.get("legacy_pattern", False), bool):
        raise AppError(f"{where}: 'legacy_pattern' must be true or false")
    if not isinstance(kw.get("dictionary", ""), str):
        raise AppError(f"{where}: 'dictionary' must be an OpenCV dictionary name such as 'DICT_6X6_250'")
    kw.setdefault("dictionary", "DICT_6X6_250")
    return BoardSpec(**kw)


def to_cv_board(spec: BoardSpec):
    """The OpenCV (>= 4.7 API) board object: cv2.aruco.CharucoBoard or cv2.aruco.GridBoard."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    ids = np.arange(spec.first_id, spec.first_id + spec.n_markers, dtype=np.int32)
    if spec.type == "charuco":
        board = cv2.aruco.CharucoBoard(
            (spec.squares_x, spec.squares_y), spec.square_length, spec.marker_length, dictionary, ids
        )
        if spec.legacy_pattern:
            board.setLegacyPattern(True)
        return board
    return cv2.aruco.GridBoard(
        (spec.markers_x, spec.markers_y), spec.marker_length, spec.marker_separation, dictionary, ids
    )


def board_size_m(spec: BoardSpec) -> tuple[float, float]:
    """(width along x, height along y) of the board extent in metres."""
    if spec.type == "charuco":
        return spec.squares_x * spec.square_length, spec.squares_y * spec.square_length
    return (
        spec.markers_x * spec.marker_length + (spec.markers_x - 1) * spec.marker_separation,
        spec.markers_y * spec.marker_length + (spec.markers_y - 1) * spec.marker_separation,
    )


def marker_object_corners(spec: BoardSpec) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,), corners (N, 4, 3)) of every marker in the board frame, OpenCV corner order."""
    board = to_cv_board(spec)
    return (np.asarray(board.getIds()).reshape(-1).astype(np.int64),
            np.asarray(board.getObjPoints(), dtype=np.float64).reshape(-1, 4, 3))


def charuco_object_corners(spec: BoardSpec) -> np.ndarray:
    """(M, 3) chessboard inner corners (ChArUco ids 0..M-1) in the board frame; empty for grids."""
    if spec.type != "charuco":
        return np.zeros((0, 3))
    return np.asarray(to_cv_board(spec).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def charuco_black_squares(spec: BoardSpec) -> np.ndarray:
    """(squares_y, squares_x) bool: which chessboard squares are black (those without a marker)."""
    s = spec.square_length
    centres = marker_object_corners(spec)[1].mean(axis=1)[:, :2]
    has_marker = np.zeros((spec.squares_y, spec.squares_x), bool)
    has_marker[np.floor(centres[:, 1] / s).astype(int), np.floor(centres[:, 0] / s).astype(int)] = True
    return ~has_marker


def board_image(spec: BoardSpec, px_per_metre: float) -> np.ndarray:
    """(H, W) uint8 grayscale image covering exactly the board extent at `px_per_metre`.

    Drawn from OpenCV's own marker layout (getObjPoints), so it matches the detector for every
    board type and the legacy pattern; square and marker edges land on rounded pixel boundaries
    (error <= 0.5 px). Choose px_per_metre so a marker bit spans several pixels.
    """
    import cv2

    if not px_per_metre > 0:
        raise AppError("px_per_metre must be > 0")
    w_m, h_m = board_size_m(spec)
    W, H = int(round(w_m * px_per_metre)), int(round(h_m * px_per_metre))
    if W > 30000 or H > 30000:
        raise AppError(f"board image would be {W}x{H} px; lower the resolution (dpi)")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    bits = int(dictionary.markerSize) + 2
    min_marker_px = spec.marker_length * px_per_metre
    if min_marker_px < bits:
        raise AppError(f"at {px_per_metre:.0f} px/m a marker is {min_marker_px:.1f} px wide, fewer "
                       f"than its {bits} bits; raise the resolution")
    img = np.full((H, W), 255, np.uint8)

    def px(v: float) -> int:
        return int(round(v * px_per_metre))

    ids, corners = marker_object_corners(spec)
    if spec.type == "charuco":
        # Squares that hold no marker are black: classify each square by the marker centres.
        s = spec.square_length
        for r, c in zip(*np.nonzero(charuco_black_squares(spec)), strict=False):
            img[px(r * s):px((r + 1) * s), px(c * s):px((c + 1) * s)] = 0
    for mid, cs in zip(ids, corners, strict=False):
        x0, y0 = cs[:, 0].min(), cs[:, 1].min()
        x1, y1 = cs[:, 0].max(), cs[:, 1].max()
        c0, c1, r0, r1 = px(x0), px(x1), px(y0), px(y1)
        side = max(c1 - c0, r1 - r0)
        m = cv2.aruco.generateImageMarker(dictionary, int(mid), side * 4, borderBits=1)
        img[r0:r1, c0:c1] = cv2.resize(m, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA)
    return img


def T_up_board(spec: BoardSpec) -> np.ndarray:
    """4x4 pose of the OpenCV board frame in the board-up frame (centre origin, z up).

    p_up = R p_board + t with R = diag(1, -1, -1) and t = (-W/2, H/2, 0).
    """
    w, h = board_size_m(spec)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [-w / 2.0, h / 2.0, 0.0]
    return T


DEFAULT_BOARD = Path(__file__).resolve().parents[2] / "assets" / "boards" / "charuco_5x7.json"
