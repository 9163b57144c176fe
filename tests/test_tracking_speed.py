"""The tracker's speed machinery: prefetched intake gives the same outputs as a sequential
run, the time per stage accounts for the whole wall time, the device choice, int8 models."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest
from tracker_scene import make_sequence

from ride_vo import outputs
from ride_vo.datasets import open_sequence
from ride_vo.errors import InputError, NotAvailableError
from ride_vo.tracker import TrackerConfig, track


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root, _ = make_sequence(
        tmp_path_factory.mktemp("seq") / "s", n_frames=10, black=(4,), corrupt=(7,)
    )
    return root


@pytest.mark.parametrize("features", ["orb", "sift"])
def test_prefetched_intake_gives_the_same_outputs_bit_for_bit(scene, tmp_path, features):
    cfg = TrackerConfig(features=features, max_keypoints=800, record=False)
    runs = {}
    for depth in (0, 1, 3):
        res = track(
            open_sequence(scene), replace(cfg, prefetch_frames=depth), tmp_path / str(depth)
        )
        runs[depth] = res
        assert res.summary["pipelined"] == (depth > 0)
    a = runs[0]
    # a black and a corrupt frame on the way: the skip/lost records line up too
    assert [r.status for r in a.frames].count("skipped") == 1
    assert a.summary["frames_posed"] >= 7
    for depth in (1, 3):
        b = runs[depth]
        assert [(r.index, r.status, r.reason, r.kf, r.matches, r.inliers) for r in b.frames] == [
            (r.index, r.status, r.reason, r.kf, r.matches, r.inliers) for r in a.frames
        ]
        np.testing.assert_array_equal(b.poses()[1], a.poses()[1])
        for k0, k1 in zip(a.keyframes, b.keyframes, strict=True):
            np.testing.assert_array_equal(k0.T_wc, k1.T_wc)
            np.testing.assert_array_equal(k0.features.descriptors, k1.features.descriptors)
        # and the files on disk
        for name in (outputs.TRAJECTORY, outputs.KEYFRAMES, outputs.POINTS):
            assert (tmp_path / str(depth) / name).read_bytes() == (
                tmp_path / "0" / name
            ).read_bytes()


def test_time_per_stage_sums_to_the_wall_time(scene, tmp_path):
    res = track(open_sequence(scene), TrackerConfig(features="orb", record=True), tmp_path / "o")
    s = res.summary
    ms = s["ms_per_frame"]
    for stage in ("read", "rectify", "features", "matching", "pose", "depth", "keyframe",
                  "record", "write", "overlap", "other"):  # fmt: skip
        assert stage in ms, stage
    assert sum(ms.values()) == pytest.approx(s["wall_ms_per_frame"], rel=1e-9)
    assert s["wall_ms_per_frame"] * s["frames_processed"] == pytest.approx(
        1e3 * s["elapsed_s"], rel=1e-9
    )
    # what the stages leave unexplained is small: the loop's own bookkeeping
    assert abs(ms["other"]) < 0.2 * s["wall_ms_per_frame"]
    assert ms["overlap"] <= 0.5  # the worker's intake is hidden, not added
    assert 0 < s["backend_ms"]["median"] <= s["backend_ms"]["mean"] * 3


def test_device_choice(tmp_path, monkeypatch):
    import ride_vo.features as features
    import ride_vo.tracking.extraction as extraction
    from ride_vo.tracker import Tracker

    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    seq = open_sequence(root)
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: False)
    with pytest.raises(InputError, match="CUDA"):
        Tracker(seq, TrackerConfig(features="ride-t", device="cuda", record=False), tmp_path / "a")
    with pytest.raises(InputError, match="device"):
        Tracker(seq, TrackerConfig(features="orb", device="tpu", record=False), tmp_path / "b")
    seen: dict[str, dict] = {}
    real = features.load_extractor

    def spy(name, **opts):
        seen[name] = dict(opts)
        return real("orb", max_keypoints=opts["max_keypoints"])

    monkeypatch.setattr(features, "load_extractor", spy)
    t = Tracker(seq, TrackerConfig(features="ride-t", device="cpu", record=False), tmp_path / "c")
    assert seen["ride-t"]["providers"] == ["CPUExecutionProvider"] and t.device == "cpu"
    assert seen["ride-t"]["input_size"] == 320  # the CPU size
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: True)
    t = Tracker(seq, TrackerConfig(features="ride-t", device="cuda", record=False), tmp_path / "d")
    assert seen["ride-t"]["providers"][0] == "CUDAExecutionProvider" and t.device == "cuda"
    assert "input_size" not in seen["ride-t"]  # full size on the GPU
    t = Tracker(
        seq, TrackerConfig(features="ride-t", precision="int8", record=False), tmp_path / "e"
    )
    assert seen["ride-t"]["precision"] == "int8"


def test_run_cli_device_cuda_without_cuda_is_one_clear_line(tmp_path, capsys):
    import ride_vo.tracking.extraction as extraction
    from ride_vo.cli import main

    if extraction._onnx_gpu():
        pytest.skip("this machine has CUDA")
    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    code = main(["run", str(root), "--device", "cuda", "-o", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "CUDA" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_recording_is_batched_into_few_chunks(scene, tmp_path):
    import rerun.chunk as rc

    track(open_sequence(scene), TrackerConfig(features="orb", record=True), tmp_path / "r")
    chunks = list(rc.RrdReader(str(tmp_path / "r" / outputs.RECORDING)).stream().to_chunks())
    per_entity: dict[str, int] = {}
    rows: dict[str, int] = {}
    for c in chunks:
        e = str(c.entity_path)
        per_entity[e] = per_entity.get(e, 0) + 1
        rows[e] = rows.get(e, 0) + c.num_rows
    # ten frames of scalars: one row per frame, far fewer chunks than rows
    e = "/plots/inliers_and_matches/inliers"
    assert rows[e] >= 8 and per_entity[e] <= rows[e] // 2


def test_int8_export_and_precision_option(tmp_path):
    import cv2

    from ride_vo.cli import main
    from ride_vo.features import default_model_path, packaged_model_dir
    from ride_vo.features.ride import RideExtractor

    pytest.importorskip("onnx")
    src = packaged_model_dir() / "ride-t.onnx"
    if not src.is_file():
        pytest.skip("no shipped ride-t")
    m = tmp_path / "m.onnx"
    shutil.copy(src, m)
    shutil.copy(src.with_suffix(".json"), m.with_suffix(".json"))
    with pytest.raises(NotAvailableError, match="int8"):
        RideExtractor(m, precision="int8")  # not exported yet: says how to make it (exit 3)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for k in range(1, 5):
        img = cv2.GaussianBlur((rng.random((96, 128)) * 255).astype(np.uint8), (5, 5), 1.5)
        cv2.imwrite(str(imgs / f"frame_{k:05d}.png"), img)
    with pytest.raises(InputError, match="frames 1-4"):
        from ride_vo.commands.export import calibration_images

        calibration_images(imgs, "1-9", 2)
    assert main(["export", str(m), "--int8", str(imgs), "--calibration-frames", "1-4",
                 "--calibration-count", "2", "--calibration-size", "0"]) == 0  # fmt: skip
    q = tmp_path / "m.int8.onnx"
    meta = json.loads(q.with_suffix(".json").read_text())
    assert meta["precision"] == "int8"
    assert meta["quantization"]["calibration_frames"]["files"] == [
        "frame_00001.png",
        "frame_00004.png",
    ]
    import onnx

    ops = {n.op_type for n in onnx.load(str(q)).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    img = cv2.imread(str(imgs / "frame_00002.png"), cv2.IMREAD_GRAYSCALE)
    f32 = RideExtractor(m, max_keypoints=200)(img)
    f8 = RideExtractor(m, max_keypoints=200, precision="int8")(img)
    assert len(f8) > 50 and f8.descriptors.shape[1] == f32.descriptors.shape[1]
    assert not np.array_equal(f8.descriptors, f32.descriptors[: len(f8)])  # really quantised
    assert default_model_path("ride-t").name == "ride-t.onnx"


def test_auto_precision_is_int8_on_the_cpu_where_the_model_exists(tmp_path, monkeypatch):
    import ride_vo.tracking.extraction as extraction

    monkeypatch.setenv("RIDE_VO_MODEL_DIR", str(tmp_path))
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: False)
    cfg = TrackerConfig(precision="auto")
    (tmp_path / "ride-t.onnx").write_bytes(b"")
    assert extraction.resolve_precision(cfg, "ride-t") == "fp32"  # no int8 file
    (tmp_path / "ride-t.int8.onnx").write_bytes(b"")
    assert extraction.resolve_precision(cfg, "ride-t") == "int8"
    assert extraction.resolve_precision(replace(cfg, precision="fp32"), "ride-t") == "fp32"
    assert extraction.resolve_precision(cfg, "orb") == ""  # classical: no precision
    assert TrackerConfig().precision == "auto"  # the default
    (tmp_path / "ride-t.int8.json").write_text(
        json.dumps({"quantization": {"calibration_frames": {"source_sha256": "0" * 64}}})
    )
    assert extraction.resolve_precision(cfg, "ride-t") == "fp32"  # a stale copy: skipped
    (tmp_path / "ride-t.int8.json").unlink()
    monkeypatch.setattr(extraction, "_onnx_gpu", lambda: True)
    assert extraction.resolve_precision(cfg, "ride-t") == "fp32"  # the GPU runs fp32
    with pytest.raises(InputError, match="precision"):
        extraction.resolve_precision(replace(cfg, precision="fp8"), "ride-t")


def test_learned_extractor_threads_do_not_spin(tmp_path):
    from ride_vo.features import default_model_path
    from ride_vo.tracker import Tracker

    if not default_model_path("ride-t").is_file():
        pytest.skip("no ride-t model")
    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    key = "session.intra_op.allow_spinning"
    t = Tracker(open_sequence(root), TrackerConfig(features="ride-t", record=False), tmp_path / "a")
    assert t.extractor.session.get_session_options().get_session_config_entry(key) == "0"
    f = t.extractor(np.full((64, 80), 128, np.uint8))  # the rebuilt session still runs
    assert f.descriptors.shape[1] == t.extractor.descriptor_dim
    cfg = TrackerConfig(features="ride-t", record=False, onnx_spinning=True)
    t = Tracker(open_sequence(root), cfg, tmp_path / "b")
    with pytest.raises(RuntimeError):  # onnxruntime's default: the key is not set at all
        t.extractor.session.get_session_options().get_session_config_entry(key)


def test_onnx_threads_setting_reaches_the_extractor_session(tmp_path):
    """``onnx_threads`` sets onnxruntime's intra-op threads, sleeping or spinning; 0 (auto)
    gives one more than the cores while frames are prefetched and onnxruntime's default
    when extraction is sequential; a negative count is an input error."""
    from ride_vo.features import default_model_path
    from ride_vo.tracker import Tracker

    if not default_model_path("ride-t").is_file():
        pytest.skip("no ride-t model")
    root, _ = make_sequence(tmp_path / "seq", n_frames=2)
    for spin in (False, True):
        cfg = TrackerConfig(features="ride-t", record=False, onnx_threads=1, onnx_spinning=spin)
        t = Tracker(open_sequence(root), cfg, tmp_path / f"s{spin}")
        assert t.extractor.session.get_session_options().intra_op_num_threads == 1
    t = Tracker(open_sequence(root), TrackerConfig(features="ride-t", record=False), tmp_path / "d")
    assert t.extractor.session.get_session_options().intra_op_num_threads == os.cpu_count() + 1
    cfg = TrackerConfig(features="ride-t", record=False, prefetch_frames=0)
    t = Tracker(open_sequence(root), cfg, tmp_path / "q")
    assert t.extractor.session.get_session_options().intra_op_num_threads == 0
    with pytest.raises(InputError, match="onnx_threads"):
        Tracker(
            open_sequence(root), TrackerConfig(features="ride-t", onnx_threads=-1), tmp_path / "e"
        )
    # a count no machine can use is refused before any thread starts (100,000 took 16 GB)
    with pytest.raises(InputError, match=r"onnx_threads 100000 is more than 8 per core"):
        TrackerConfig.from_dict({"onnx_threads": 100_000})
    assert TrackerConfig.from_dict({"onnx_threads": 8 * os.cpu_count()}).onnx_threads > 0


def _rrd_rows(path):
    """Every row of an .rrd per entity (timelines included, row ids and log times out),
    without the per-stage timings, which differ from run to run."""
    import rerun.chunk as rc

    out: dict[str, list[str]] = {}
    for chunk in rc.RrdReader(str(path)).stream().to_chunks():
        e = str(chunk.entity_path)
        if e.startswith("/plots/time_ms") or e == "/__properties":
            continue
        b = chunk.to_record_batch()
        keep = [
            n for n in b.schema.names if n not in ("rerun.controls.RowId", "log_time", "log_tick")
        ]
        for row in b.select(keep).to_pylist():
            out.setdefault(e, []).append(json.dumps(row, sort_keys=True, default=str))
    return {k: sorted(v) for k, v in out.items()}


def test_background_recording_holds_the_same_rows(scene, tmp_path):
    cfg = TrackerConfig(features="orb", max_keypoints=800, record=True)
    res = {}
    for bg in (False, True):
        res[bg] = track(
            open_sequence(scene), replace(cfg, record_background=bg), tmp_path / str(bg)
        )
        assert res[bg].summary["recording_error"] is None
    a, b = (_rrd_rows(tmp_path / str(bg) / outputs.RECORDING) for bg in (False, True))
    assert "/world/camera/image/matches" in a and len(a["/world/camera"]) >= 7
    assert a == b
    for name in (outputs.TRAJECTORY, outputs.KEYFRAMES, outputs.POINTS):
        assert (tmp_path / "True" / name).read_bytes() == (tmp_path / "False" / name).read_bytes()
    # the worker's time is still the run's: the stages sum to the wall time
    s = res[True].summary
    assert sum(s["ms_per_frame"].values()) == pytest.approx(s["wall_ms_per_frame"], rel=1e-9)


def test_a_failing_recorder_stops_the_recording_not_the_run(scene, tmp_path, monkeypatch, caplog):
    from ride_vo.commands.run import report
    from ride_vo.recording import Recorder

    def broken(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(Recorder, "log_features", broken)
    for bg in (False, True):
        cfg = TrackerConfig(features="orb", record=True, record_background=bg)
        out = tmp_path / str(bg)
        s = track(open_sequence(scene), cfg, out).summary
        assert s["recording_error"] == "OSError: disk full"
        assert s["status"] == "finished" and s["frames_posed"] >= 7
        assert (out / outputs.TRAJECTORY).read_text().count("\n") >= 7
        assert json.loads((out / outputs.SUMMARY).read_text())["recording_error"]
        assert (out / outputs.RECORDING).stat().st_size > 0  # what was logged is kept
        assert "recording     stopped early (OSError: disk full)" in report(s, out)
    assert caplog.text.count("recording stopped") == 2


def test_a_slow_opening_recorder_holds_the_same_rows_and_frames_wait_for_it(
    scene, tmp_path, monkeypatch
):
    """While run.rrd is still opening on its thread, frames wait in the recording observer
    (at most OPENING_FRAMES, then the tracker waits) and go out in order once it is open."""
    import threading

    from ride_vo.recording import Recorder
    from ride_vo.tracking.observers import RecordingObserver

    cfg = TrackerConfig(features="orb", max_keypoints=800, record=True)
    track(open_sequence(scene), cfg, tmp_path / "prompt")
    gate = threading.Event()
    opened = Recorder._open
    waited: list[int] = []

    def slow_open(self, path, app_id):
        gate.wait(30)  # opens only when the test lets it
        opened(self, path, app_id)

    submit = RecordingObserver._submit

    def spy(self, calls):
        waited.append(len(self._pending))
        if len(self._pending) == RecordingObserver.OPENING_FRAMES:
            gate.set()  # the next frame would make the tracker wait: let the opening finish
        submit(self, calls)

    monkeypatch.setattr(Recorder, "_open", slow_open)
    monkeypatch.setattr(RecordingObserver, "_submit", spy)
    monkeypatch.setattr(RecordingObserver, "OPENING_FRAMES", 4)  # fewer than the run's frames
    res = track(open_sequence(scene), cfg, tmp_path / "slow")
    assert res.summary["recording_error"] is None
    assert waited[: RecordingObserver.OPENING_FRAMES + 1] == list(
        range(RecordingObserver.OPENING_FRAMES + 1)
    )
    a, b = (_rrd_rows(tmp_path / d / outputs.RECORDING) for d in ("prompt", "slow"))
    assert "/world/camera/image/matches" in a and a == b
