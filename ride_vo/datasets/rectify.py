"""Stereo rectification (OpenCV), computed once per sequence.

:class:`Rectification` wraps ``cv2.stereoRectify`` with ``flags=CALIB_ZERO_DISPARITY``
and ``alpha=0`` (the rectified images are zoomed so every pixel is valid: no black
border, at the price of a slightly cropped field of view), keeping the raw image size.
Both rectified cameras share ``K`` (3x3) and the rectified frame of the left camera; the
right camera sits at ``x = +baseline_mm`` in it (horizontal rig, SCARED-like, ``T[0] < 0``),
so a point at depth ``z`` (mm) has disparity ``d = x_left - x_right = K[0,0] *
baseline_mm / z`` pixels, and the same row in both images.

Frames: ``R1`` rotates raw-left camera coordinates into rectified-left coordinates
(``X_rect = R1 @ X_raw``); the origin is unchanged. A pose ``T_wc`` of the raw left
camera becomes ``T_wc @ inv(R1_4x4)`` for the rectified left camera.

Monocular calibrations (``not calib.is_stereo``): undistortion only. With zero
distortion ``K`` is the raw K and the maps are the identity; otherwise
``cv2.getOptimalNewCameraMatrix(alpha=0)``. ``R1`` = I, ``P2``/``Q`` None, baseline 0.

Depth: :meth:`Rectification.rectify_depth` turns a raw-left z-depth map (mm) into the
z-depth of the same surface point seen from each rectified-left pixel: nearest-neighbour
lookup through the rectification map (no blending across depth edges), then
``z_rect = z_raw / d_z`` with ``d = R1^T K^-1 [u, v, 1]`` the pixel's ray in raw-left
coordinates (exact for the looked-up surface point). NaN where unknown (input NaN, 0,
negative, or outside the raw image).
"""

from __future__ import annotations

import cv2
import numpy as np

from ride_vo.datasets.base import Frame, StereoCalibration
from ride_vo.errors import InputError

# iterative undistortion of points: to convergence, not OpenCV's default 5 iterations
_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class Rectification:
    """Rectification of one calibration. Attributes (all float64 unless stated):

    ``size`` (width, height) px; ``K`` rectified left (= right) 3x3; ``baseline_mm``;
    ``R1``/``R2`` raw -> rectified rotations of the left/right camera; ``P1``/``P2`` 3x4
    rectified projections (``P2[0, 3] = -K[0, 0] * baseline_mm``); ``Q`` 4x4 disparity
    to depth; ``maps_left``/``maps_right`` float32 (map_x, map_y) for ``cv2.remap``;
    ``is_stereo``.
    """

    def __init__(self, calib: StereoCalibration, alpha: float = 0.0) -> None:
        w, h = (int(v) for v in calib.image_size)
        if w <= 0 or h <= 0:
            raise InputError(f"rectification: calibration has no image size ({w}x{h})")
        self.size = (w, h)
        self.alpha = float(alpha)
        self.calibration = calib
        K1 = np.asarray(calib.K_left, np.float64)
        D1 = np.asarray(calib.D_left, np.float64).ravel()
        self.is_stereo = calib.is_stereo
        if self.is_stereo:
            K2 = np.asarray(calib.K_right, np.float64)
            D2 = (
                np.zeros(5)
                if calib.D_right is None
                else np.asarray(calib.D_right, np.float64).ravel()
            )
            R = np.asarray(calib.R, np.float64)
            T = np.asarray(calib.T, np.float64).reshape(3, 1)
            R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
                K1, D1, K2, D2, (w, h), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha
            )
            if abs(P2[1, 3]) > abs(P2[0, 3]):
                raise InputError(
                    "rectification: the stereo rig is vertical (T mostly along y); only "
                    "horizontal rigs are supported"
                )
            self.R1, self.R2, self.P1, self.P2, self.Q = R1, R2, P1, P2, Q
            self.roi_left, self.roi_right = tuple(roi1), tuple(roi2)
            self.K = P1[:3, :3].copy()
            self.baseline_mm = float(abs(P2[0, 3]) / P2[0, 0])
            self.maps_left = cv2.initUndistortRectifyMap(K1, D1, R1, P1, (w, h), cv2.CV_32FC1)
            self.maps_right = cv2.initUndistortRectifyMap(K2, D2, R2, P2, (w, h), cv2.CV_32FC1)
            self._identity = False
        else:
            self._identity = not np.any(D1)
            if self._identity:
                Kn = K1.copy()
            else:
                Kn, _ = cv2.getOptimalNewCameraMatrix(K1, D1, (w, h), self.alpha, (w, h))
            self.K = Kn
            self.R1 = np.eye(3)
            self.R2 = None
            self.P1 = np.hstack([Kn, np.zeros((3, 1))])
            self.P2 = None
            self.Q = None
            self.roi_left, self.roi_right = (0, 0, w, h), None
            self.baseline_mm = 0.0
            self.maps_left = cv2.initUndistortRectifyMap(
                K1, D1, np.eye(3), Kn, (w, h), cv2.CV_32FC1
            )
            self.maps_right = None
        self._K1, self._D1 = K1, D1
        # z-component of each rectified pixel's ray in raw-left coordinates (for depth)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(self.K)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T  # rectified frame, z = 1
        self._ray_z = (rays @ self.R1)[..., 2].astype(np.float32)  # (R1^T r)_z

    @property
    def maps(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray] | None]:
        """``(maps_left, maps_right)``: float32 (map_x, map_y) pairs for ``cv2.remap``
        (rectified pixel -> raw pixel); ``maps_right`` is None for a monocular calibration."""
        return self.maps_left, self.maps_right

    # ---- images -----------------------------------------------------------------------

    def _check(self, img: np.ndarray, what: str) -> None:
        h, w = img.shape[:2]
        if (w, h) != self.size:
            raise InputError(
                f"rectification: {what} is {w}x{h}, calibration is {self.size[0]}x{self.size[1]}"
            )

    def rectify_left(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Raw left image -> rectified (or undistorted, monocular) left image."""
        self._check(img, "left image")
        if self._identity:
            return img.copy()
        return cv2.remap(img, *self.maps_left, interpolation, borderMode=cv2.BORDER_CONSTANT)

    def rectify_right(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Raw right image -> rectified right image (stereo only)."""
        if self.maps_right is None:
            raise InputError("rectification: monocular calibration has no right camera")
        self._check(img, "right image")
        return cv2.remap(img, *self.maps_right, interpolation, borderMode=cv2.BORDER_CONSTANT)

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw (left, right) -> rectified (left, right): matching points share a row."""
        return self.rectify_left(left), self.rectify_right(right)

    # ---- points and depth ----------------------------------------------------------------

    def rectify_points_left(self, pts: np.ndarray) -> np.ndarray:
        """Raw-left pixel coordinates (N, 2) -> rectified-left pixel coordinates (N, 2)."""
        pts = np.asarray(pts, np.float64).reshape(-1, 1, 2)
        if len(pts) == 0:
            return np.zeros((0, 2))
        out = cv2.undistortPoints(pts, self._K1, self._D1, R=self.R1, P=self.K, criteria=_CRIT)
        return out.reshape(-1, 2)

    def rectify_points_right(self, pts: np.ndarray) -> np.ndarray:
        """Raw-right pixel coordinates (N, 2) -> rectified-right pixel coordinates (N, 2)."""
        if not self.is_stereo:
            raise InputError("rectification: monocular calibration has no right camera")
        c = self.calibration
        D2 = np.zeros(5) if c.D_right is None else np.asarray(c.D_right, np.float64).ravel()
        pts = np.asarray(pts, np.float64).reshape(-1, 1, 2)
        if len(pts) == 0:
            return np.zeros((0, 2))
        out = cv2.undistortPoints(
            pts, np.asarray(c.K_right, np.float64), D2, R=self.R2, P=self.P2, criteria=_CRIT
        )
        return out.reshape(-1, 2)

    def rectify_depth(self, depth_mm: np.ndarray) -> np.ndarray:
        """Raw-left z-depth (HxW, mm) -> z-depth in rectified-left pixels (HxW float32, NaN unknown)."""
        self._check(depth_mm, "depth map")
        d = np.asarray(depth_mm, np.float32).copy()
        d[~(d > 0)] = np.nan  # 0, negative and NaN -> unknown
        looked = cv2.remap(
            d,
            *self.maps_left,
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )
        return (looked / self._ray_z).astype(np.float32)

    def rectify_frame(self, frame: Frame) -> Frame:
        """A copy of ``frame`` with rectified ``left``/``right``/``depth_mm``.

        ``T_wc`` stays the pose of the RAW left camera (see :meth:`pose_to_rectified`);
        ``meta["rectified"] = True``. A bad frame (``not frame.ok``) is returned unchanged.
        """
        if not frame.ok:
            return frame
        left = self.rectify_left(frame.left)
        right = None
        if frame.right is not None and self.is_stereo:
            right = self.rectify_right(frame.right)
        depth = None if frame.depth_mm is None else self.rectify_depth(frame.depth_mm)
        return Frame(
            index=frame.index,
            timestamp=frame.timestamp,
            left=left,
            right=right,
            depth_mm=depth,
            T_wc=None if frame.T_wc is None else frame.T_wc.copy(),
            meta={**frame.meta, "rectified": True},
        )

    def pose_from_rectified(self, T_wc_rect: np.ndarray) -> np.ndarray:
        """Pose of the rectified left camera (4x4 mm) -> pose of the raw left camera."""
        T = np.eye(4)
        T[:3, :3] = self.R1
        return np.asarray(T_wc_rect, np.float64) @ T

    def pose_to_rectified(self, T_wc: np.ndarray) -> np.ndarray:
        """Raw-left camera pose ``T_wc`` (4x4 mm) -> pose of the rectified left camera."""
        T = np.eye(4)
        T[:3, :3] = self.R1.T
        return np.asarray(T_wc, np.float64) @ T
