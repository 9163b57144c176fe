"""Rerun recording of a tracking run (``run.rrd``; open it with ``rerun run.rrd``).

Entity layout (all 3D in mm, the tracker's world = the first keyframe's left camera):

- ``world/camera``: ``Transform3D`` (camera-to-world; rerun quaternions are xyzw) and
  ``Pinhole`` (rectified left K): the camera frustum at the current pose.
- ``world/camera/image``: the rectified left image (JPEG); ``.../keypoints`` (Points2D) and
  ``.../matches`` (LineStrips2D from the keyframe keypoint to the current one, inliers
  green, outliers red) are drawn on it.
- ``world/trajectory/estimated/<block>``: the estimated camera path so far (LineStrips3D),
  in blocks of ``TRAJECTORY_BLOCK`` consecutive positions (``0000``, ``0001``, ...; each
  block starts at the previous one's last position, so the line is continuous): a frame
  logs the block its position went into, a refinement the blocks from the first position
  it moved on;
  ``world/trajectory/ground_truth`` when the sequence has one (static, expressed in the
  tracker's world by the first frame's pose); ``world/keyframes/<block>`` (Points3D, the
  keyframes' positions when made, in blocks of ``TRAJECTORY_BLOCK``).
- ``world/map_points/<block>``: the map's points (Points3D), in blocks of 2,048
  consecutive landmarks (``0000``, ``0001``, ...): on each keyframe the blocks that its
  new points went into (as first measured), and at the last frame every block with the
  refined positions; together they are the whole map at every frame.
- ``plots/inliers_and_matches/{inliers,matches}``, ``plots/time_ms/<stage>``: scalar
  time series; ``events``: text log of losses, recoveries and skipped frames.

Everything is on the ``frame`` timeline (sequence = frame index). rerun is imported
inside the class so the module imports without it.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ride_vo.datasets.conventions import matrix_to_quat_xyzw

INLIER_COLOR = (40, 220, 60)
OUTLIER_COLOR = (230, 40, 40)
KEYPOINT_COLOR = (255, 200, 0)
EST_COLOR = (0, 160, 255)
GT_COLOR = (255, 120, 0)


# Rows are gathered per entity and written as one chunk a minute (or per 32 MiB)
# instead of rerun's default of a chunk per few milliseconds: a 100-frame run then writes
# a few dozen chunks instead of ~1,400, and each log call costs less
FLUSH_TICK_S = 60.0
FLUSH_BYTES = 32 << 20
# the estimated path is logged in blocks of this many positions (one entity each), so that
# a frame logs one block, not the whole path: the recording grows with the path's length,
# not with its square
TRAJECTORY_BLOCK = 128


class Recorder:
    """Writes a rerun recording as the run goes. ``path=None`` makes every call a no-op."""

    def __init__(
        self,
        path: str | Path | None,
        K: np.ndarray,
        image_size: tuple[int, int],
        app_id: str = "ride-vo",
        jpeg_quality: int = 75,
        max_match_lines: int = 400,
    ) -> None:
        self.enabled = path is not None
        self.K = np.asarray(K, dtype=np.float64)
        self.w, self.h = image_size
        self.jpeg_quality = jpeg_quality
        self.max_match_lines = max_match_lines
        self._traj: list[np.ndarray] = []
        self._kf_pos: list[np.ndarray] = []
        self._stream: Any = None
        self._rr: Any = None
        self._open_error: BaseException | None = None
        self._opener: threading.Thread | None = None
        if not self.enabled:
            return
        # importing rerun and sending the blueprint take about a second of Python; they run
        # on a thread while the tracker reads and extracts the first frame (GIL-free work),
        # and the first call that needs the stream waits for them (``rec``)
        self._opener = threading.Thread(
            target=self._open, args=(str(path), app_id), name="ride-vo-recording-open", daemon=True
        )
        self._opener.start()

    def _open(self, path: str, app_id: str) -> None:
        try:
            import rerun as rr
            import rerun.blueprint as rrb

            rec = rr.RecordingStream(
                app_id,
                batcher_config=rr.ChunkBatcherConfig(
                    flush_tick=FLUSH_TICK_S, flush_num_bytes=FLUSH_BYTES, flush_num_rows=1 << 20
                ),
            )
            rec.save(path)
            blueprint = rrb.Blueprint(
                rrb.Horizontal(
                    rrb.Spatial3DView(name="trajectory and map", origin="world"),
                    rrb.Vertical(
                        rrb.Spatial2DView(
                            name="left image and matches", origin="world/camera/image"
                        ),
                        rrb.TimeSeriesView(name="inliers", origin="plots/inliers_and_matches"),
                        rrb.TimeSeriesView(name="time per stage (ms)", origin="plots/time_ms"),
                        row_shares=[3, 1, 1],
                    ),
                    column_shares=[1, 1],
                ),
                collapse_panels=True,
            )
            rec.send_blueprint(blueprint)
            rec.log("world", rr.ViewCoordinates.RDF, static=True)  # x right, y down, z fwd
            rec.log(
                "world/camera",
                rr.Pinhole(
                    image_from_camera=self.K,
                    width=self.w,
                    height=self.h,
                    image_plane_distance=5.0,
                ),
                static=True,
            )
            self._rr, self._stream = rr, rec
        except BaseException as e:  # raised to the first caller of ``rec`` (see there)
            self._open_error = e

    def ready(self) -> bool:
        """Whether the stream is open (or failed to open): a call would not wait."""
        return self._opener is None or not self._opener.is_alive()

    @property
    def rec(self) -> Any:
        """The rerun stream, once opened; an error in opening it is raised here (the
        recording observer then stops recording with a warning, the run goes on)."""
        if self._opener is not None:
            self._opener.join()
            self._opener = None
        if self._open_error is not None:
            self.enabled = False
            err, self._open_error = self._open_error, None
            raise err
        return self._stream

    @property
    def rr(self) -> Any:
        """The rerun module (after the stream is open)."""
        self.rec  # noqa: B018  (waits for the opening thread)
        return self._rr

    # ---- per run ------------------------------------------------------------------------

    def log_ground_truth(self, positions_mm: np.ndarray) -> None:
        """Ground-truth camera positions (N,3) mm in the tracker's world."""
        if not self.enabled or len(positions_mm) == 0:
            return
        rr = self.rr
        self.rec.log(
            "world/trajectory/ground_truth",
            rr.LineStrips3D(
                [np.asarray(positions_mm, dtype=np.float32)], colors=[GT_COLOR], radii=[0.1]
            ),
            static=True,
        )

    # ---- per frame ----------------------------------------------------------------------

    def set_frame(self, index: int) -> None:
        if self.enabled:
            self.rec.set_time("frame", sequence=int(index))

    def log_image(self, image: np.ndarray) -> None:
        if not self.enabled:
            return
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:
            self.rec.log(
                "world/camera/image",
                self.rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"),
            )

    def log_features(
        self,
        keypoints: np.ndarray,
        kf_points: np.ndarray | None = None,
        cur_points: np.ndarray | None = None,
        inlier_mask: np.ndarray | None = None,
    ) -> None:
        """Keypoints of the frame and its matches to the keyframe (pixels)."""
        if not self.enabled:
            return
        rr = self.rr
        self.rec.log(
            "world/camera/image/keypoints",
            rr.Points2D(
                np.asarray(keypoints, dtype=np.float32), colors=[KEYPOINT_COLOR], radii=[1.0]
            ),
        )
        if kf_points is None or cur_points is None or len(kf_points) == 0:
            self.rec.log("world/camera/image/matches", rr.Clear(recursive=False))
            return
        a = np.asarray(kf_points, dtype=np.float32)
        b = np.asarray(cur_points, dtype=np.float32)
        m = np.zeros(len(a), bool) if inlier_mask is None else np.asarray(inlier_mask, bool)
        idx = np.arange(len(a))
        if len(idx) > self.max_match_lines:
            idx = idx[np.linspace(0, len(idx) - 1, self.max_match_lines).astype(int)]
        strips = np.stack([a[idx], b[idx]], axis=1)
        colors = np.where(m[idx, None], np.array(INLIER_COLOR), np.array(OUTLIER_COLOR)).astype(
            np.uint8
        )
        self.rec.log(
            "world/camera/image/matches", rr.LineStrips2D(strips, colors=colors, radii=[0.5])
        )

    def log_pose(self, T_wc: np.ndarray | None, is_keyframe: bool = False) -> None:
        """Camera frustum at ``T_wc`` (mm) and the trajectory so far."""
        if not self.enabled or T_wc is None:
            return
        rr = self.rr
        self.rec.log(
            "world/camera",
            rr.Transform3D(
                translation=T_wc[:3, 3],
                quaternion=rr.Quaternion(xyzw=matrix_to_quat_xyzw(T_wc[:3, :3])),
            ),
        )
        self._traj.append(T_wc[:3, 3].astype(np.float32))
        self._log_path(len(self._traj) - 1)
        if is_keyframe:  # in blocks too: a keyframe logs the block it went into
            self._kf_pos.append(T_wc[:3, 3].astype(np.float32))
            B = TRAJECTORY_BLOCK
            b = (len(self._kf_pos) - 1) // B
            self.rec.log(
                f"world/keyframes/{b:04d}",
                rr.Points3D(np.array(self._kf_pos[b * B :]), colors=[EST_COLOR], radii=[0.3]),
            )

    def replace_trajectory(self, positions_mm: np.ndarray) -> None:
        """After a refinement: the estimated path (N,3) anew; only the blocks from the first
        position that moved on are logged again (a window refinement moves the tail)."""
        if not self.enabled:
            return
        new = np.asarray(positions_mm, dtype=np.float32).reshape(-1, 3)
        old = np.asarray(self._traj, dtype=np.float32).reshape(-1, 3)
        n = min(len(new), len(old))
        moved = np.flatnonzero(np.any(new[:n] != old[:n], axis=1))
        first = int(moved[0]) if len(moved) else n
        self._traj = list(new)
        B = TRAJECTORY_BLOCK
        last_old = (len(old) - 1) // B if len(old) else -1
        for b in range((len(new) - 1) // B + 1, last_old + 1):  # a shorter path: clear the rest
            self.rec.log(f"world/trajectory/estimated/{b:04d}", self.rr.Clear(recursive=False))
        for b in range(first // B, (len(new) - 1) // B + 1):
            self._log_path(b * B)

    def _log_path(self, index: int) -> None:
        """Log the block of the estimated path that holds position ``index``: positions
        ``b * B - 1`` (the previous block's last, so that the line is continuous) to
        ``(b + 1) * B - 1`` of the path so far."""
        B = TRAJECTORY_BLOCK
        b = index // B
        pts = self._traj[max(0, b * B - 1) : (b + 1) * B]
        if len(pts) >= 2:
            self.rec.log(
                f"world/trajectory/estimated/{b:04d}",
                self.rr.LineStrips3D([np.array(pts)], colors=[EST_COLOR], radii=[0.1]),
            )

    def log_map(
        self, points_mm: np.ndarray, colors: np.ndarray | None = None, block: int = 0
    ) -> None:
        """Block ``block`` of the map (replaces what that block showed before)."""
        if not self.enabled or len(points_mm) == 0:
            return
        self.rec.log(
            f"world/map_points/{int(block):04d}",
            self.rr.Points3D(np.asarray(points_mm, dtype=np.float32), colors=colors, radii=[0.15]),
        )

    def log_scalars(self, inliers: int, matches: int, times_ms: dict[str, float]) -> None:
        if not self.enabled:
            return
        rr = self.rr
        self.rec.log("plots/inliers_and_matches/inliers", rr.Scalars(float(inliers)))
        self.rec.log("plots/inliers_and_matches/matches", rr.Scalars(float(matches)))
        for k, v in times_ms.items():
            self.rec.log(f"plots/time_ms/{k}", rr.Scalars(float(v)))

    def log_event(self, text: str) -> None:
        if self.enabled:
            self.rec.log("events", self.rr.TextLog(text))

    def close(self) -> None:
        """Finish the file (raises the opening's error if no call has yet)."""
        if self.enabled:
            rec = self.rec
            rec.flush()
            rec.disconnect()  # finalises the file (footer/manifest)
            self.enabled = False


def rrd_entities(path: str | Path) -> dict[str, list[str]]:
    """Entity paths in an .rrd file -> their component column names (for tests and tools)."""
    import rerun.chunk as rc

    out: dict[str, set[str]] = {}
    for chunk in rc.RrdReader(str(path)).stream().to_chunks():
        cols = out.setdefault(str(chunk.entity_path), set())
        cols.update(chunk.to_record_batch().schema.names)
    return {k: sorted(v) for k, v in out.items()}
