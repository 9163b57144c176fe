"""The run's output files (ride_vo.outputs), the map's landmark store and the writer's
cadence (ride_vo.tracking.observers.OutputWriter)."""

from __future__ import annotations

import numpy as np
import pytest

from ride_vo import outputs
from ride_vo.tracking.landmarks import Landmarks
from ride_vo.tracking.observers import OutputWriter


def test_ply_is_binary_little_endian_and_reads_back(tmp_path) -> None:
    rng = np.random.default_rng(0)
    P = rng.normal(0, 50, (1000, 3))
    C = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    path = tmp_path / "points.ply"
    outputs.write_ply(path, P, C)
    data = path.read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode()
    assert "format binary_little_endian 1.0" in header and "element vertex 1000" in header
    assert len(data) == len(header) + 1000 * 15  # 3 float32 + 3 uint8 per point
    np.testing.assert_allclose(outputs.read_ply_points(path), P.astype(np.float32), rtol=0)
    rows = np.frombuffer(data, np.dtype("<f4,<f4,<f4,u1,u1,u1"), offset=len(header))
    np.testing.assert_array_equal(np.stack([rows[f"f{i}"] for i in (3, 4, 5)], 1), C)
    assert not (tmp_path / "points.ply.tmp").exists()
    outputs.write_ply(path, P[:0])  # an empty map, no colours
    assert outputs.read_ply_points(path).shape == (0, 3)
    with pytest.raises(ValueError, match="colours"):
        outputs.write_ply(path, P, C[:3])


def test_read_ply_points_also_reads_ascii(tmp_path) -> None:
    path = tmp_path / "a.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nend_header\n1 2 3 9\n4.5 5 6 9\n"
    )
    np.testing.assert_array_equal(outputs.read_ply_points(path), [[1, 2, 3], [4.5, 5, 6]])
    (tmp_path / "b.ply").write_text("not a ply")
    with pytest.raises(ValueError, match="not a PLY"):
        outputs.read_ply_points(tmp_path / "b.ply")


def test_landmarks_grow_in_id_order() -> None:
    lm = Landmarks(capacity=2)
    rng = np.random.default_rng(1)
    X = rng.normal(size=(7, 3))
    C = rng.integers(0, 256, (7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(lm.add(X[:3], C[:3]), [0, 1, 2])
    np.testing.assert_array_equal(lm.add(X[3:], C[3:]), [3, 4, 5, 6])  # past the capacity
    assert len(lm) == 7
    P, col = lm.all()
    np.testing.assert_array_equal(P, X)
    np.testing.assert_array_equal(col, C)
    np.testing.assert_array_equal(lm.slice(5, 7)[0], X[5:])
    np.testing.assert_array_equal(lm.slice(0, 100)[0], X)
    np.testing.assert_array_equal(lm.slice(3, 5)[1], C[3:5])
    assert len(lm.slice(9, 12)[0]) == 0
    np.testing.assert_array_equal(lm.xyz(np.array([6, 0])), X[[6, 0]])
    np.testing.assert_array_equal(lm[4], X[4])
    lm.update({2: np.array([1.0, 2.0, 3.0])})
    np.testing.assert_array_equal(lm[2], [1, 2, 3])
    P[0] = 99  # all() hands out copies
    assert lm[0][0] != 99
    with pytest.raises(KeyError):
        lm.xyz(np.array([7]))
    with pytest.raises(ValueError, match="colours"):
        lm.add(X[:2], C[:1])


class _View:
    """A TrackerView stand-in whose files cost ``cost`` seconds to gather."""

    def __init__(self, clock: list[float], cost: float) -> None:
        self.clock, self.cost, self.calls = clock, cost, 0

    def posed(self):
        self.calls += 1
        self.clock[0] += self.cost
        return [0.0], [np.eye(4)]

    def keyframe_poses(self):
        return [0.0], [np.eye(4)]

    def raw_map(self):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)

    def summary(self, final: bool):
        return {"final": final}


def test_periodic_writes_are_spaced_by_their_own_cost(tmp_path, monkeypatch) -> None:
    import ride_vo.tracking.observers as obs

    clock = [0.0]
    monkeypatch.setattr(obs.time, "perf_counter", lambda: clock[0])
    for cost, frame_s, expect in ((0.001, 0.1, {20}), (0.1, 0.1, {4, 5})):
        clock[0] = 0.0
        view = _View(clock, cost)
        w = OutputWriter(tmp_path, "seq", write_every=5)
        for _ in range(100):
            clock[0] += frame_s
            w.on_frame(view, None)
        # cheap writes: every 5th frame; writes of one frame's time: every ~20 frames
        assert view.calls in expect
        w.on_finish(view)
        assert (tmp_path / outputs.TRAJECTORY).is_file() and (tmp_path / outputs.POINTS).is_file()
