"""SuPeR protocol pieces with known answers."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from ride_vo.errors import InputError
from ride_vo.eval import tracking as T


def test_move_points_uses_the_mean_motion_of_the_four_nearest_matches():
    kp_ref = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [50, 50]], float)
    motion = np.array([[1, 0], [3, 0], [1, 2], [3, 2], [100, 100]], float)
    out = T.move_points([[0.5, 0.5]], kp_ref, kp_ref + motion)
    assert np.allclose(out, [[0.5 + 2.0, 0.5 + 1.0]])  # the far match is ignored
    # fewer matches than 4: all of them; none: NaN
    assert np.allclose(T.move_points([[0, 0]], kp_ref[:1], kp_ref[:1] + 5), [[5, 5]])
    assert np.isnan(T.move_points([[0, 0]], np.zeros((0, 2)), np.zeros((0, 2)))).all()


def test_labels_homogeneous_and_missing(tmp_path):
    lab = np.array([[20.0, 10.0, 1.0], [40.0, 30.0, 2.0], [0.0, 0.0, 0.0], [-1.0, 5.0, 1.0]])
    xy, ok = T.labels_xy(lab)
    assert ok.tolist() == [True, True, False, False]
    assert np.allclose(xy[:2], [[20, 10], [20, 15]])
    # a pickle holding {'gt': {...}} or the dict itself
    for obj in ({"gt": {"000020": lab, "000010": lab}}, {"000010": lab, "000020": lab}):
        p = tmp_path / "labels.pkl"
        p.write_bytes(pickle.dumps(obj))
        assert list(T.read_labels(p)) == ["000010", "000020"]
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="bad.pkl"):
        T.read_labels(tmp_path / "bad.pkl")


def test_benchmark_with_a_perfect_tracker_scores_zero():
    """A 'method' whose keypoints are exactly the labelled points gives zero error."""
    from ride_vo.features.base import Features

    rng = np.random.default_rng(0)
    base = rng.uniform(20, 180, (60, 2))
    labels = {}
    pos = {}
    for k, key in enumerate(["000010", "000020", "000030"]):
        pos[key] = base + [3.0 * k, -2.0 * k]  # everything translates
        labels[key] = np.c_[pos[key][:20], np.ones(20)]

    class Perfect:
        label = "perfect"

        def extract(self, img):
            key = f"{int(img[0, 0]):06d}"
            kp = pos[key].astype(np.float32)
            return Features(
                kp,
                np.ones(len(kp), np.float32),
                np.eye(len(kp), dtype=np.float32),
                np.full(len(kp), np.nan, np.float32),
                (200, 200),
            )

        def match(self, f0, f1):
            return np.stack([np.arange(len(f0))] * 2, 1)

    def frames(key):
        img = np.zeros((200, 200), np.uint8)
        img[0, 0] = int(key)
        return img

    res = T.tracking_benchmark(frames, labels, [Perfect()], gms=False)["perfect"]
    assert res["mean_error"] == pytest.approx(0.0, abs=1e-6)
    assert len(res["per_point"]) == 20 and list(res["per_frame"]) == ["000020", "000030"]


def test_no_motion_error_is_the_motion_scale():
    ref = np.c_[np.random.default_rng(0).uniform(10, 90, (20, 2)), np.ones(20)]
    moved = ref.copy()
    moved[:, 0] += 3.0
    hidden = moved.copy()
    hidden[:5] = 0.0  # missing labels are skipped
    labels = {"000010": ref, "000020": moved, "000030": hidden}
    assert T.no_motion_error(labels, 100) == pytest.approx(0.03)


def test_a_generated_sequence_replaces_only_an_earlier_generated_one(tmp_path):
    folder = tmp_path / "gen"
    T.write_deforming_sequence(folder, size=(64, 48), n_frames=31)
    assert (folder / "rgb" / "000030-left.png").is_file()
    assert json.loads((folder / "synth.json").read_text())["kind"] == "warp"
    # a new sequence into the same folder replaces the earlier one, nothing mixed
    T.write_deforming_sequence(folder, size=(64, 48), n_frames=21)
    names = sorted(p.name for p in (folder / "rgb").iterdir())
    assert names == [f"{i:06d}-left.png" for i in range(21)]  # frames 21..30 gone
    assert list(T.read_labels(folder / "labels.pkl")) == ["000010", "000020"]
    # a user's file in it: refused, kept
    (folder / "rgb" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"holds rgb/notes.txt\); choose a new or empty"):
        T.write_deforming_sequence(folder, size=(64, 48), n_frames=21)
    assert (folder / "rgb" / "000020-left.png").is_file()
    # SuPeR's own layout, without the marker: refused, untouched
    super_ = tmp_path / "super"
    (super_ / "rgb").mkdir(parents=True)
    (super_ / "labels.pkl").write_text("USER")
    with pytest.raises(InputError, match="has no synth.json"):
        T.write_deforming_sequence(super_, size=(64, 48), n_frames=21)
    assert (super_ / "labels.pkl").read_text() == "USER"
    assert T.check_synthetic_folder(tmp_path / "new") is False
