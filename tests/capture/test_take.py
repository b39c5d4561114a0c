"""The take format: written by TakeWriter, read back by the mcap library's own reader and by capture."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from capture.errors import TakeFormatError, TakeNameError, TakeVersionError
from capture.manifest import CameraStream, StreamIntrinsics
from capture.reader import Take
from capture.records import FrameRecord
from capture.recover import recover
from capture.verify import verify
from capture.writer import TakeWriter

CAMS = ["cam1", "cam2", "cam3"]
N = 30
W, H = 64, 48
K = [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]


def stream(cid: str) -> CameraStream:
    intr = StreamIntrinsics(width=W, height=H, K=K, dist=[0.1, -0.01, 0.0, 0.0, 0.0])
    T = [[1.0, 0, 0, 0.5], [0, 1.0, 0, 0], [0, 0, 1.0, 1.2], [0, 0, 0, 1.0]]
    return CameraStream(
        camera_id=cid, colour_encoding="jpeg", colour=intr, depth=intr, T_world_cam=T, device_id=f"mx-{cid}"
    )


def frame(cid: str, i: int, rng: np.random.Generator) -> tuple[FrameRecord, np.ndarray]:
    img = np.full((H, W, 3), (i * 8) % 255, np.uint8)
    ok, jpg = cv2.imencode(".jpg", img)
    assert ok
    depth = rng.integers(0, 65535, size=(H, W), dtype=np.uint16)
    t = 100.0 + i / 30.0 + CAMS.index(cid) * 1e-4
    rec = FrameRecord(
        camera_id=cid,
        sequence=i,
        session=1,
        trigger_index=i,
        device_ts_s=t - 99,
        host_ts_s=t + 0.01,
        rig_ts_s=t,
        exposure_us=8000.0,
        colour_format="jpeg",
        colour_data=jpg.tobytes(),
        depth_mm=depth,
        iso=400,
        temperature_c=41.5,
    )
    return rec, depth


def write_take(
    tmp: Path, *, drop: tuple[str, int] | None = None, close: bool = True
) -> tuple[TakeWriter, dict[tuple[str, int], np.ndarray]]:
    rng = np.random.default_rng(0)
    w = TakeWriter.create(
        tmp, "take_001", rig_config={"cameras": CAMS}, cameras=[stream(c) for c in CAMS], notes="t"
    )
    depths = {}
    for i in range(N):
        for c in CAMS:
            if drop == (c, i):
                continue
            rec, d = frame(c, i, rng)
            w.write(rec)
            depths[(c, i)] = d
    if close:
        w.close(sync_stats={"spread_max_ms": 0.2})
    return w, depths


def test_independent_reader_sees_foxglove_schemas_and_exact_depth(tmp_path: Path) -> None:
    _, depths = write_take(tmp_path)
    take_dir = tmp_path / "take_001"
    for c in CAMS:
        with (take_dir / f"{c}.mcap").open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None
            schemas = {s.name for s in summary.schemas.values()}
            assert {
                "foxglove.CompressedImage",
                "foxglove.RawImage",
                "foxglove.CameraCalibration",
                "foxglove.FrameTransform",
            } <= schemas
            counts = {
                summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()
            }  # type: ignore[union-attr]
            assert counts == {
                f"/{c}/colour": N,
                f"/{c}/depth": N,
                f"/{c}/meta": N,
                f"/{c}/calibration": 2,
                f"/{c}/tf": 1,
            }
            for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[f"/{c}/depth"]):
                assert decoded.encoding == "16UC1"
                arr = np.frombuffer(decoded.data, "<u2").reshape(decoded.height, decoded.width)
                np.testing.assert_array_equal(arr, depths[(c, message.sequence)])
                assert message.log_time == round(
                    (100.0 + message.sequence / 30.0 + CAMS.index(c) * 1e-4) * 1e9
                )
    manifest = json.loads((take_dir / "take.json").read_text())
    assert manifest["status"] == "complete" and manifest["format_version"] == 1
    assert manifest["frame_counts"] == {c: N for c in CAMS}


def test_reader_sync_sets_with_a_dropped_frame(tmp_path: Path) -> None:
    write_take(tmp_path, drop=("cam2", 7))
    take = Take.open(tmp_path / "take_001")
    assert take.manifest.drops.count == 1 and take.manifest.drops.gaps[0].after_sequence == 6
    sets = list(take.sync_sets())
    assert len(sets) == N
    assert set(sets[7]) == {"cam1", "cam3"}
    assert all(set(s) == set(CAMS) for i, s in enumerate(sets) if i != 7)
    fr = sets[3]["cam1"]
    assert fr.colour_bgr is not None and fr.colour_bgr.shape == (H, W, 3) and fr.depth_mm is not None
    assert fr.iso == 400 and fr.trigger_index == 3
    one = take.sync_set(12)
    assert set(one) == set(CAMS) and one["cam3"].sequence == 12
    near = take.at_time(100.0 + 20 / 30.0 + 0.004)
    assert near["cam1"].trigger_index == 20
    assert verify(take).ok, verify(take).problems


def test_verify_flags_edited_counts_and_truncation(tmp_path: Path) -> None:
    write_take(tmp_path)
    take_dir = tmp_path / "take_001"
    report = verify(take_dir)
    assert report.ok, report.problems
    assert report.sync_sets == N and report.sync_spread_max_s is not None and report.sync_spread_max_s < 1e-3
    m = json.loads((take_dir / "take.json").read_text())
    m["frame_counts"]["cam2"] = 31
    (take_dir / "take.json").write_text(json.dumps(m))
    assert any("cam2: manifest says 31" in p for p in verify(take_dir).problems)
    m["frame_counts"]["cam2"] = N
    (take_dir / "take.json").write_text(json.dumps(m))
    p = take_dir / "cam3.mcap"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    problems = verify(take_dir).problems
    assert any("cam3" in q and "truncated" in q for q in problems), problems


def test_newer_format_version_is_refused(tmp_path: Path) -> None:
    write_take(tmp_path)
    path = tmp_path / "take_001" / "take.json"
    m = json.loads(path.read_text())
    m["format_version"] = 2
    path.write_text(json.dumps(m))
    with pytest.raises(TakeVersionError, match="upgrade rigcap"):
        Take.open(tmp_path / "take_001")


@pytest.mark.parametrize("name", ["", "../x", "a/b", ".hidden", "x" * 101, "sp ace", "..", "-x"])
def test_bad_take_names_are_rejected(tmp_path: Path, name: str) -> None:
    with pytest.raises(TakeNameError, match="invalid take id"):
        TakeWriter.create(tmp_path, name, rig_config={}, cameras=[stream("cam1")])
    assert isinstance(TakeNameError("x", take_id="x"), TakeFormatError)


def test_recover_after_crash(tmp_path: Path) -> None:
    w, _ = write_take(tmp_path, close=False)
    w.flush()  # everything so far is on disk; then more frames that stay unflushed
    rng = np.random.default_rng(1)
    for c in CAMS:
        w.write(frame(c, N, rng)[0])
    crashed = tmp_path / "crashed" / "take_001"
    shutil.copytree(tmp_path / "take_001", crashed)  # the files as a crash would leave them
    originals = {c: (crashed / f"{c}.mcap").read_bytes() for c in CAMS}
    before = verify(crashed)
    assert not before.ok and any("rig takes recover" in p for p in before.problems)
    assert len(list(Take.open(crashed).frames("cam1"))) == N  # readable without summary
    report = recover(crashed)
    take = Take.open(crashed)
    assert take.manifest.status == "recovered"
    for c in CAMS:
        assert N <= report.cameras[c].frames_kept <= N + 1
        assert take.manifest.frame_counts[c] == report.cameras[c].frames_kept
        assert (crashed / "originals" / f"{c}.mcap").read_bytes() == originals[c]  # kept, untouched
        with (crashed / f"{c}.mcap").open("rb") as fh:
            assert make_reader(fh).get_summary() is not None
    assert len(list(take.sync_sets())) >= N
    after = verify(crashed)
    assert after.ok, after.problems
    assert any(n.startswith("recovered;") for n in after.notes)
    assert any("originals/" in n for n in after.notes)
    w.close()


def test_h265_colour_and_a_rebuilt_index(tmp_path: Path) -> None:
    """H.265 access units are stored as the device sent them; a take whose index.json is gone still works."""
    from dataclasses import replace

    rng = np.random.default_rng(3)
    cam = stream("cam1").model_copy(update={"colour_encoding": "h265"})
    w = TakeWriter.create(tmp_path, "hevc", rig_config={}, cameras=[cam])
    units = [b"\x00\x00\x00\x01\x40\x01" + bytes(rng.integers(0, 255, 200, dtype=np.uint8)) for _ in range(5)]
    for i, unit in enumerate(units):
        rec, _ = frame("cam1", i, rng)
        w.write(replace(rec, colour_format="h265", colour_data=unit))
    with pytest.raises(TakeFormatError, match="declares h265"):
        w.write(frame("cam1", 5, rng)[0])  # a JPEG frame into an H.265 stream
    w.close()
    take_dir = tmp_path / "hevc"
    got = list(Take.open(take_dir).frames("cam1"))
    assert [f.colour_data for f in got] == units
    assert all(f.colour_format == "h265" and f.colour_bgr is None for f in got)
    assert verify(take_dir).ok
    (take_dir / "index.json").unlink()
    report = verify(take_dir)
    assert not report.ok and any("index.json is missing" in p for p in report.problems)
    take = Take.open(take_dir)
    assert take.trigger_indices() == [0, 1, 2, 3, 4]  # rebuilt by scanning
    assert take.sync_set(3)["cam1"].colour_data == units[3]


def test_session_restart_and_explained_gaps(tmp_path: Path) -> None:
    """A reconnect restarts the device's sequence; frames dropped on purpose are not called device drops."""
    from dataclasses import replace

    from capture.writer import CameraWriter

    rng = np.random.default_rng(4)
    cw = CameraWriter.open(tmp_path, stream("cam1"))
    for i in (0, 1, 2):
        cw.write(frame("cam1", i, rng)[0])
    cw.record_drop(2, "writer queue full (disk too slow)", in_sequence_gap=True)
    cw.write(frame("cam1", 6, rng)[0])  # 3, 4, 5 missing: 2 explained, 1 a device drop
    with pytest.raises(TakeFormatError, match="must come in order"):
        cw.write(frame("cam1", 6, rng)[0])
    rec = replace(frame("cam1", 7, rng)[0], session=2, sequence=0)
    cw.write(rec)  # new session: sequence restarts, no automatic gap
    summary = cw.close()
    assert [(g.count, g.reason) for g in summary.gaps] == [
        (2, "writer queue full (disk too slow)"),
        (1, "sequence gap"),
    ]
    assert summary.count == 5 and [t for t, _ in summary.index] == [0, 1, 2, 6, 7]
    assert [e.record for _, e in summary.index] == [0, 1, 2, 3, 4]


def test_recover_merges_a_restarted_cameras_parts(tmp_path: Path) -> None:
    """A camera whose worker restarted mid-take wrote <cam>.part1.mcap; a power cut then left both files open:
    recover() rewrites both, merges them into <cam>.mcap and records the restart as a gap."""
    from dataclasses import replace

    from capture.recover import recover
    from capture.writer import CameraWriter, create_take

    rng = np.random.default_rng(5)
    take_dir, _ = create_take(tmp_path, "parts", rig_config={}, cameras=[stream("cam1")])
    w0 = CameraWriter.open(take_dir, stream("cam1"))
    for i in range(10):
        w0.write(frame("cam1", i, rng)[0])
    w0.flush()
    w1 = CameraWriter.open(take_dir, stream("cam1"), part=1)
    for i in range(15, 25):  # the new worker's device starts again at sequence 0; 5 frames were missed
        rec = frame("cam1", i, rng)[0]
        w1.write(replace(rec, sequence=i - 15, session=0))
    w1.flush()
    crashed = tmp_path / "crashed" / "parts"
    shutil.copytree(take_dir, crashed)  # both files as the crash left them: no summaries
    w0.close(), w1.close()
    report = recover(crashed)
    assert report.cameras["cam1"].frames_kept == 20
    assert sorted(p.name for p in crashed.iterdir()) == ["cam1.mcap", "index.json", "originals", "take.json"]
    # both unfinished files are kept as the crash left them; the merged parts' copies are gone
    assert sorted(p.name for p in (crashed / "originals").iterdir()) == ["cam1.mcap", "cam1.part1.mcap"]
    take = Take.open(crashed)
    got = list(take.frames("cam1", decode=False))
    assert [f.trigger_index for f in got] == list(range(10)) + list(range(15, 25))
    assert [f.record for f in got] == list(range(20))
    gaps = take.manifest.drops.gaps
    assert [(g.count, g.reason) for g in gaps] == [(5, "camera worker restarted (continued in a new part)")]
    assert take.sync_set(20)["cam1"].sequence == 5
    assert verify(crashed).ok
