"""Calibration boards: the spec (ChArUco or plain checkerboard), its 3D corners, and detection in images.

Board frame: origin at the outer top-left corner of the printed board, x along the columns
(to the right as printed), y along the rows (down as printed), z = x × y into the board; metres.
A ChArUco corner id is OpenCV's (row-major over the inner corners); a checkerboard's corner ids
are row-major over its inner corners too, ordered so that the square between corners 0, 1, c and
c + 1 (c inner corners per row) is black, like the top-left square of the printed board.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from streamcap.toml_file import read_toml

BOARD_KINDS = ("charuco", "checkerboard")
# dictionaries tried when the spec's finds no marker, to name the one the board was printed with
COMMON_DICTIONARIES = ("DICT_4X4_50", "DICT_5X5_100", "DICT_6X6_250", "DICT_7X7_250", "DICT_ARUCO_ORIGINAL",
                       "DICT_APRILTAG_36h11")
MIN_CORNERS = 6


class BoardError(ValueError):
    """A board spec that cannot describe a board, or a board that does not match its spec."""


@dataclass(frozen=True)
class BoardSpec:
    """kind "charuco" | "checkerboard"; squares (columns, rows) of squares; square_m, marker_m side
    lengths in metres (marker_m: ChArUco only); dictionary: an OpenCV ArUco dictionary name."""

    kind: str
    squares: tuple[int, int]
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        where = f"board spec {self.describe()}"
        if self.kind not in BOARD_KINDS:
            raise BoardError(f"{where}: kind: expected one of {BOARD_KINDS}, got {self.kind!r}")
        cols, rows = self.squares
        if int(cols) != cols or int(rows) != rows or cols < 3 or rows < 3:
            raise BoardError(f"{where}: squares: expected two integers >= 3 (columns x rows of squares), got {self.squares}")
        if not (np.isfinite(self.square_m) and 1e-3 <= self.square_m <= 2.0):
            raise BoardError(f"{where}: square size: expected metres in [0.001, 2], got {self.square_m} "
                             "(a size in millimetres? 40 mm is 0.04)")
        if self.kind == "charuco":
            if not (np.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
                raise BoardError(f"{where}: marker size: expected metres, > 0 and smaller than the square ({self.square_m}), "
                                 f"got {self.marker_m}")
            if not hasattr(cv2.aruco, self.dictionary) or not self.dictionary.startswith("DICT_"):
                raise BoardError(f"{where}: dictionary: unknown ArUco dictionary {self.dictionary!r}; e.g. {COMMON_DICTIONARIES}")
            needed = (cols * rows) // 2
            size = _dictionary_size(self.dictionary)
            if needed > size:
                raise BoardError(f"{where}: {cols}x{rows} squares need {needed} markers, {self.dictionary} has {size}")
        elif (cols + rows) % 2 == 0:
            raise BoardError(f"{where}: a {cols}x{rows} checkerboard looks the same turned by 180 degrees, so cameras "
                             "disagree on its corner order; use one odd and one even number of squares (e.g. 9x6) or a ChArUco board")

    def describe(self) -> str:
        cols, rows = self.squares
        extra = f", marker {self.marker_m} m, {self.dictionary}" if self.kind == "charuco" else ""
        return f"{self.kind} {cols}x{rows} squares of {self.square_m} m{extra}"

    @property
    def inner_corners(self) -> tuple[int, int]:
        """(columns, rows) of inner corners."""
        return self.squares[0] - 1, self.squares[1] - 1

    @property
    def num_corners(self) -> int:
        c, r = self.inner_corners
        return c * r

    def object_points(self) -> np.ndarray:
        """(num_corners, 3) corner positions in the board frame (metres), indexed by corner id."""
        c, r = self.inner_corners
        j, i = np.mgrid[1 : r + 1, 1 : c + 1]
        return np.stack([i.ravel() * self.square_m, j.ravel() * self.square_m, np.zeros(c * r)], axis=-1)

    def outline(self) -> np.ndarray:
        """(4, 3) outer corners of the board in the board frame."""
        w, h = self.squares[0] * self.square_m, self.squares[1] * self.square_m
        return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=np.float64)

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(int(s) for s in self.squares), self.square_m, self.marker_m, dictionary)

    def image(self, pixels_per_square: int) -> np.ndarray:
        """The printed board as a grey uint8 image (rows * pps, cols * pps), no margin."""
        cols, rows = self.squares
        size = (cols * pixels_per_square, rows * pixels_per_square)
        if self.kind == "charuco":
            return self.charuco_board().generateImage(size, marginSize=0, borderBits=1)
        j, i = np.mgrid[0:rows, 0:cols]
        squares = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        return np.kron(squares, np.ones((pixels_per_square, pixels_per_square), dtype=np.uint8))


def _dictionary_size(name: str) -> int:
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


def parse_squares(text: str) -> tuple[int, int]:
    """"7x5" -> (7, 5)."""
    parts = text.lower().split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise BoardError(f"squares {text!r}: expected COLUMNSxROWS of squares, e.g. 7x5") from None
    return cols, rows


def load_board(path: str | Path) -> BoardSpec:
    """A board spec from a TOML file: kind, squares = [cols, rows], square_m, marker_m, dictionary."""
    path = Path(path)
    data = read_toml(path, "board file", BoardError)
    data = data.get("board", data)
    known = {"kind", "squares", "square_m", "marker_m", "dictionary"}
    unknown = set(data) - known
    if unknown:
        raise BoardError(f"{path}: unknown key(s) {sorted(unknown)}; expected some of {sorted(known)}")
    for key in ("kind", "squares", "square_m"):
        if key not in data:
            raise BoardError(f"{path}: {key}: missing")
    squares = data["squares"]
    if not (isinstance(squares, list) and len(squares) == 2 and all(isinstance(s, int) for s in squares)):
        raise BoardError(f"{path}: squares: expected [columns, rows] of squares, got {squares!r}")
    try:
        return BoardSpec(kind=data["kind"], squares=(squares[0], squares[1]), square_m=float(data["square_m"]),
                         marker_m=float(data.get("marker_m", 0.0)), dictionary=str(data.get("dictionary", "DICT_4X4_50")))
    except BoardError as e:
        raise BoardError(f"{path}: {e}") from None


@dataclass(frozen=True)
class BoardView:
    """The board seen in one image: ids (n,) corner ids, corners (n, 2) distorted pixels."""

    ids: np.ndarray
    corners: np.ndarray


class BoardDetector:
    """Finds the board of a spec in grey or BGR images."""

    def __init__(self, spec: BoardSpec, min_corners: int = MIN_CORNERS):
        self.spec = spec
        self.min_corners = min_corners
        if spec.kind == "charuco":
            self._charuco = cv2.aruco.CharucoDetector(spec.charuco_board())

    def detect(self, image: np.ndarray) -> BoardView | None:
        """The board's corners in image, or None when fewer than min_corners are found."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.spec.kind == "charuco":
            corners, ids, _, _ = self._charuco.detectBoard(grey)
            if ids is None or len(ids) < self.min_corners:
                return None
            return BoardView(ids=ids.ravel().astype(np.int64), corners=corners.reshape(-1, 2).astype(np.float64))
        return self._checkerboard(grey)

    def _checkerboard(self, grey: np.ndarray) -> BoardView | None:
        pattern = self.spec.inner_corners
        found, corners = cv2.findChessboardCornersSB(grey, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        c, r = pattern
        grid = corners.reshape(r, c, 2).astype(np.float64)
        # OpenCV may start from any outer corner and run either way along the rows: the printed face
        # is what the camera sees, so its x -> y turn is clockwise in the image (y down), as on the print
        dx, dy = grid[0, -1] - grid[0, 0], grid[-1, 0] - grid[0, 0]
        if dx[0] * dy[1] - dx[1] * dy[0] < 0:
            grid = grid[:, ::-1]
        # then only a half turn is left, which the colours decide (odd + even squares): the first inner square is black
        quad = grid[[0, 0, 1, 1], [0, 1, 1, 0]].astype(np.float32)
        mask = np.zeros(grey.shape, dtype=np.uint8)
        cv2.fillConvexPoly(mask, np.round(quad).astype(np.int32), 255)
        inside = grey[mask > 0]
        if inside.size and inside.mean() > _ring_mean(grey, quad):
            grid = grid[::-1, ::-1]
        corners = np.ascontiguousarray(grid.reshape(-1, 2))
        return BoardView(ids=np.arange(len(corners)), corners=corners)

    def diagnose(self, images: list[np.ndarray]) -> str:
        """Why the board is not found in these images: what markers or boards are there instead."""
        if self.spec.kind == "checkerboard":
            c, r = self.spec.inner_corners
            for image in images:
                grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                if cv2.findChessboardCornersSB(grey, (r, c))[0]:
                    return f"a checkerboard with {r}x{c} inner corners is there: the spec's squares look swapped (give {self.spec.squares[1]}x{self.spec.squares[0]})"
            return f"no checkerboard with {c}x{r} inner corners found: is the board in view, sharp and lit, and are the squares right?"
        counts = {}
        for name in dict.fromkeys((self.spec.dictionary,) + COMMON_DICTIONARIES):
            det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
            n = n_flipped = 0
            ids_seen: set[int] = set()
            for image in images:
                grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                _, ids, _ = det.detectMarkers(grey)
                n += 0 if ids is None else len(ids)
                ids_seen |= set() if ids is None else set(ids.ravel().tolist())
                _, ids_f, _ = det.detectMarkers(cv2.flip(grey, 1))
                n_flipped += 0 if ids_f is None else len(ids_f)
            counts[name] = (n, n_flipped, ids_seen)
        n, n_flipped, ids_seen = counts[self.spec.dictionary]
        board_ids = set(range(len(self.spec.charuco_board().getIds())))
        if n_flipped > max(2 * n, 3):
            return f"its markers are readable only in the mirrored image: the board is mirrored (printed or seen in a mirror)"
        if n:
            outside = sorted(ids_seen - board_ids)
            if outside:
                return (f"{self.spec.dictionary} markers with ids {outside[:8]} are seen, beyond the {len(board_ids)} markers of a "
                        f"{self.spec.squares[0]}x{self.spec.squares[1]} board: the squares in the spec are too few")
            return (f"{n} {self.spec.dictionary} markers are seen but too few board corners: check the squares "
                    f"({self.spec.squares[0]}x{self.spec.squares[1]}) and the marker/square sizes")
        others = [name for name, (k, _, _) in counts.items() if k >= 3 and name != self.spec.dictionary]
        if others:
            return f"no {self.spec.dictionary} marker, but {others[0]} markers are seen: the spec's dictionary looks wrong"
        return "no ArUco marker of any common dictionary is seen: is the board in view, sharp and lit?"


def _ring_mean(grey: np.ndarray, quad: np.ndarray) -> float:
    """Mean intensity of the board around a quad: the midpoint between black and white squares."""
    x0, y0 = np.floor(quad.min(0)).astype(int)
    x1, y1 = np.ceil(quad.max(0)).astype(int)
    w, h = x1 - x0, y1 - y0
    patch = grey[max(0, y0 - h) : y1 + h + 1, max(0, x0 - w) : x1 + w + 1]
    return float(patch.mean()) if patch.size else 127.5
