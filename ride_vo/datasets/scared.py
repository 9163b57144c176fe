"""SCARED keyframe folders (MICCAI 2019 EndoVis ``dataset_N/keyframe_M/``).

Layout read (all optional except the frames and a calibration)::

    endoscope_calibration.yaml   OpenCV FileStorage M1 D1 M2 D2 R T (mm; x_right = R x_left + T)
    Left_Image.png Right_Image.png   the keyframe pair (used when there is no video)
    left_depth_map.tiff          keyframe depth: HxWx3 float XYZ (mm, left camera; Z used)
                                 or HxW z-depth (mm); NaN/0 = unknown
    point_cloud.obj | left_point_cloud.obj   keyframe points ``v x y z`` (mm, left camera),
                                 projected with the left K/D into a z-buffered depth map
                                 (only when there is no left_depth_map.tiff)
    data/rgb.mp4                 stacked video, 2h x w: LEFT on top, RIGHT below
    data/frame_data.tar.gz | data/frame_data/   frame_data%06d.json per video frame:
                                 "camera-calibration" {KL, KR, DL, DR, R, T},
                                 "camera-pose" 4x4 (mm), "timestamp" (us)
    data/scene_points.tar.gz | data/scene_points/   scene_points%06d.tiff per video frame:
                                 2h x w x 3 float XYZ (mm, left camera of that frame),
                                 left half on top; 0/NaN = unknown

Archives are read with :mod:`tarfile` in memory, never unpacked to disk. All
``frame_data`` JSON files are parsed when the sequence opens (they are small). The
scene-points archive is indexed on the first depth request (one pass through the
gzip stream); reading its members in archive order is then one forward pass, while
jumping backwards re-decompresses from the start (gzip cannot seek back), so iterate in
order or unpack it to ``data/scene_points/`` for random access.

Frames: frame ``i`` is video frame ``i`` (top half = left, bottom half = right), with
``frame_data%06d`` and ``scene_points%06d`` number ``i``; without a video the sequence is
the keyframe pair alone. Frame 0 is the keyframe: its depth is scene_points000000 if
present, else the keyframe depth map / point cloud. (The research notes warn that video
and poses can be offset in time in some SCARED keyframes; this reader does not guess an
offset.) Timestamps (s): ``i / fps`` with ``fps`` the option, else the video's rate, else
25; the file's own ``timestamp`` (microseconds) is kept in ``frame.meta``.

Calibration: the ``calibration=`` file, else ``endoscope_calibration.yaml``, else the
lowest-numbered frame_data's ``camera-calibration``. Each frame's own calibration is in
``frame.meta["frame_calibration"]`` when its frame_data has one.

**Pose direction.** SCARED's ``camera-pose`` is decoded with
:func:`ride_vo.datasets.conventions.decode_scared_pose` and the ``pose_convention``
option, default :data:`~ride_vo.datasets.conventions.SCARED_POSE_CONVENTION` (``"T_cw"``):
the matrix maps points of the world (the keyframe's left camera) into the current left
camera, so ``T_wc = inv(camera-pose)``. With ``"T_wc"`` the matrix is used as it is.
``frame.T_wc`` and ``ground_truth()`` are the decoded camera-to-world poses in mm.
A ``ground_truth=`` TUM file replaces the frame_data poses.
"""

from __future__ import annotations

import io
import json
import logging
import re
import tarfile
from pathlib import Path
from typing import Any

import numpy as np

from ride_vo.datasets.base import Frame, Sequence, StereoCalibration
from ride_vo.datasets.calibration import (
    calibration_from_frame_data,
    check_image_size,
    read_calibration,
)
from ride_vo.datasets.conventions import SCARED_POSE_CONVENTION, decode_scared_pose
from ride_vo.datasets.ground_truth import poses_for_frames, read_ground_truth
from ride_vo.datasets.images import image_size_of, read_image
from ride_vo.datasets.stereo_folder import DEFAULT_FPS, depth_from_array
from ride_vo.datasets.video import VideoFrames
from ride_vo.errors import InputError

log = logging.getLogger(__name__)

_FRAME_DATA = re.compile(r"frame_data(\d+)\.json$")
_SCENE_POINTS = re.compile(r"scene_points(\d+)\.tiff?$")


def is_scared_keyframe(path: Path) -> bool:
    d = path / "data"
    return path.is_dir() and (
        (d / "rgb.mp4").is_file()
        or (d / "frame_data.tar.gz").is_file()
        or (d / "frame_data").is_dir()
        or (path / "Left_Image.png").is_file()
    )


# ---- frame_data ------------------------------------------------------------------------------


def read_frame_data(
    source: str | Path | bytes | dict, name: str | None = None
) -> tuple[StereoCalibration, np.ndarray]:
    """One SCARED ``frame_data%06d.json`` -> (calibration, raw ``camera-pose`` 4x4 mm).

    ``source``: a path, the file's bytes, or the parsed dict. The pose is returned as
    stored; decode it with :func:`ride_vo.datasets.conventions.decode_scared_pose`.
    The calibration has ``image_size == (0, 0)`` (frame_data holds no size).
    """
    if not isinstance(source, (str, Path, bytes, bytearray)):  # already parsed
        data, where = source, name or "<frame_data>"
    else:
        if isinstance(source, (bytes, bytearray)):
            raw, where = bytes(source), name or "<frame_data bytes>"
        else:
            where = str(source)
            try:
                raw = Path(source).read_bytes()
            except OSError as exc:
                raise InputError(f"{where}: cannot read ({exc.strerror or exc})") from None
        try:
            data = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or "camera-calibration" not in data:
        raise InputError(f"{where}: no 'camera-calibration' (not a SCARED frame_data file)")
    if "camera-pose" not in data:
        raise InputError(f"{where}: no 'camera-pose'")
    calib = calibration_from_frame_data(data["camera-calibration"], where)
    try:
        pose = np.asarray(data["camera-pose"], dtype=np.float64).reshape(4, 4)
    except (ValueError, TypeError):
        raise InputError(f"{where}: 'camera-pose' is not a 4x4 matrix") from None
    if not np.all(np.isfinite(pose)) or not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{where}: 'camera-pose' is not a finite rigid 4x4 matrix")
    return calib, pose


def frame_data_dict(
    calib: StereoCalibration,
    T_wc: np.ndarray,
    pose_convention: str | None = None,
    timestamp_us: int | None = None,
) -> dict:
    """The SCARED ``frame_data`` object for a frame: ``camera-calibration`` in SCARED's
    layout (``DL``/``DR`` as ``[[...]]``, ``T`` as ``[[x], [y], [z]]``) and
    ``camera-pose = encode_scared_pose(T_wc, pose_convention)`` (default convention
    :data:`~ride_vo.datasets.conventions.SCARED_POSE_CONVENTION`). For writers of
    synthetic SCARED folders; :func:`read_frame_data` reads it back exactly."""
    from ride_vo.datasets.conventions import encode_scared_pose

    if not calib.is_stereo:
        raise InputError("frame_data needs a stereo calibration (K_right, R, T)")
    D2 = np.zeros(5) if calib.D_right is None else np.asarray(calib.D_right, np.float64)
    out: dict[str, Any] = {
        "camera-calibration": {
            "DL": [np.asarray(calib.D_left, np.float64).ravel().tolist()],
            "DR": [D2.ravel().tolist()],
            "KL": np.asarray(calib.K_left, np.float64).tolist(),
            "KR": np.asarray(calib.K_right, np.float64).tolist(),
            "R": np.asarray(calib.R, np.float64).tolist(),
            "T": [[float(v)] for v in np.asarray(calib.T, np.float64).ravel()],
        },
        "camera-pose": encode_scared_pose(T_wc, pose_convention or SCARED_POSE_CONVENTION).tolist(),
    }
    if timestamp_us is not None:
        out["timestamp"] = int(timestamp_us)
    return out


def write_frame_data(
    path: str | Path,
    calib: StereoCalibration,
    T_wc: np.ndarray,
    pose_convention: str | None = None,
    timestamp_us: int | None = None,
) -> None:
    """Write one ``frame_data%06d.json`` (see :func:`frame_data_dict`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(frame_data_dict(calib, T_wc, pose_convention, timestamp_us), indent=4)
    )


def _iter_frame_data_sources(data_dir: Path):
    """Yield (frame number, name, bytes) from frame_data.tar.gz or frame_data/."""
    tar_path = data_dir / "frame_data.tar.gz"
    folder = data_dir / "frame_data"
    if folder.is_dir():
        for p in sorted(folder.iterdir()):
            m = _FRAME_DATA.search(p.name)
            if m and p.is_file():
                yield int(m.group(1)), str(p), p.read_bytes()
    elif tar_path.is_file():
        try:
            with tarfile.open(tar_path, "r:*") as tf:
                for member in tf:
                    m = _FRAME_DATA.search(member.name)
                    if not (m and member.isfile()):
                        continue
                    fh = tf.extractfile(member)
                    if fh is None:
                        continue
                    yield int(m.group(1)), f"{tar_path}:{member.name}", fh.read()
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise InputError(f"{tar_path}: cannot read archive ({archive_problem(exc)})") from None


def archive_problem(exc: BaseException) -> str:
    """One line for a tar archive that does not open: tarfile's ReadError lists every
    compression it tried on lines of their own."""
    if isinstance(exc, tarfile.ReadError):
        return "not a tar archive, or truncated"
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def _load_obj_points(path: Path) -> np.ndarray:
    pts = []
    with path.open("r", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                parts = line.split()
                try:
                    pts.append((float(parts[1]), float(parts[2]), float(parts[3])))
                except (ValueError, IndexError):
                    raise InputError(f"{path}: malformed vertex line {line.strip()!r}") from None
    if not pts:
        raise InputError(f"{path}: no vertices ('v x y z' lines)")
    return np.asarray(pts, np.float64)


def depth_from_points(points_mm: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    """Project left-camera points (N, 3) mm with K/D of the left camera -> HxW z-buffer
    depth (float32 mm, nearest point per pixel, NaN where none)."""
    import cv2

    w, h = calib.image_size
    P = np.asarray(points_mm, np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)]
    depth = np.full((h, w), np.inf, np.float32)
    if len(P):
        uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), calib.K_left, calib.D_left)
        uv = np.rint(uv.reshape(-1, 2)).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        np.minimum.at(depth, (uv[ok, 1], uv[ok, 0]), P[ok, 2].astype(np.float32))
    depth[~np.isfinite(depth)] = np.nan
    return depth


class _ScenePoints:
    """Random access to scene_points%06d.tiff in data/scene_points.tar.gz or data/scene_points/."""

    def __init__(self, data_dir: Path) -> None:
        self.tar_path = data_dir / "scene_points.tar.gz"
        self.folder = data_dir / "scene_points"
        self._members: dict[int, Any] | None = None
        self._tf: tarfile.TarFile | None = None

    @property
    def present(self) -> bool:
        return self.folder.is_dir() or self.tar_path.is_file()

    def _index(self) -> dict[int, Any]:
        if self._members is None:
            members: dict[int, Any] = {}
            if self.folder.is_dir():
                for p in self.folder.iterdir():
                    m = _SCENE_POINTS.search(p.name)
                    if m:
                        members[int(m.group(1))] = p
            elif self.tar_path.is_file():
                log.info("indexing %s (one pass through the archive)", self.tar_path)
                try:
                    self._tf = tarfile.open(self.tar_path, "r:*")
                    for member in self._tf.getmembers():
                        m = _SCENE_POINTS.search(member.name)
                        if m and member.isfile():
                            members[int(m.group(1))] = member
                except (tarfile.TarError, EOFError, OSError) as exc:
                    # said once: the frames then have no scene points (not one warning each)
                    self._members = {}
                    raise InputError(
                        f"{self.tar_path}: cannot read archive ({archive_problem(exc)}); "
                        "no frame gets its depth from it"
                    ) from None
            self._members = members
        return self._members

    def get(self, i: int) -> tuple[np.ndarray, str] | None:
        """Raw XYZ array of frame ``i`` and its name, or None when the frame has none."""
        import tifffile

        entry = self._index().get(i)
        if entry is None:
            return None
        if isinstance(entry, Path):
            name, read = str(entry), lambda: tifffile.imread(str(entry))
        else:
            name = f"{self.tar_path}:{entry.name}"

            def read():
                assert self._tf is not None
                fh = self._tf.extractfile(entry)
                return tifffile.imread(io.BytesIO(fh.read()))  # type: ignore[union-attr]

        try:
            return np.asarray(read()), name
        except Exception as exc:  # corrupt member: tifffile/tarfile raise many types
            raise InputError(f"{name}: cannot read ({type(exc).__name__}: {exc})") from None


class ScaredKeyframeSequence(Sequence):
    """A SCARED keyframe folder (module docstring)."""

    def __init__(
        self,
        path: str | Path,
        *,
        pose_convention: str | None = None,
        calibration: str | Path | None = None,
        ground_truth: str | Path | None = None,
        fps: float | None = None,
    ) -> None:
        super().__init__()
        root = Path(path)
        self.root = root
        self.path = str(path)
        r = root.resolve()
        self.name = f"{r.parent.name}_{r.name}" if r.parent.name else r.name
        if not is_scared_keyframe(root):
            raise InputError(
                f"{root}: not a SCARED keyframe folder (needs data/rgb.mp4, data/frame_data* "
                "or Left_Image.png)"
            )
        self.pose_convention = pose_convention or SCARED_POSE_CONVENTION
        try:
            decode_scared_pose(np.eye(4), self.pose_convention)
        except ValueError as exc:
            raise InputError(f"pose_convention: {exc}") from None
        data_dir = root / "data"

        # frames: the stacked video, else the keyframe pair
        self.video: VideoFrames | None = None
        video_path = data_dir / "rgb.mp4"
        if video_path.exists() and not video_path.is_file():  # not quietly the pair alone
            raise InputError(f"{video_path}: not a video file (a folder?)")
        if video_path.is_file():
            self.video = VideoFrames(video_path)
            vw, vh = self.video.size
            if vh % 2:
                raise InputError(f"{video_path}: stacked stereo video height {vh} is odd")
            size = (vw, vh // 2)
            n = len(self.video)
        else:
            lp, rp = root / "Left_Image.png", root / "Right_Image.png"
            if not lp.is_file() or not rp.is_file():
                raise InputError(
                    f"{root}: no data/rgb.mp4 and no Left_Image.png + Right_Image.png pair"
                )
            left, why = read_image(lp)
            if left is None:
                raise InputError(why or f"{lp}: unreadable")
            size = image_size_of(left)
            n = 1
        self._n = n
        self.frame_size = size

        # frame_data: poses + per-frame calibration
        self.frame_data: dict[int, tuple[StereoCalibration, np.ndarray]] = {}
        self.frame_data_timestamps_us: dict[int, int] = {}
        self.frame_data_errors: dict[int, str] = {}
        for num, name, raw in _iter_frame_data_sources(data_dir):
            try:
                data = json.loads(raw)
                self.frame_data[num] = read_frame_data(data, name)
                if isinstance(data.get("timestamp"), (int, float)):
                    self.frame_data_timestamps_us[num] = int(data["timestamp"])
            except (InputError, json.JSONDecodeError, UnicodeDecodeError) as exc:
                self.frame_data_errors[num] = f"{name}: {exc}"
                log.warning("%s: frame_data %d ignored: %s", self.name, num, exc)

        # calibration
        yaml_path = root / "endoscope_calibration.yaml"
        if calibration is not None:
            calib, calib_path = read_calibration(calibration), Path(calibration)
        elif yaml_path.is_file():
            calib, calib_path = read_calibration(yaml_path), yaml_path
        elif self.frame_data:
            first = min(self.frame_data)
            calib = self.frame_data[first][0]
            calib = StereoCalibration(
                calib.K_left, calib.D_left, (0, 0), calib.K_right, calib.D_right, calib.R, calib.T
            )
            calib_path = data_dir / f"frame_data{first:06d}.json"
        else:
            raise InputError(f"{root}: no calibration (endoscope_calibration.yaml or frame_data)")
        if not calib.is_stereo:
            raise InputError(f"calibration {calib_path}: no right camera (M2, R, T)")
        src = video_path if self.video is not None else root / "Left_Image.png"
        self.calibration = check_image_size(calib, size, src, calib_path)
        self.calibration_path = calib_path

        # timestamps and poses
        rate = fps if fps is not None else (self.video.fps if self.video else None)
        rate = DEFAULT_FPS if rate is None else float(rate)
        if not rate > 0:
            raise InputError(f"fps must be positive, got {fps}")
        self.fps = rate
        self.timestamps = np.arange(n, dtype=np.float64) / rate
        self.frame_numbers = list(range(n))  # = the %06d of frame_data / scene_points
        self.poses = {}
        if ground_truth is not None:
            gt = read_ground_truth(ground_truth)
            self.poses = poses_for_frames(gt, list(range(n)), self.timestamps)
        else:
            for num, (_, raw_pose) in self.frame_data.items():
                if 0 <= num < n:
                    self.poses[num] = decode_scared_pose(raw_pose, self.pose_convention)

        self.scene_points = _ScenePoints(data_dir)
        self._keyframe_depth: np.ndarray | None | bool = False  # False = not loaded yet

    def __len__(self) -> int:
        return self._n

    # ---- depth ------------------------------------------------------------------------------

    def keyframe_depth(self) -> np.ndarray | None:
        """Keyframe z-depth (HxW float32 mm, NaN unknown) from left_depth_map.tiff or a point cloud."""
        if self._keyframe_depth is False:
            self._keyframe_depth = self._read_keyframe_depth()
        return self._keyframe_depth  # type: ignore[return-value]

    def _read_keyframe_depth(self) -> np.ndarray | None:
        tiff = self.root / "left_depth_map.tiff"
        w, h = self.frame_size
        if tiff.is_file():
            import tifffile

            try:
                arr = np.asarray(tifffile.imread(str(tiff)))
            except Exception as exc:
                raise InputError(f"{tiff}: cannot read ({type(exc).__name__}: {exc})") from None
            d = depth_from_array(arr, tiff)
            if image_size_of(d) != (w, h):
                raise InputError(f"{tiff}: depth is {d.shape[1]}x{d.shape[0]}, images {w}x{h}")
            return d
        for name in ("left_point_cloud.obj", "point_cloud.obj"):
            obj = self.root / name
            if obj.is_file():
                return depth_from_points(_load_obj_points(obj), self.calibration)
        return None

    def _scene_depth(self, i: int) -> np.ndarray | None:
        if not self.scene_points.present:
            return None
        got = self.scene_points.get(i)
        if got is None:
            return None
        arr, name = got
        w, h = self.frame_size
        if arr.ndim != 3 or arr.shape[1] != w or arr.shape[0] not in (h, 2 * h):
            raise InputError(f"{name}: scene points of shape {arr.shape} do not fit {w}x{h} frames")
        return depth_from_array(arr[:h], name)

    # ---- frames -----------------------------------------------------------------------------

    def _load(self, i: int) -> Frame:
        t = float(self.timestamps[i])
        w, h = self.frame_size
        if self.video is not None:
            img, why = self.video.read(i)
            if img is None:
                return self._bad_frame(i, t, why or "unreadable video frame")
            if image_size_of(img) != (w, 2 * h):
                return self._bad_frame(i, t, f"{self.video.path}: frame {i} has another size")
            left, right = img[:h].copy(), img[h:].copy()
            src = f"{self.video.path}#{i}"
        else:
            left, why = read_image(self.root / "Left_Image.png")
            right, why2 = read_image(self.root / "Right_Image.png")
            if left is None or right is None:
                return self._bad_frame(i, t, why or why2 or "unreadable keyframe image")
            if image_size_of(right) != (w, h):
                return self._bad_frame(
                    i, t, f"{self.root / 'Right_Image.png'}: size differs from left"
                )
            src = str(self.root / "Left_Image.png")
        meta: dict[str, Any] = {"source": src}
        try:
            depth = self._scene_depth(i)
            if depth is not None:
                meta["depth_source"] = "scene_points"
            elif i == 0:
                depth = self.keyframe_depth()
                if depth is not None:
                    meta["depth_source"] = "keyframe"
        except InputError as exc:
            log.warning("%s: frame %d: depth ignored: %s", self.name, i, exc)
            meta["depth_error"] = str(exc)
            depth = None
        if i in self.frame_data:
            meta["frame_calibration"] = self.frame_data[i][0]
            meta["camera_pose_raw"] = self.frame_data[i][1]
        if i in self.frame_data_timestamps_us:
            meta["frame_data_timestamp_us"] = self.frame_data_timestamps_us[i]
        pose = self.poses.get(i)
        return Frame(
            index=i,
            timestamp=t,
            left=left,
            right=right,
            depth_mm=depth,
            T_wc=None if pose is None else pose.copy(),
            meta=meta,
        )
