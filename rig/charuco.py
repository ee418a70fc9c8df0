"""Camera intrinsic calibration from ChArUco board images, with the OpenCV 5 API only.

The board (`cv2.aruco.CharucoBoard`) is `cols` x `rows` chessboard squares of side `square_m`
with ArUco markers of side `marker_m` in the white squares. Its frame ("board"): origin at the
board's top-left outer corner, x along the columns, y along the rows (down the printed image),
z into the board (right-handed), metres; inner chessboard corner k sits at
((k % (cols - 1) + 1) * square_m, (k // (cols - 1) + 1) * square_m, 0).

Pipeline per image: `CharucoDetector.detectBoard` (markers + interpolated corners, with
OpenCV's sub-pixel refinement) -> `board.matchImagePoints` -> `cv2.calibrateCameraExtended`.
(`cv2.aruco.detectMarkers`, `interpolateCornersCharuco`, `calibrateCameraCharuco` do not exist in
OpenCV 5.) Boards with an even number of rows printed by OpenCV < 4.6 (or calib.io) need
`legacy=True`; a mismatch is silent in OpenCV (markers found, zero corners), so the rejection
reason of such a view says so.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from rig.camera import Intrinsics
from rig.errors import CameraError
from rig.geometry import make_T, rotation_from_axis_angle

# Distortion models offered: number of coefficients -> calibrateCamera flags.
_DIST_FLAGS = {
    4: cv2.CALIB_FIX_K3,
    5: 0,
    8: cv2.CALIB_RATIONAL_MODEL,
}


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: squares across (`cols`) and down (`rows`), sizes in metres, the ArUco
    dictionary by its OpenCV name (e.g. "DICT_5X5_100"), and the pre-4.6 layout flag."""

    cols: int
    rows: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.cols, int) and isinstance(self.rows, int)):
            raise CameraError(
                f"charuco board: cols and rows must be integers, got {self.cols}, {self.rows}"
            )
        if self.cols < 2 or self.rows < 2:
            raise CameraError(
                f"charuco board: needs at least 2x2 squares, got {self.cols}x{self.rows}"
            )
        if not (0 < self.marker_m < self.square_m):
            raise CameraError(
                f"charuco board: expected 0 < marker_m < square_m, got marker {self.marker_m} m, "
                f"square {self.square_m} m"
            )
        code = (
            getattr(cv2.aruco, self.dictionary, None)
            if self.dictionary.startswith("DICT_")
            else None
        )
        if not isinstance(code, int):
            raise CameraError(f"charuco board: unknown ArUco dictionary {self.dictionary!r}")
        available = cv2.aruco.getPredefinedDictionary(code).bytesList.shape[0]
        if self.n_markers > available:
            raise CameraError(
                f"charuco board: {self.cols}x{self.rows} squares need {self.n_markers} markers, "
                f"{self.dictionary} has only {available}"
            )

    @property
    def n_markers(self) -> int:
        return (self.cols * self.rows) // 2

    @property
    def n_corners(self) -> int:
        """Number of inner chessboard corners, the ChArUco corner ids 0 .. n_corners - 1."""
        return (self.cols - 1) * (self.rows - 1)

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (cached per spec)."""
        return _board(self)

    def to_dict(self) -> dict:
        return {
            "cols": self.cols,
            "rows": self.rows,
            "square_m": self.square_m,
            "marker_m": self.marker_m,
            "dictionary": self.dictionary,
            "legacy": self.legacy,
        }

    @classmethod
    def from_dict(cls, d: dict) -> CharucoBoardSpec:
        """Inverse of `to_dict`; unknown or missing keys are errors (dictionary, legacy optional)."""
        if not isinstance(d, dict):
            raise CameraError(f"charuco board: expected a mapping, got {type(d).__name__}")
        required, optional = {"cols", "rows", "square_m", "marker_m"}, {"dictionary", "legacy"}
        missing, unknown = required - d.keys(), d.keys() - required - optional
        if missing or unknown:
            raise CameraError(
                f"charuco board: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}"
            )
        return cls(**d)


@functools.lru_cache(maxsize=16)
def _board(spec: CharucoBoardSpec) -> cv2.aruco.CharucoBoard:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.square_m, spec.marker_m, dictionary)
    board.setLegacyPattern(spec.legacy)
    return board


@functools.lru_cache(maxsize=16)
def _detector(spec: CharucoBoardSpec) -> cv2.aruco.CharucoDetector:
    return cv2.aruco.CharucoDetector(_board(spec))


def board_image(
    spec: CharucoBoardSpec, px_per_square: int = 100, margin_px: int | None = None
) -> np.ndarray:
    """A printable (H, W) uint8 image of the board: `px_per_square` pixels per square and a white
    margin (default half a square). The board's top-left corner is at the pixel edge
    (margin_px, margin_px), so board point (X, Y) is at pixel
    (margin_px - 0.5 + X / square_m * px_per_square, likewise for Y) in OpenCV's convention."""
    if px_per_square < 10:
        raise CameraError(f"board_image: need at least 10 pixels per square, got {px_per_square}")
    margin = px_per_square // 2 if margin_px is None else margin_px
    size = (spec.cols * px_per_square + 2 * margin, spec.rows * px_per_square + 2 * margin)
    return spec.board().generateImage(size, marginSize=margin, borderBits=1)


def _gray8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    elif img.ndim != 2:
        raise CameraError(
            f"charuco: expected a grey (H, W) or RGB (H, W, 3) image, got {img.shape}"
        )
    if img.dtype == np.uint16:
        # Stretch to 8 bits by the actual range: 10/12-bit data in uint16 would be nearly black.
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX, dtype=cv2.CV_8U)
    elif img.dtype != np.uint8:
        raise CameraError(f"charuco: expected uint8 or uint16 pixels, got {img.dtype}")
    return img


def _detect(spec: CharucoBoardSpec, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    corners, ids, _, marker_ids = _detector(spec).detectBoard(_gray8(image))
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if corners is None or ids is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int32), n_markers
    corners = corners.reshape(-1, 2).astype(np.float64)
    return corners, ids.reshape(-1).astype(np.int32), n_markers


def detect(spec: CharucoBoardSpec, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners in one image: corners (K, 2) float64 pixels and their ids (K,) int32
    (empty when the board is not seen). Accepts grey or RGB, uint8 or uint16."""
    corners, ids, _ = _detect(spec, image)
    return corners, ids


@dataclass(frozen=True)
class CalibrationResult:
    """Intrinsic calibration: the camera, the overall RMS reprojection error (pixels), the RMS
    error per used view (pixels), the indices of the images used / rejected (with reasons), and
    the board pose per used view (`T_cam_board`, (V, 4, 4), board frame as in the module doc)."""

    intrinsics: Intrinsics
    rms_px: float
    per_view_errors_px: np.ndarray
    views_used: tuple[int, ...]
    views_rejected: tuple[int, ...]
    rejection_reasons: tuple[str, ...]
    T_cam_board: np.ndarray


def _view_points(spec: CharucoBoardSpec, image: np.ndarray, min_corners: int):
    """(object (K, 3) float32, image (K, 2) float32) of one view, or a reason it is unusable."""
    corners, ids, n_markers = _detect(spec, image)
    if len(ids) == 0 and n_markers >= 4 and spec.rows % 2 == 0:
        return (
            f"{n_markers} markers but no ChArUco corners found: the board's layout differs "
            f"(an even-row board printed by OpenCV < 4.6 needs legacy=True, or the reverse)"
        )
    if len(ids) < min_corners:
        return f"{len(ids)} ChArUco corners found, need {min_corners}"
    if spec.board().checkCharucoCornersCollinear(ids.reshape(-1, 1)):
        return "the corners found are collinear"
    # The stub asks for a sequence of arrays; OpenCV takes one (K, 1, 2) array as well.
    obj, img = spec.board().matchImagePoints(  # type: ignore[call-overload]
        corners.astype(np.float32).reshape(-1, 1, 2), ids
    )
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_T(
        rotation_from_axis_angle(np.asarray(rvec).reshape(3)), np.asarray(tvec).reshape(3)
    )


def calibrate_intrinsics(
    spec: CharucoBoardSpec,
    images: Iterable[np.ndarray],
    *,
    min_corners: int = 8,
    min_views: int = 5,
    n_dist: int = 5,
    max_view_error_px: float | None = None,
) -> CalibrationResult:
    """Calibrate K and distortion from ChArUco views (grey or RGB arrays of one size).

    Views with fewer than `min_corners` corners (or collinear ones) are rejected; fewer than
    `min_views` usable views is a CameraError. `n_dist` picks the model: 4 (k1, k2, p1, p2),
    5 (+ k3) or 8 (rational). With `max_view_error_px`, views whose RMS error exceeds it are
    dropped once and the calibration rerun.
    """
    if n_dist not in _DIST_FLAGS:
        raise CameraError(f"calibrate_intrinsics: n_dist must be 4, 5 or 8, got {n_dist}")
    if min_corners < 4:
        raise CameraError(
            f"calibrate_intrinsics: min_corners must be at least 4, got {min_corners}"
        )
    size: tuple[int, ...] | None = None
    used: list[int] = []
    objs: list[np.ndarray] = []
    imgs: list[np.ndarray] = []
    rejected: dict[int, str] = {}
    for index, image in enumerate(images):
        shape = np.asarray(image).shape[:2]
        if size is None:
            size = shape
        elif shape != size:
            raise CameraError(
                f"calibrate_intrinsics: image {index} is {shape[1]}x{shape[0]}, "
                f"the first was {size[1]}x{size[0]}"
            )
        view = _view_points(spec, image, min_corners)
        if isinstance(view, str):
            rejected[index] = view
            continue
        used.append(index)
        objs.append(view[0])
        imgs.append(view[1])
    if size is None:
        raise CameraError("calibrate_intrinsics: no images given")
    fit = _calibrate(objs, imgs, size, used, rejected, min_views, n_dist)
    if max_view_error_px is not None:
        keep = fit[3] <= max_view_error_px
        if not keep.all():
            for i in np.flatnonzero(~keep):
                rejected[used[i]] = f"RMS error {fit[3][i]:.2f} px > {max_view_error_px} px"
            used = [u for u, k in zip(used, keep) if k]
            objs = [o for o, k in zip(objs, keep) if k]
            imgs = [p for p, k in zip(imgs, keep) if k]
            fit = _calibrate(objs, imgs, size, used, rejected, min_views, n_dist)
    rms, K, dist, per_view, poses = fit
    h, w = size
    intrinsics = Intrinsics(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(dist[:n_dist]))
    order = sorted(rejected)
    return CalibrationResult(
        intrinsics=intrinsics,
        rms_px=float(rms),
        per_view_errors_px=per_view,
        views_used=tuple(used),
        views_rejected=tuple(order),
        rejection_reasons=tuple(rejected[i] for i in order),
        T_cam_board=poses,
    )


def _calibrate(
    objs: list[np.ndarray],
    imgs: list[np.ndarray],
    size: tuple[int, ...],
    used: list[int],
    rejected: dict[int, str],
    min_views: int,
    n_dist: int,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(RMS px, K, distortion, per-view RMS px, board poses) of the views, or CameraError."""
    if len(objs) < min_views:
        first = "; ".join(f"image {i}: {r}" for i, r in sorted(rejected.items())[:3])
        raise CameraError(
            f"calibrate_intrinsics: {len(objs)} usable views, need at least {min_views}"
            + (f" ({first})" if first else "")
        )
    h, w = size
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    # The stub does not allow None for K and the distortion, which OpenCV then creates.
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(  # type: ignore[call-overload]
        objs, imgs, (w, h), None, None, flags=_DIST_FLAGS[n_dist], criteria=criteria
    )
    poses = np.stack([_pose(r, t) for r, t in zip(rvecs, tvecs)])
    return rms, K, np.asarray(dist).reshape(-1), np.asarray(per_view).reshape(-1), poses


def estimate_board_pose(
    spec: CharucoBoardSpec, intrinsics: Intrinsics, image: np.ndarray, min_corners: int = 6
) -> tuple[np.ndarray, float]:
    """Pose of the board in a calibrated camera, `T_cam_board` (4, 4), and the RMS
    reprojection error (pixels) of its corners. CameraError if fewer than `min_corners` corners
    (or collinear ones) are found."""
    view = _view_points(spec, image, max(min_corners, 4))
    if isinstance(view, str):
        raise CameraError(f"estimate_board_pose: {view}")
    obj, img = view
    ok, rvec, tvec = cv2.solvePnP(
        obj, img, intrinsics.K, intrinsics.dist_array, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        raise CameraError("estimate_board_pose: solvePnP found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, intrinsics.dist_array, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intrinsics.K, intrinsics.dist_array)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return _pose(rvec, tvec), rms
