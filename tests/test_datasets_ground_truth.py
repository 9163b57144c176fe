"""Ground-truth TUM files: unit inference, header frame rule, association."""

from __future__ import annotations

import numpy as np
import pytest

from ride_vo.datasets.conventions import write_tum
from ride_vo.datasets.ground_truth import (
    associate_by_frame_number,
    associate_by_timestamp,
    read_ground_truth,
)
from ride_vo.errors import InputError


def poses(n: int) -> np.ndarray:
    T = np.stack([np.eye(4)] * n)
    T[:, 0, 3] = np.arange(n) * 2.0  # mm
    return T


def test_units(tmp_path):
    write_tum(tmp_path / "a.txt", np.arange(3) * 0.1, poses(3))  # metres on disk
    gt = read_ground_truth(tmp_path / "a.txt")
    assert not gt.unit_mm and gt.T_wc[2, 0, 3] == pytest.approx(4.0)
    write_tum(tmp_path / "b_mm.txt", np.arange(3) * 0.1, poses(3), unit_mm=True)
    assert read_ground_truth(tmp_path / "b_mm.txt").T_wc[2, 0, 3] == pytest.approx(4.0)
    write_tum(
        tmp_path / "c.txt",
        np.arange(3) * 0.1,
        poses(3),
        unit_mm=True,
        header="translation unit: mm",
    )
    assert read_ground_truth(tmp_path / "c.txt").unit_mm
    write_tum(tmp_path / "d_mm.txt", np.arange(3) * 0.1, poses(3), header="unit: m")
    assert not read_ground_truth(tmp_path / "d_mm.txt").unit_mm  # the header wins
    # an explicit unit overrides the header: the 4.0 on disk read as metres
    c_as_m = read_ground_truth(tmp_path / "c.txt", unit_mm=False)
    assert c_as_m.T_wc[2, 0, 3] == pytest.approx(4000.0)


def test_frame_rule_and_association(tmp_path):
    write_tum(
        tmp_path / "g.txt",
        np.array([0.0, 0.2, 0.4]),
        poses(3),
        header="timestamp = (frame_index-1)*0.2 s (5 fps)",
    )
    gt = read_ground_truth(tmp_path / "g.txt")
    assert gt.frame_offset == 1 and gt.frame_step_s == 0.2
    np.testing.assert_array_equal(gt.frame_numbers(), [1, 2, 3])
    got = associate_by_frame_number(gt, [3, 4, 1])
    assert sorted(got) == [0, 2]
    np.testing.assert_allclose(got[0], poses(3)[2])
    with pytest.raises(InputError, match="match none"):
        associate_by_frame_number(gt, [7, 8])
    got = associate_by_timestamp(gt, np.arange(6) * 0.1)  # tolerance: half of 0.1 s
    assert sorted(got) == [0, 2, 4]
    np.testing.assert_allclose(got[4], poses(3)[2])
    with pytest.raises(InputError, match="no timestamp within"):
        associate_by_timestamp(gt, np.array([100.0, 100.2]))


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_ground_truth(tmp_path / "none.txt")
    (tmp_path / "e.txt").write_text("# only a header\n")
    with pytest.raises(InputError, match="no poses"):
        read_ground_truth(tmp_path / "e.txt")
    (tmp_path / "f.txt").write_text("0 1 2 3\n")
    with pytest.raises(InputError, match="f.txt:1: TUM rows need 8 columns"):
        read_ground_truth(tmp_path / "f.txt")
    with pytest.raises(InputError, match="a folder, not a TUM trajectory file"):
        read_ground_truth(tmp_path)
    write_tum(tmp_path / "z.txt", np.zeros(3), poses(3))  # every row at time 0
    with pytest.raises(InputError, match=r"1 timestamps repeat \(e.g. 0 s in 3 rows\)"):
        read_ground_truth(tmp_path / "z.txt")


def test_mm_file_read_as_metres_is_warned_about(tmp_path, caplog):
    far = poses(3) * 0
    far[:] = np.eye(4)
    far[:, 0, 3] = [0.0, 60_000.0, 120_000.0]  # 120 mm, written as "120" in a file read in m
    write_tum(tmp_path / "g.txt", np.arange(3) * 0.1, far)
    with caplog.at_level("WARNING", logger="ride_vo"):
        read_ground_truth(tmp_path / "g.txt")
    assert "positions reach 120 m" in caplog.text and "unit: mm" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="ride_vo"):
        read_ground_truth(tmp_path / "g.txt", unit_mm=True)  # said so: no warning
        write_tum(tmp_path / "h.txt", np.arange(3) * 0.1, poses(3))
        read_ground_truth(tmp_path / "h.txt")  # millimetres of motion in metres: plausible
    assert caplog.text == ""


def test_quaternions_are_xyzw_with_w_non_negative_and_round_trip():
    from ride_vo.datasets.conventions import matrix_to_quat_xyzw, quat_xyzw_to_matrix

    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)  # 60 degrees about z: (0, 0, sin 30, cos 30)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(matrix_to_quat_xyzw(Rz), [0, 0, 0.5, np.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(
        matrix_to_quat_xyzw(np.diag([1.0, -1, -1])), [1, 0, 0, 0], atol=1e-12
    )
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        R = quat_xyzw_to_matrix(q)  # normalises
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = matrix_to_quat_xyzw(R)
        assert q2[3] >= 0
        np.testing.assert_allclose(q2, np.sign(q[3]) * q / np.linalg.norm(q), atol=1e-9)
