"""Camera calibration: the intrinsics ``K`` and distortion ``D`` from views of a chessboard.

OpenCV does the geometry; lapsight picks the views, checks them and says what it did:

1. **Views**: image files, a folder of images or a video, at most ``max_views`` of them spread
   evenly (:class:`CalibrationImages`).
2. **Corners** (:func:`find_board`): ``cv2.findChessboardCornersSB`` finds the board (its time
   stays bounded on frames without one, unlike ``cv2.findChessboardCorners``), then
   ``cv2.cornerSubPix`` refines every corner in a window sized to that view's squares: 0.4 x the
   smallest corner spacing, 5 to 23 px wide. On rendered boards with known corners
   (``tests/boards.py``) the refinement halves the error of SB's own estimate (0.16 -> 0.07 px
   RMS); on OpenCV's sample photographs it lowers the calibration's RMS from 0.22 to 0.17 px,
   where the fixed 11 x 11 px window of OpenCV's sample drags the corners of the view with the
   smallest squares to a 1.2 px error.
3. **Calibration** (:func:`calibrate_camera`): ``cv2.fisheye.calibrate`` (RECOMPUTE_EXTRINSIC |
   FIX_SKEW | CHECK_COND) for the fisheye model, ``cv2.calibrateCamera`` with the 5 coefficients
   k1 k2 p1 p2 k3 for the pinhole model.
4. **Views it cannot use** are dropped, each with its reason: the board not found; an image of
   another size; corners outside the image or on a line; a view whose RMS reprojection error is
   over 3 x the median and over 1 px (the worst one at a time, then the calibration runs again);
   a view OpenCV's calibration fails with. For the last, OpenCV 5's own pointer is not enough:
   ``CALIB_CHECK_COND`` names the first view whose pose fails under intrinsics the real culprit
   may already have spoilt, and the other failures (``InitExtrinsics``) name none. So on a
   failure each view is left out in turn and the one whose absence gives the best calibration is
   dropped. Fewer than :data:`MIN_VIEWS` usable views is a :class:`CalibrationError`.

:func:`update_rig_camera` then puts the result into a rig's ``[camera]`` (see docs/formats.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from lapsight.camera import CameraModel, FisheyeCamera, PinholeCamera
from lapsight.errors import LapsightError, RigError, SourceError
from lapsight.rig import CameraConfig, CameraModelName, Rig, load_rig
from lapsight.sources.video import IMAGE_SUFFIXES, FrameSource

__all__ = [
    "DEFAULT_MAX_VIEWS",
    "MIN_VIEWS",
    "Board",
    "BoardView",
    "CalibrationError",
    "CalibrationImages",
    "CameraCalibration",
    "InputImage",
    "RigUpdate",
    "ViewResult",
    "calibrate_camera",
    "detect_boards",
    "find_board",
    "open_rig_for_update",
    "update_rig_camera",
]

DEFAULT_MAX_VIEWS = 40
MIN_VIEWS = 3
# A view is an outlier when its RMS error is over OUTLIER_FACTOR x the median and OUTLIER_MIN_PX.
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 1.0
# A chessboard calibration usually reaches well under 0.5 px; above this the result is suspect.
HIGH_RMS_PX = 1.0
# Boards whose planes all lie within this angle of one another pin down neither the focal length
# nor the distortion well (Zhang's method needs the tilt to differ between views).
MIN_TILT_SPREAD_DEG = 15.0

# cornerSubPix's half window: this share of the smallest corner spacing, within these bounds (px).
# A half window past half the spacing reaches the neighbouring corners' edges and gets pulled.
_SUBPIX_SHARE = 0.4
_SUBPIX_HALF_MIN, _SUBPIX_HALF_MAX = 2, 11
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
_FISHEYE_FLAGS = (
    cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
    | cv2.fisheye.CALIB_FIX_SKEW
    | cv2.fisheye.CALIB_CHECK_COND
)
# Corners whose smaller principal spread is under this share of the larger lie on a line.
_MIN_SPREAD_RATIO = 0.01
_MAX_NAMES_SHOWN = 5
_MAX_CV_MESSAGE = 110

ProgressFn = Callable[[int, int], None]


class CalibrationError(LapsightError):
    """A calibration that cannot be made from the views given (too few usable views, no board)."""

    exit_code = 1


# --------------------------------------------------------------------------------------------
# The board
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Board:
    """A chessboard with ``cols`` x ``rows`` inner corners (the points where four squares meet: a
    board of 10 x 7 squares has 9 x 6) and squares ``square_mm`` millimetres wide.

    ``cols`` counts the corners along a row of the board's frame (its x axis), ``rows`` along a
    column (y). Raises CalibrationError for fewer than 3 corners either way or a square that is
    not a positive length."""

    cols: int
    rows: int
    square_mm: float = 25.0

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise CalibrationError(
                f"a chessboard needs at least 3 x 3 inner corners, got {self.cols}x{self.rows}"
            )
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise CalibrationError(
                f"the chessboard's squares must be a positive number of millimetres wide, got "
                f"{self.square_mm!r}"
            )

    @classmethod
    def parse(cls, text: str, square_mm: float = 25.0) -> Board:
        """A board from ``"COLSxROWS"`` inner corners, e.g. ``"9x6"``; CalibrationError if not."""
        parts = text.strip().lower().split("x")
        try:
            cols, rows = (int(p) for p in parts)
        except ValueError:
            raise CalibrationError(
                f"expected the board's inner corners as COLSxROWS, e.g. 9x6 for a board of "
                f"10 x 7 squares, got {text!r}"
            ) from None
        return cls(cols, rows, square_mm)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(cols, rows)``, OpenCV's ``patternSize``."""
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """The inner corners in the board's frame, (cols * rows, 3) float64 mm, z = 0, row by row
        (corner (i, j) at (i * square_mm, j * square_mm, 0)), the order OpenCV's finders use."""
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        xy = np.stack([i.ravel(), j.ravel()], axis=1) * float(self.square_mm)
        return np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1)

    def __str__(self) -> str:
        return f"{self.cols}x{self.rows}"


# --------------------------------------------------------------------------------------------
# Views: image files, a folder, a video
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class InputImage:
    """One candidate view: its ``name`` (the image's file name, or "frame N" of a video) and the
    uint8 image, BGR (H, W, 3) or grey (H, W); ``image`` is None when it could not be decoded,
    and ``error`` says why."""

    name: str
    image: np.ndarray | None
    error: str | None = None


def _evenly(n: int, k: int) -> list[int]:
    """At most ``k`` of the indices 0..n-1, spread evenly, first and last included."""
    if n <= k:
        return list(range(n))
    return sorted({round(x) for x in np.linspace(0, n - 1, k)})


def _is_image_file(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


class CalibrationImages:
    """The views to calibrate from: ``sources`` is one or more image files, one folder of images
    (sorted by name) or one video file. At most ``max_views`` are used, spread evenly over the
    images or the video's frames.

    Iterate it for :class:`InputImage` objects; ``len()`` is how many it yields (a video that ends
    before its announced frame count yields fewer). ``total`` is the number of candidates (images
    or frames) and ``description`` says in words what is used. Raises SourceError for paths that
    do not exist, a folder without images, a mix of images and other things, or a video OpenCV
    cannot open.
    """

    def __init__(
        self, sources: Sequence[str | Path] | str | Path, max_views: int = DEFAULT_MAX_VIEWS
    ) -> None:
        if isinstance(sources, str | Path):
            sources = [sources]
        paths = [Path(s) for s in sources]
        if max_views < MIN_VIEWS:
            raise CalibrationError(
                f"max_views must be at least {MIN_VIEWS} (a calibration needs {MIN_VIEWS} "
                f"views), got {max_views}"
            )
        if not paths:
            raise SourceError(
                "nothing to calibrate from: give image files, a folder of images or a video"
            )
        self._video: Path | None = None
        self._frames: list[int] = []
        self._files: list[Path] = []
        if len(paths) == 1 and paths[0].is_dir():
            folder = paths[0]
            files = FrameSource(folder).files or []  # SourceError when it holds no images
            self._files = [files[i] for i in _evenly(len(files), max_views)]
            self.total = len(files)
            self.description = self._describe(len(self._files), f"images in {folder}")
        elif len(paths) == 1 and not _is_image_file(paths[0]):
            self._video = paths[0]
            with FrameSource(self._video) as src:  # SourceError when OpenCV cannot open it
                count = src.frame_count
            if count is None:  # the container does not say: count by decoding
                with FrameSource(self._video) as src:
                    count = sum(1 for _ in src)
            self._frames = _evenly(count, max_views)
            self.total = count
            self.description = self._describe(len(self._frames), f"frames of {self._video}")
        else:
            for p in paths:
                if not p.exists():
                    raise SourceError(f"{p}: no such file")
                if p.is_dir():
                    raise SourceError(
                        f"{p}: a folder among other inputs; give image files, one folder of "
                        "images or one video"
                    )
                if not _is_image_file(p):
                    raise SourceError(
                        f"{p}: not an image ({', '.join(sorted(IMAGE_SUFFIXES))}); give image "
                        "files, one folder of images or one video"
                    )
            self._files = [paths[i] for i in _evenly(len(paths), max_views)]
            self.total = len(paths)
            self.description = self._describe(len(self._files), "images")

    def _describe(self, used: int, what: str) -> str:
        if used == self.total:
            return f"{used} {what}"
        return f"{used} of the {self.total} {what}, spread evenly"

    def __len__(self) -> int:
        return len(self._frames) if self._video is not None else len(self._files)

    def __iter__(self) -> Iterator[InputImage]:
        if self._video is None:
            for path in self._files:
                image = cv2.imread(str(path), cv2.IMREAD_COLOR)
                error = None if image is not None else "cannot decode the image"
                yield InputImage(path.name, image, error)
            return
        wanted = set(self._frames)
        last = self._frames[-1] if self._frames else -1
        with FrameSource(self._video) as src:
            for frame in src:
                if frame.index in wanted:
                    yield InputImage(f"frame {frame.index}", frame.image, frame.error)
                if frame.index >= last:
                    break


# --------------------------------------------------------------------------------------------
# Corners
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BoardView:
    """One view's detection: its ``name``; ``corners_px`` (cols * rows, 2) float64, the inner
    corners in raw pixels, row by row, or None when there are none (``reason`` says why);
    ``image_size`` (width, height) px, None when the image could not be decoded."""

    name: str
    corners_px: np.ndarray | None
    image_size: tuple[int, int] | None
    reason: str | None = None


def _subpix_half_window(grid: np.ndarray) -> int:
    """cornerSubPix's half window for corners ``grid`` (rows, cols, 2) px: a share of the
    smallest spacing between neighbouring corners, so the window holds only this corner's edges."""
    along = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    across = np.linalg.norm(np.diff(grid, axis=0), axis=2).min()
    half = int(_SUBPIX_SHARE * min(along, across))
    return max(_SUBPIX_HALF_MIN, min(_SUBPIX_HALF_MAX, half))


def find_board(image: np.ndarray, board: Board) -> np.ndarray | None:
    """The ``board``'s inner corners in ``image`` (uint8, BGR or grey): (cols * rows, 2) float64
    raw pixels, row by row, refined to sub-pixel; None when the whole board is not found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCornersSB(
        grey, board.pattern_size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found or corners is None:
        return None
    corners = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2)
    half = _subpix_half_window(corners.reshape(board.rows, board.cols, 2))
    refined = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return np.asarray(refined, np.float64).reshape(-1, 2)


def detect_boards(
    images: Iterable[InputImage], board: Board, progress: ProgressFn | None = None
) -> list[BoardView]:
    """Find the board in every image, in order; ``progress(done, total)`` after each (total is
    ``len(images)`` when it has one, else 0)."""
    total = len(images) if isinstance(images, Sized) else 0
    views: list[BoardView] = []
    for done, item in enumerate(images, start=1):
        if item.image is None:
            views.append(BoardView(item.name, None, None, item.error or "cannot decode the image"))
        else:
            height, width = item.image.shape[:2]
            corners = find_board(item.image, board)
            reason = None if corners is not None else f"the {board} board is not found"
            views.append(BoardView(item.name, corners, (width, height), reason))
        if progress is not None:
            progress(done, total)
    return views


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ViewResult:
    """How one view served the calibration: ``used`` or not; ``rms_px``, its RMS reprojection
    error in pixels (for a view dropped as an outlier, its error then; NaN when it never took
    part); ``reason`` why it was dropped (None when used)."""

    name: str
    used: bool
    rms_px: float
    reason: str | None = None


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """A calibrated camera.

    ``model`` "fisheye" or "pinhole"; the image ``width`` x ``height`` px; ``K`` (3, 3) float64,
    the camera matrix in pixels; ``D`` float64, (4,) k1 k2 k3 k4 for the fisheye model or (5,)
    k1 k2 p1 p2 k3 for the pinhole model; ``rms_px`` the RMS reprojection error over every corner
    of the views used (sqrt of the mean squared pixel distance); ``views`` one ViewResult per
    input view, in input order; ``board``; ``notes``, one line each: what was dropped after
    calibrating and why, and warnings.
    """

    model: CameraModelName
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    rms_px: float
    views: tuple[ViewResult, ...]
    board: Board
    notes: tuple[str, ...] = ()

    @property
    def used_views(self) -> tuple[ViewResult, ...]:
        return tuple(v for v in self.views if v.used)

    @property
    def dropped_views(self) -> tuple[ViewResult, ...]:
        return tuple(v for v in self.views if not v.used)

    def camera(self) -> CameraModel:
        """The calibrated camera as a lapsight camera model."""
        return _camera(self.model, self.width, self.height, self.K, self.D)

    def camera_config(self) -> CameraConfig:
        """The rig's ``[camera]`` for this calibration, without a pose."""
        K = self.K
        return CameraConfig(
            model=self.model,
            width=self.width,
            height=self.height,
            # Rebuilt from the five parameters so the fixed entries are exactly what rigs require.
            K=(
                (float(K[0, 0]), float(K[0, 1]), float(K[0, 2])),
                (0.0, float(K[1, 1]), float(K[1, 2])),
                (0.0, 0.0, 1.0),
            ),
            D=tuple(float(d) for d in self.D),
        )


def _camera(model: str, width: int, height: int, K: np.ndarray, D: np.ndarray) -> CameraModel:
    cls = FisheyeCamera if model == "fisheye" else PinholeCamera
    return cls(width, height, K, D)


@dataclass(frozen=True, slots=True)
class _Fit:
    """One calibration run: K (3, 3), D, per-view RMS errors (n,) px, overall RMS px, and the
    boards' normals in the camera frame (n, 3), unit vectors."""

    K: np.ndarray
    D: np.ndarray
    errors_px: np.ndarray
    rms_px: float
    normals: np.ndarray


class _FitError(Exception):
    """OpenCV raised, or gave a camera no rig can hold; ``str()`` says which, in one line."""


def _cv_message(exc: cv2.error) -> str:
    """OpenCV's message without its file and line, on one short line."""
    text = getattr(exc, "err", None) or str(exc)
    text = " ".join(text.replace(">", " ").split())
    return text if len(text) <= _MAX_CV_MESSAGE else text[: _MAX_CV_MESSAGE - 3] + "..."


def _fit(model: str, obj: np.ndarray, points: list[np.ndarray], size: tuple[int, int]) -> _Fit:
    """Calibrate from the corner arrays ``points`` (each (N, 2) px) of board points ``obj``."""
    n = len(points)
    try:
        if model == "fisheye":
            # (1, N, 3) and (1, N, 2) per view: the layout cv2.fisheye accepts in 4.x and 5.x.
            # K and D None (estimated from scratch), as cv2.calibrateCamera takes them: OpenCV's
            # stubs for cv2.fisheye want arrays there, so only its result is typed here.
            calibrate: Callable[
                ...,
                tuple[float, np.ndarray, np.ndarray, Sequence[np.ndarray], Sequence[np.ndarray]],
            ] = cv2.fisheye.calibrate
            _, K, D, rvecs, tvecs = calibrate(
                [obj.reshape(1, -1, 3)] * n,
                [p.reshape(1, -1, 2) for p in points],
                size,
                None,
                None,
                flags=_FISHEYE_FLAGS,
                criteria=_CALIB_CRITERIA,
            )
        else:
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(
                [obj] * n, points, size, None, None, flags=0, criteria=_CALIB_CRITERIA
            )
    except cv2.error as exc:
        raise _FitError(f"OpenCV: {_cv_message(exc)}") from None
    K = np.asarray(K, np.float64).reshape(3, 3)
    D = np.asarray(D, np.float64).ravel()
    width, height = size
    if not (np.isfinite(K).all() and np.isfinite(D).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise _FitError("it gave a camera matrix without positive, finite focal lengths")
    if not (0 <= K[0, 2] < width and 0 <= K[1, 2] < height):
        raise _FitError(
            f"it put the principal point at ({K[0, 2]:.0f}, {K[1, 2]:.0f}), outside the image"
        )
    cam = _camera(model, width, height, K, D)
    sq_err = np.empty(n)
    normals = np.empty((n, 3))
    for i, (uv, rvec, tvec) in enumerate(zip(points, rvecs, tvecs, strict=True)):
        R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
        X_cam = obj @ R.T + np.asarray(tvec, np.float64).reshape(3)
        sq_err[i] = np.mean(np.sum((cam.project(X_cam) - uv) ** 2, axis=1))
        normals[i] = R[:, 2]
    if not np.isfinite(sq_err).all():
        raise _FitError("its reprojection errors are not finite")
    # Every view has the same number of corners, so the overall mean is the mean of the views'.
    return _Fit(K, D, np.sqrt(sq_err), float(np.sqrt(sq_err.mean())), normals)


def _tilt_spread_deg(normals: np.ndarray) -> float:
    """The largest angle between two boards' planes, degrees (a board's two faces are alike)."""
    cos = np.clip(np.abs(normals @ normals.T), 0.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def _names(names: Sequence[str]) -> str:
    shown = ", ".join(names[:_MAX_NAMES_SHOWN])
    return shown + (", ..." if len(names) > _MAX_NAMES_SHOWN else "")


def _degenerate(corners: np.ndarray) -> bool:
    """Corners (N, 2) that lie (nearly) on a line or on a point: no pose can come from them."""
    spread = np.linalg.svd(corners - corners.mean(axis=0), compute_uv=False)
    return not spread[0] > 0 or spread[1] / spread[0] < _MIN_SPREAD_RATIO


class _Views:
    """The bookkeeping of which views are in use, which were dropped, why, and what was said."""

    def __init__(self, views: Sequence[BoardView]) -> None:
        self.views = views
        self.reason: dict[int, str] = {}
        self.rms: dict[int, float] = {}
        self.notes: list[str] = []

    def drop(self, i: int, reason: str, rms_px: float = math.nan) -> None:
        self.reason[i] = reason
        self.rms[i] = rms_px

    @property
    def active(self) -> list[int]:
        return [i for i in range(len(self.views)) if i not in self.reason]


def calibrate_camera(
    views: Sequence[BoardView], board: Board, model: CameraModelName
) -> CameraCalibration:
    """Calibrate the ``model`` camera from the board's ``views`` (see the module's steps).

    Raises CalibrationError when the board is never found, or fewer than MIN_VIEWS views are
    left to calibrate from, or OpenCV cannot calibrate from them, with what was found and what
    to do.
    """
    if model not in ("fisheye", "pinhole"):
        raise CalibrationError(f"the camera model must be fisheye or pinhole, got {model!r}")
    found = [i for i, v in enumerate(views) if v.corners_px is not None]
    if not found:
        raise CalibrationError(
            f"the {board} chessboard is not found in any of the {len(views)} views"
            f"{' (' + _names([v.name for v in views]) + ')' if views else ''}: --board counts "
            "the inner corners, where four squares meet (a board of 10 x 7 squares is 9x6); "
            "check it, and that the whole board with a white border is in view, sharp and "
            "evenly lit"
        )
    book = _Views(views)
    for i, v in enumerate(views):
        if v.corners_px is None:
            book.drop(i, v.reason or "no corners")
    width, height = views[found[0]].image_size or (0, 0)
    obj = board.object_points()
    for i in found:
        v = views[i]
        corners = np.asarray(v.corners_px, np.float64)
        if v.image_size != (width, height):
            w, h = v.image_size or (0, 0)
            book.drop(i, f"it is {w}x{h}, the other views are {width}x{height}")
        elif corners.shape != (len(obj), 2):
            book.drop(i, f"it has {len(corners)} corners, the {board} board has {len(obj)}")
        elif not (
            np.isfinite(corners).all()
            and (corners >= -0.5).all()
            and (corners[:, 0] < width - 0.5).all()
            and (corners[:, 1] < height - 0.5).all()
        ):
            book.drop(i, "its corners are not all inside the image")
        elif _degenerate(corners):
            book.drop(i, "its corners lie on a line")
    points = {i: np.asarray(views[i].corners_px, np.float64) for i in book.active}

    def fit(active: list[int]) -> _Fit:
        return _fit(model, obj, [points[i] for i in active], (width, height))

    def too_few(active: list[int]) -> CalibrationError:
        by_reason: dict[str, list[str]] = {}
        for i in sorted(book.reason):
            by_reason.setdefault(book.reason[i], []).append(views[i].name)
        why = "; ".join(f"{reason}: {_names(names)}" for reason, names in by_reason.items())
        if len(why) > 300:
            why = why[:297] + "..."
        return CalibrationError(
            f"only {len(active)} of the {len(views)} views can be used"
            f"{f' (dropped: {why})' if why else ''}; a calibration needs at least {MIN_VIEWS} "
            "and is good from about 10: add views with the whole board in sight, tilted and "
            "spread over the image, its corners included"
        )

    result: _Fit | None = None
    while True:
        active = book.active
        if len(active) < MIN_VIEWS:
            raise too_few(active)
        if result is None:
            try:
                result = fit(active)
            except _FitError as failure:
                culprit, result = _blame(fit, active, failure, model)
                name = views[culprit].name
                book.drop(culprit, f"the {model} calibration fails with it ({failure})")
                book.notes.append(
                    f"{name}: dropped, the {model} calibration fails with it ({failure}); "
                    f"calibrated again without it"
                )
                continue
        errors = result.errors_px
        median = float(np.median(errors))
        worst = int(np.argmax(errors))
        e = float(errors[worst])
        if e > OUTLIER_FACTOR * median and e > OUTLIER_MIN_PX:
            name = views[active[worst]].name
            if len(active) > MIN_VIEWS:
                book.drop(
                    active[worst],
                    f"an outlier: RMS {e:.2f} px, over {OUTLIER_FACTOR:g} x the median "
                    f"{median:.2f} px",
                    e,
                )
                book.notes.append(
                    f"{name}: dropped as an outlier (RMS {e:.2f} px, over {OUTLIER_FACTOR:g} x "
                    f"the median {median:.2f} px: blurred, or a board that moved or bent?); "
                    "calibrated again without it"
                )
                result = None
                continue
            book.notes.append(
                f"{name} is an outlier (RMS {e:.2f} px, median {median:.2f} px) but is kept: "
                f"without it fewer than {MIN_VIEWS} views would be left"
            )
        break

    spread = _tilt_spread_deg(result.normals)
    if spread < MIN_TILT_SPREAD_DEG:
        book.notes.append(
            f"the boards' planes differ by at most {spread:.0f} deg between views, too little to "
            "pin down the focal length and the distortion: add views with the board tilted up to "
            "about 45 deg, both ways about both axes"
        )
    if result.rms_px > HIGH_RMS_PX:
        book.notes.append(
            f"the RMS error {result.rms_px:.2f} px is high for a chessboard (usually under "
            f"0.5 px): check --model ({model}), --board ({board}) and that the board is flat"
        )
    rms_of = dict(zip(active, result.errors_px.tolist(), strict=True))
    view_results = tuple(
        ViewResult(v.name, True, rms_of[i])
        if i in rms_of
        else ViewResult(v.name, False, book.rms.get(i, math.nan), book.reason.get(i))
        for i, v in enumerate(views)
    )
    K, D = result.K.copy(), result.D.copy()
    K.setflags(write=False)
    D.setflags(write=False)
    return CameraCalibration(
        model=model,
        width=int(width),
        height=int(height),
        K=K,
        D=D,
        rms_px=result.rms_px,
        views=view_results,
        board=board,
        notes=tuple(book.notes),
    )


def _blame(
    fit: Callable[[list[int]], _Fit], active: list[int], failure: _FitError, model: str
) -> tuple[int, _Fit]:
    """The view whose absence lets the calibration succeed with the lowest RMS, and that fit.

    OpenCV's messages do not say reliably which view is to blame (see the module docstring), so
    each view is left out in turn: one calibration per view, only when a calibration failed."""
    best: tuple[int, _Fit] | None = None
    if len(active) > MIN_VIEWS:
        for i in active:
            try:
                trial = fit([j for j in active if j != i])
            except _FitError:
                continue
            if best is None or trial.rms_px < best[1].rms_px:
                best = (i, trial)
    if best is None:
        raise CalibrationError(
            f"the {model} calibration fails with these {len(active)} views ({failure}), and "
            "leaving out any one of them does not help: check --model and --board, and add "
            "views with the whole board in sight, tilted and spread over the image"
        )
    return best


# --------------------------------------------------------------------------------------------
# The rig
# --------------------------------------------------------------------------------------------


def open_rig_for_update(path: str | Path) -> Rig:
    """The rig at ``path``, to write a calibration into; RigError saying how to make one when
    there is no file (the rig also needs the pad and the instruments, which a camera calibration
    cannot give)."""
    if not Path(path).exists():
        raise RigError(
            f"{path}: no such rig file; a camera calibration is written into an existing rig, "
            "which also describes the pad and the instruments: start from the rig.toml that "
            "'lapsight synth --out DIR' writes (or write one as docs/formats.md describes), "
            "then run this again"
        )
    return load_rig(path)


@dataclass(frozen=True, slots=True)
class RigUpdate:
    """A rig with a calibration's ``[camera]``: the new ``rig``; ``pose_dropped`` is True when
    the old rig's ``rvec``/``tvec`` were removed because they were for other intrinsics;
    ``notes`` say what changed beyond K and D, one line each."""

    rig: Rig
    pose_dropped: bool
    notes: tuple[str, ...]


def update_rig_camera(rig: Rig, calibration: CameraCalibration) -> RigUpdate:
    """``rig`` with its ``[camera]`` replaced by ``calibration``'s model, size, K and D; the pad,
    the instruments and the tracking parameters stay. A pose (rvec, tvec) is kept only when the
    intrinsics did not change: it was estimated with them."""
    old = rig.camera
    new = calibration.camera_config()
    notes: list[str] = []
    if (old.width, old.height) != (new.width, new.height):
        notes.append(
            f"the rig's camera was {old.width}x{old.height}; it is now {new.width}x{new.height}, "
            "the size of the calibration views: track videos of that size"
        )
    if old.model != new.model:
        notes.append(f"the camera model changed from {old.model} to {new.model}")
    same = (old.model, old.width, old.height, old.K, old.D) == (
        new.model,
        new.width,
        new.height,
        new.K,
        new.D,
    )
    pose_dropped = old.has_pose and not same
    if old.has_pose and same:
        new = replace(new, rvec=old.rvec, tvec=old.tvec)
    if pose_dropped:
        notes.append(
            "the rig's camera pose (rvec, tvec) was estimated with the old intrinsics and has "
            "been removed: find it again with 'lapsight calibrate pose'"
        )
    return RigUpdate(replace(rig, camera=new), pose_dropped, tuple(notes))
