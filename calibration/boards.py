"""Calibration targets: chessboards and ChArUco boards, their geometry, detection and texture.

Board frame (both kinds): origin at the top-left outer corner of the printed pattern, x along
the columns (to the right on the print), y along the rows (down on the print), z = x cross y, so
z points into the board, away from someone looking at the printed face. Units: metres.
This is the frame OpenCV (>= 4.6) uses for ChArUco object points; for chessboards the inner
corners are at ((c + 1) * square, (r + 1) * square, 0) of a board with one border square.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tdcr.calibration_file import CalibrationError

ARUCO_DICTS = {n[len("DICT_"):]: getattr(cv2.aruco, n) for n in dir(cv2.aruco) if n.startswith("DICT_")}


@dataclass(frozen=True)
class BoardSpec:
    """A planar target. kind: "chessboard" (inner corners cols x rows) or "charuco" (squares)."""

    kind: str = "charuco"
    cols: int = 7                 # charuco: squares across; chessboard: inner corners across
    rows: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022       # charuco only
    dictionary: str = "5X5_100"   # charuco only: cv2.aruco.DICT_<name>

    def __post_init__(self):
        if self.kind not in ("chessboard", "charuco"):
            raise CalibrationError(f"board kind must be 'chessboard' or 'charuco', got {self.kind!r}")
        if self.cols < 2 or self.rows < 2:
            raise CalibrationError(f"board needs at least 2x2 (got {self.cols}x{self.rows})")
        if not self.square_m > 0:
            raise CalibrationError(f"board square size must be > 0 m, got {self.square_m}")
        if self.kind == "charuco":
            if self.dictionary not in ARUCO_DICTS:
                raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r}")
            if not 0 < self.marker_m < self.square_m:
                raise CalibrationError(
                    f"ChArUco marker size {self.marker_m} m must be in (0, square {self.square_m} m)")

    # -- geometry ---------------------------------------------------------------------------

    @property
    def size_m(self) -> tuple[float, float]:
        """Printed pattern width and height (chessboards: with one border square each side)."""
        if self.kind == "charuco":
            return self.cols * self.square_m, self.rows * self.square_m
        return (self.cols + 1) * self.square_m, (self.rows + 1) * self.square_m

    def corner_points(self) -> np.ndarray:
        """[N, 3] board-frame positions of all corners the detector can report, id order."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        pts = np.stack([(c.ravel() + 1) * self.square_m, (r.ravel() + 1) * self.square_m,
                        np.zeros(c.size)], axis=1)
        return pts

    def charuco(self):
        if self.kind != "charuco":
            raise CalibrationError("not a ChArUco board")
        d = cv2.aruco.getPredefinedDictionary(ARUCO_DICTS[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, d)

    # -- texture ----------------------------------------------------------------------------

    def texture(self, px_per_square: int = 80) -> np.ndarray:
        """Grey uint8 image of the printed pattern (exactly size_m, no margin).

        Pixel (u, v) (centre convention) shows board point ((u + 0.5) * s, (v + 0.5) * s, 0)
        with s = square_m / px_per_square.
        """
        if self.kind == "charuco":
            w, h = self.cols * px_per_square, self.rows * px_per_square
            return self.charuco().generateImage((w, h), marginSize=0, borderBits=1)
        sq = np.indices((self.rows + 1, self.cols + 1)).sum(axis=0) % 2
        img = np.where(sq == 0, 0, 255).astype(np.uint8)
        return np.kron(img, np.ones((px_per_square, px_per_square), dtype=np.uint8))

    def detector(self) -> "BoardDetector":
        return BoardDetector(self)


@dataclass
class Detection:
    """Corners of one view: image points [N, 2] (px), their board points [N, 3] and ids [N]."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


class BoardDetector:
    """Finds a board's corners in an image (sub-pixel), returning only complete, trusted views."""

    def __init__(self, spec: BoardSpec, min_corners: int | None = None) -> None:
        self.spec = spec
        self._points = spec.corner_points()
        n_all = len(self._points)
        self.min_corners = min_corners if min_corners is not None else (
            n_all if spec.kind == "chessboard" else max(6, n_all // 3))
        if spec.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            params.tryRefineMarkers = True
            det_params = cv2.aruco.DetectorParameters()
            det_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self._charuco = cv2.aruco.CharucoDetector(spec.charuco(), params, det_params)

    def detect(self, image: np.ndarray) -> Detection | None:
        gray = _gray(image)
        if self.spec.kind == "chessboard":
            return self._detect_chessboard(gray)
        corners, ids, _, _ = self._charuco.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.ravel().astype(int)
        obj = self._points[ids]
        if len(ids) >= 4 and _collinear(obj):
            return None
        pts = self._refine(gray, corners.reshape(-1, 2).astype(np.float32), obj)
        return Detection(pts.astype(np.float64), obj, ids)

    def _refine(self, gray: np.ndarray, pts: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """Sub-pixel refinement with a window as large as the white gap between a ChArUco
        corner and the nearest marker allows (the detector's default window is a fixed size:
        too small on a near board, reaching into the markers on a far one)."""
        if len(pts) < 2:
            return pts
        d_img = np.linalg.norm(pts[:, None] - pts[None], axis=2)
        d_obj = np.linalg.norm(obj[:, None, :2] - obj[None, :, :2], axis=2)
        near = (d_obj > 0) & (d_obj < 1.5 * self.spec.square_m)
        if not near.any():
            return pts
        px_per_m = float(np.median(d_img[near] / d_obj[near]))
        gap_px = 0.5 * (self.spec.square_m - self.spec.marker_m) * px_per_m
        half = int(np.clip(np.floor(0.6 * gap_px), 2, 6))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
        out = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2).copy(), (half, half), (-1, -1), crit)
        return out.reshape(-1, 2)

    def _detect_chessboard(self, gray: np.ndarray) -> Detection | None:
        pattern = (self.spec.cols, self.spec.rows)
        # the classic detector (as OpenCV's tutorial) refined to sub-pixel; the sector-based
        # detector, slower but robust to blur and uneven light, when that fails
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        ok, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
        if ok:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
        else:
            ok, corners = cv2.findChessboardCornersSB(
                gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
            if not ok:
                return None
        pts = corners.reshape(-1, 2).astype(np.float64)
        pts = _canonical_chessboard_order(pts, self.spec.cols, self.spec.rows)
        return Detection(pts, self._points.copy(), np.arange(len(pts)))


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.dtype != np.uint8:
        raise CalibrationError(f"expected a uint8 image, got {image.dtype}")
    return image


def _collinear(obj: np.ndarray) -> bool:
    centred = obj[:, :2] - obj[:, :2].mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return s[1] < 1e-6 * max(s[0], 1e-12)


def _canonical_chessboard_order(pts: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """OpenCV may report a chessboard starting from either end (a 180 degree symmetry for
    odd x even patterns can't be told apart). Pick the order whose first corner is nearest the
    image's top-left, so a given physical view always gets the same board frame (and poses in a
    sequence do not flip)."""
    grid = pts.reshape(rows, cols, 2)
    candidates = [grid, grid[::-1, ::-1]]
    if cols == rows:
        candidates += [np.rot90(grid, k) for k in (1, 3)]

    def key(g):
        x_axis = g[0, -1] - g[0, 0]          # along a row
        y_axis = g[-1, 0] - g[0, 0]          # along a column
        handed = x_axis[0] * y_axis[1] - x_axis[1] * y_axis[0]   # > 0: same handedness as image
        return (handed <= 0, g[0, 0].sum())

    best = min(candidates, key=key)
    return np.ascontiguousarray(best).reshape(-1, 2)
