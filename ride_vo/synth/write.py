"""Write rendered sequences to disk in the layouts the project's readers open.

``folder`` (a stereo folder, :mod:`ride_vo.datasets.stereo_folder`)::

    left/frame_%06d.png|jpg   right/frame_%06d.png|jpg
    endoscope_calibration.yaml   OpenCV FileStorage M1 D1 M2 D2 R T (T in mm, x_r = R x_l + T)
    groundtruth.txt           TUM: t tx ty tz qx qy qz qw, LEFT camera-to-world, metres,
                              world = the first frame's left camera
    times.txt                 one timestamp (s) per frame
    depth/frame_%06d.tiff     float32 z-depth (mm) along the left optical axis, NaN = no surface
    synth.json                the SynthConfig that made it (written first: it marks a
                              folder that synth wrote, which ``synth --overwrite`` may replace)

``scared`` (a SCARED keyframe, :mod:`ride_vo.datasets.scared`): ``dataset_synth/keyframe_1/``
with ``Left_Image.png``, ``Right_Image.png`` (frame 0), ``endoscope_calibration.yaml``,
``left_depth_map.tiff`` (frame 0, HxWx3 float32 XYZ mm in the left camera, NaN unknown),
``data/rgb.mp4`` (left on top of right, mp4v), ``data/frame_data.tar.gz``
(``frame_data%06d.json``: ``camera-calibration`` {KL, KR, DL, DR, R, T}, ``camera-pose``
encoded by :func:`ride_vo.datasets.conventions.encode_scared_pose` with the world at the
keyframe's left camera, ``timestamp`` in microseconds) and ``data/scene_points.tar.gz``
(``scene_points%06d.tiff``: 2H x W x 3 float32 XYZ mm in that frame's left camera; top
half for the left pixels, bottom half for the right pixels; NaN unknown). ``synth.json``
beside ``dataset_synth/`` holds the SynthConfig, as in the folder format.
"""

from __future__ import annotations

import dataclasses
import io
import json
import tarfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np

from ride_vo.datasets.base import StereoCalibration
from ride_vo.synth.render import Scene, SynthConfig, SynthFrame

FORMATS = ("folder", "scared")


def _imwrite(path: Path, img: np.ndarray, jpeg_quality: int | None = None) -> None:
    params = [] if jpeg_quality is None else [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    if not cv2.imwrite(str(path), img, params):
        from ride_vo.errors import InputError

        raise InputError(f"{path}: cannot write image")


def write_marker(out: Path, cfg: SynthConfig) -> None:
    """``out/synth.json``: the SynthConfig that made the sequence. Written before anything
    else, so that even an interrupted sequence is known as synth's own."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "synth.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")


def _tiff_bytes(arr: np.ndarray) -> bytes:
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(
        buf, np.ascontiguousarray(arr, np.float32), compression="zlib", photometric="rgb"
    )
    return buf.getvalue()


def points_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """z-depth (H, W) mm of an undistorted pinhole camera -> XYZ (H, W, 3) float32 mm in it.

    Exact for the synthetic rig without distortion; with distortion use the renderer's
    rays (see :func:`scene_points`)."""
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth.astype(np.float64)
    X = (xs - K[0, 2]) / K[0, 0] * z
    Y = (ys - K[1, 2]) / K[1, 1] * z
    return np.stack([X, Y, z], -1).astype(np.float32)


def scene_points(scene: Scene, frame: SynthFrame) -> tuple[np.ndarray, np.ndarray]:
    """XYZ (H, W, 3) float32 mm in the frame's LEFT camera of the surface seen at each pixel
    of the left and of the right image (NaN where no surface)."""
    w, h = scene.cfg.size
    T_cw = np.linalg.inv(scene.camera_pose(frame.index, "left"))
    out = []
    for uv in (frame.uv_left, frame.uv_right):
        u = uv[..., 0].astype(np.float64).ravel()
        v = uv[..., 1].astype(np.float64).ravel()
        ok = np.isfinite(u)
        X = np.full((u.size, 3), np.nan)
        if ok.any():
            # float32 uv labels lose ~1e-5 mm: use the exact depth for the left image
            Xw = scene.surface_point(frame.index, u[ok], v[ok])
            X[ok] = Xw @ T_cw[:3, :3].T + T_cw[:3, 3]
        out.append(X.reshape(h, w, 3).astype(np.float32))
    if not np.any(scene.calibration.D_left):
        out[0] = points_from_depth(frame.depth_left, scene.calibration.K_left)
    return out[0], out[1]


class FolderWriter:
    """Stereo folder writer (module docstring). Call :meth:`add` per frame, then :meth:`close`."""

    def __init__(
        self,
        out: str | Path,
        calib: StereoCalibration,
        cfg: SynthConfig | None = None,
        jpeg: bool = False,
        depth: bool = True,
        jpeg_quality: int = 92,
    ):
        from ride_vo.datasets.calibration import write_calibration_yaml

        self.root = Path(out)
        self.ext = ".jpg" if jpeg else ".png"
        self.quality = jpeg_quality if jpeg else None
        self.depth = depth
        if cfg is not None:
            write_marker(self.root, cfg)
        for sub in ("left", "right") + (("depth",) if depth else ()):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        write_calibration_yaml(self.root / "endoscope_calibration.yaml", calib)
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []

    def add(self, f: SynthFrame) -> None:
        import tifffile

        stem = f"frame_{f.index:06d}"
        _imwrite(self.root / "left" / f"{stem}{self.ext}", f.left, self.quality)
        _imwrite(self.root / "right" / f"{stem}{self.ext}", f.right, self.quality)
        if self.depth:
            tifffile.imwrite(
                self.root / "depth" / f"{stem}.tiff",
                f.depth_left.astype(np.float32),
                compression="zlib",
            )
        self.times.append(f.timestamp)
        self.poses.append(f.T_wc)

    def close(self) -> None:
        from ride_vo.datasets.conventions import write_tum

        write_tum(
            self.root / "groundtruth.txt",
            np.array(self.times),
            np.array(self.poses),
            header=(
                "ride-vo synth ground truth: LEFT camera-to-world, metres, quaternion xyzw\n"
                "world = the first frame's left camera; timestamps = times.txt (s)"
            ),
        )
        (self.root / "times.txt").write_text("".join(f"{t:.6f}\n" for t in self.times))


class ScaredWriter:
    """SCARED keyframe writer (module docstring). :meth:`add` per frame, then :meth:`close`."""

    def __init__(
        self,
        out: str | Path,
        scene: Scene,
        depth: bool = True,
        pose_convention: str | None = None,
        keyframe: str = "dataset_synth/keyframe_1",
    ):
        from ride_vo.datasets.calibration import write_calibration_yaml

        self.scene = scene
        self.calib = scene.calibration
        write_marker(Path(out), scene.cfg)
        self.root = Path(out) / keyframe
        (self.root / "data").mkdir(parents=True, exist_ok=True)
        self.depth = depth
        self.pose_convention = pose_convention
        write_calibration_yaml(self.root / "endoscope_calibration.yaml", self.calib)
        w, h = scene.cfg.size
        self.video = cv2.VideoWriter(
            str(self.root / "data" / "rgb.mp4"),
            cv2.VideoWriter_fourcc(*"mp4v"),
            float(scene.cfg.fps),
            (w, 2 * h),
        )
        if not self.video.isOpened():
            from ride_vo.errors import NotAvailableError

            raise NotAvailableError("OpenCV cannot write mp4v video here (no encoder)")
        self.frame_tar = tarfile.open(self.root / "data" / "frame_data.tar.gz", "w:gz")
        self.points_tar = (
            tarfile.open(self.root / "data" / "scene_points.tar.gz", "w:gz") if depth else None
        )
        self._mtime = time.time()

    def _add_member(self, tar: tarfile.TarFile, name: str, data: bytes) -> None:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = int(self._mtime)
        tar.addfile(info, io.BytesIO(data))

    def add(self, f: SynthFrame) -> None:
        import tifffile

        from ride_vo.datasets.scared import frame_data_dict

        if f.index == 0:
            _imwrite(self.root / "Left_Image.png", f.left)
            _imwrite(self.root / "Right_Image.png", f.right)
        self.video.write(np.vstack([f.left, f.right]))
        d = frame_data_dict(
            self.calib,
            f.T_wc,
            self.pose_convention,
            timestamp_us=int(round(f.timestamp * 1e6)),
        )
        text = json.dumps(d, indent=4, separators=(",", ":"))
        self._add_member(self.frame_tar, f"frame_data{f.index:06d}.json", text.encode())
        if self.depth or f.index == 0:
            left_xyz, right_xyz = scene_points(self.scene, f)
            if f.index == 0:
                tifffile.imwrite(
                    self.root / "left_depth_map.tiff",
                    left_xyz,
                    compression="zlib",
                    photometric="rgb",
                )
            if self.points_tar is not None:
                self._add_member(
                    self.points_tar,
                    f"scene_points{f.index:06d}.tiff",
                    _tiff_bytes(np.vstack([left_xyz, right_xyz])),
                )

    def close(self) -> None:
        self.video.release()
        self.frame_tar.close()
        if self.points_tar is not None:
            self.points_tar.close()


def write_sequence(
    cfg: SynthConfig,
    out: str | Path,
    fmt: str = "folder",
    *,
    jpeg: bool = False,
    depth: bool = True,
    jpeg_quality: int = 92,
    scene: Scene | None = None,
    frames: Iterable[SynthFrame] | None = None,
    progress: Callable[[Iterable[SynthFrame]], Iterable[SynthFrame]] | None = None,
) -> Path:
    """Render ``cfg`` and write it as ``fmt`` ("folder" or "scared") under ``out``.

    Returns the sequence folder (``out`` itself, or ``out/dataset_synth/keyframe_1``).
    ``progress`` wraps the frame iterator (e.g. ``tqdm``). ``jpeg`` applies to the folder
    format (SCARED keyframes hold PNG and an mp4 video).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    scene = scene or Scene(cfg)
    if frames is None:
        frames = (scene.render(k) for k in range(cfg.frames))
    if progress is not None:
        frames = progress(frames)
    if fmt == "folder":
        writer: FolderWriter | ScaredWriter = FolderWriter(
            out, scene.calibration, cfg, jpeg=jpeg, depth=depth, jpeg_quality=jpeg_quality
        )
    else:
        writer = ScaredWriter(out, scene, depth=depth)
    try:
        for f in frames:
            writer.add(f)
    finally:
        writer.close()
    return writer.root
