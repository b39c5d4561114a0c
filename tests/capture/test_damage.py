"""The corruption campaign (benchmarks/bench_take_damage.py) as tests: every damage is reported by verify, recover
keeps every intact frame byte for byte, every lost frame is a gap, and nothing outside the take changes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from benchmarks.bench_take_damage import CAMS, FRAMES, cases, hostile_manifests, make_take, run_case
from capture.errors import TakeCorruptError, TakeFormatError
from capture.index import read_index
from capture.manifest import CameraStream, StreamIntrinsics
from capture.reader import Take
from capture.records import FrameRecord
from capture.recover import REASON_TAIL, recover
from capture.verify import verify
from capture.writer import Progress, TakeWriter, progress_path

CASES = cases()
REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name,cam,damage,crash", CASES, ids=[c[0] for c in CASES])
def test_damaged_file_is_reported_and_every_intact_frame_recovered(
    tmp_path: Path, name: str, cam: str, damage: object, crash: bool
) -> None:
    r = run_case(tmp_path, name, cam, damage, crash)  # type: ignore[arg-type]
    assert r["verify_reported"], f"{name}: verify passed a damaged file"
    assert r["intact_lost"] == 0, r
    assert r["kept_with_changed_bytes"] == 0, r
    assert r["accounted"], f"{name}: frames kept + frames in gaps != {FRAMES}: {r}"
    assert r["verify_after_ok"], r
    assert not r["written_outside"]
    assert r["original_kept"] and not r["nothing_to_do"]


def test_hostile_or_missing_manifests_are_refused_and_nothing_outside_changes(tmp_path: Path) -> None:
    rows = hostile_manifests(tmp_path)
    assert len(rows) == 6
    for r in rows:
        assert r["verify_reported"] and r["recover_refused"] and not r["written_outside"], r
    by = {r["case"]: r["message"] for r in rows}
    assert "not a safe file name" in by["camera id ../outside/victim"]
    assert "is not readable JSON" in by["garbage take.json"]


def test_a_clean_complete_take_has_nothing_to_recover(tmp_path: Path) -> None:
    take_dir = make_take(tmp_path)
    before = {p.name: p.read_bytes() for p in take_dir.iterdir() if p.is_file()}
    report = recover(take_dir)
    assert report.nothing_to_do and not report.cameras
    assert {p.name: p.read_bytes() for p in take_dir.iterdir() if p.is_file()} == before


def test_damaged_or_hostile_index_is_reported_and_rebuilt(tmp_path: Path) -> None:
    take_dir = make_take(tmp_path)
    idx = take_dir / "index.json"
    good = json.loads(idx.read_text())
    idx.write_bytes(b"garbage")
    assert any("index.json is unreadable" in p for p in verify(take_dir).problems)
    body = dict(good)
    body["sets"] = [dict(s) for s in good["sets"]]
    body["sets"][0] = {"trigger_index": 0, "frames": {"../outside/victim": {"record": 0, "log_time_ns": 1}}}
    idx.write_text(json.dumps(body))
    problems = verify(take_dir).problems
    assert any("names camera '../outside/victim'" in p for p in problems), problems
    with pytest.raises(TakeFormatError, match=r"no camera '\.\./outside/victim'"):  # never opened as a path
        Take.open(take_dir).sync_set(0)
    idx.unlink()
    report = recover(take_dir)  # a complete take with its index gone: the files are clean, the index rebuilt
    assert report.nothing_to_do
    assert read_index(take_dir) is None
    assert len(Take.open(take_dir).index()) == FRAMES  # rebuilt from the files when read


def test_incomplete_sync_sets_are_counted(tmp_path: Path) -> None:
    take_dir = make_take(tmp_path, crash=True)
    p = take_dir / "cam1.mcap"
    with p.open("r+b") as fh:
        fh.truncate(p.stat().st_size // 2)
    recover(take_dir)
    report = verify(take_dir)
    assert report.ok, report.problems
    assert report.sync_sets == FRAMES and report.complete_sync_sets < FRAMES
    assert any("sync sets are incomplete" in n and "cam1" in n for n in report.notes), report.notes
    m = Take.open(take_dir).manifest
    assert m.sync_stats["complete_sets"] == report.complete_sync_sets
    assert m.sync_stats["missing_per_camera"]["cam1"] == FRAMES - report.complete_sync_sets
    tail = [g for g in m.drops.gaps if g.camera_id == "cam1"]
    assert sum(g.count for g in tail) + m.frame_counts["cam1"] == FRAMES


def test_recover_without_space_for_its_copy_leaves_the_original_untouched(tmp_path: Path) -> None:
    """The copy recover writes beside a file cannot be written (a file-size limit stands in for a full disk):
    recover says what to do and the damaged original stays exactly where and as it was."""
    take_dir = make_take(tmp_path, crash=True)
    before = {p.name: p.read_bytes() for p in take_dir.iterdir() if p.is_file()}
    code = (
        "import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
        "from capture.recover import recover; recover(sys.argv[1])"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code, str(take_dir)], capture_output=True, text=True, env=env)
    assert out.returncode != 0
    assert "cannot write the recovered copy" in out.stderr and "the original is untouched" in out.stderr
    assert {p.name: p.read_bytes() for p in take_dir.iterdir() if p.is_file()} == before
    assert not (take_dir / "originals").exists()
    report = recover(take_dir)  # with room again it goes through
    assert report.frames_kept == 2 * FRAMES


def test_a_crafted_camera_id_never_becomes_a_path(tmp_path: Path) -> None:
    take_dir = make_take(tmp_path, crash=True)
    (tmp_path / "outside").mkdir()
    victim = tmp_path / "outside" / "victim.mcap"
    victim.write_bytes(b"keep")
    m = json.loads((take_dir / "take.json").read_text())
    m["cameras"][0]["camera_id"] = "../outside/victim"
    (take_dir / "take.json").write_text(json.dumps(m))
    with pytest.raises(TakeCorruptError, match="not a safe file name"):
        recover(take_dir)
    assert victim.read_bytes() == b"keep"


@pytest.mark.parametrize("closed", [True, False], ids=["finished file", "file without summary"])
def test_verify_decodes_its_sample_in_one_pass_or_two(tmp_path: Path, closed: bool) -> None:
    """The sample (first, middle, last frame) is decoded whether or not the file says how many frames it holds;
    a frame written with bytes that are no image (its CRC holds: the writer wrote them) is reported."""
    intr = StreamIntrinsics(width=8, height=6, K=[[5.0, 0, 4], [0, 5.0, 3], [0, 0, 1]])
    cams = [CameraStream(camera_id=c, colour_encoding="jpeg", colour=intr) for c in CAMS]
    w = TakeWriter.create(tmp_path, "t", rig_config={}, cameras=cams)
    jpg = cv2.imencode(".jpg", np.zeros((6, 8, 3), np.uint8))[1].tobytes()
    for i in range(21):
        for c in CAMS:
            rec = FrameRecord(c, i, 1, i, i / 30, i / 30, i / 30, None, "jpeg", jpg, None)
            w.write(
                replace(rec, colour_data=b"not a jpeg") if (c, i) in {("cam0", 10), ("cam1", 20)} else rec
            )
    w.flush()
    if closed:
        w.close()
    report = verify(tmp_path / "t")
    bad = [p for p in report.problems if "does not decode" in p]
    assert bad == ["cam0: frame 10 does not decode to the declared image",
                   "cam1: frame 20 does not decode to the declared image"], report.problems  # fmt: skip
    assert report.cameras["cam0"].sampled == 3 and report.cameras["cam0"].decoded_ok == 2
    if not closed:
        for f in w._files.values():
            f.fh.close()
            f.closed = True


def test_the_daemons_commit_keeps_an_original_only_when_it_was_damaged(tmp_path: Path) -> None:
    """recover_camera (the daemon's commit of a camera whose worker stopped mid-take) replaces an unfinished file
    by its clean copy; a file with damage inside is kept in originals/ as well."""
    from capture.recover import recover_camera

    take_dir = make_take(tmp_path, crash=True)
    p = take_dir / "cam1.mcap"
    with p.open("r+b") as fh:  # a torn tail: the chunk the worker was writing when it died
        fh.truncate(p.stat().st_size - 1000)
    rec, summary = recover_camera(take_dir, "cam1")
    assert rec.rewritten and not rec.originals and not (take_dir / "originals").exists()
    assert summary.count == rec.frames_kept > 0
    data = bytearray((take_dir / "cam0.mcap").read_bytes())
    data[len(data) // 3] ^= 0x01  # damage inside: worth keeping for whoever looks at it
    (take_dir / "cam0.mcap").write_bytes(bytes(data))
    rec, _ = recover_camera(take_dir, "cam0")
    assert rec.originals == ("originals/cam0.mcap",)
    assert (take_dir / "originals" / "cam0.mcap").read_bytes() == bytes(data)


def test_a_crash_left_takes_unflushed_tail_is_counted_from_the_recorders_progress(tmp_path: Path) -> None:
    """Every camera lost the same unflushed tail (killed together): the files alone cannot tell, the recorders'
    progress files can. The newest frame any recorder took is when the take was still running."""
    take_dir = make_take(tmp_path, crash=True)
    last = 10.0 + (FRAMES - 1) / 30.0  # the last frame on disk
    p = Progress(take_dir, "cam0")
    p.update(last + 12 / 30.0, FRAMES + 12)  # cam0's recorder had taken 12 more frames
    p.close()
    p = Progress(take_dir, "cam1")
    p.update(last + 5 / 30.0, FRAMES + 5)  # cam1's progress is older: the take ran on (cam0 saw it)
    p.close()
    recover(take_dir)
    m = Take.open(take_dir).manifest
    tails = {
        c: sum(g.count for g in m.drops.gaps if g.camera_id == c and g.reason == REASON_TAIL) for c in CAMS
    }
    assert tails == {"cam0": 12, "cam1": 12}, m.drops.gaps
    assert not progress_path(take_dir, "cam0").exists()  # the manifest counts them now
