"""Recording takes through the real daemon: CLI over HTTP, worker processes writing MCAP, faults mid-take."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
import yaml
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from capture.reader import Take
from capture.recover import REASON_TAIL
from capture.verify import verify
from tests.rig.daemon.conftest import DaemonProc, start_daemon, stop_daemon, wait_for, wait_ready

FPS = 30.0


def _status(d: DaemonProc) -> dict[str, Any]:
    with d.client() as c:
        return dict(c.get("/api/status").json())


def _streaming(d: DaemonProc) -> bool:
    s = _status(d)
    return all(c["status"] == "streaming" and c["fps"] > 20 for c in s["cameras"].values())


def _start_streaming(d: DaemonProc) -> None:
    r = d.cli("stream", "start")
    assert r.returncode == 0, r.stderr
    wait_for(lambda: _streaming(d))


def _events(d: DaemonProc) -> list[dict[str, Any]]:
    with d.client() as c:
        return list(c.get("/api/events/history").json())


def _takes_dir(d: DaemonProc) -> Path:
    return d.config.parent / "takes"


@contextlib.contextmanager
def own_daemon(tmp_path: Path, edit: Callable[[dict[str, Any]], None] | None = None) -> Iterator[DaemonProc]:
    """A daemon of its own on the two-camera rig, its config changed by ``edit``; streaming when yielded."""
    from tests.conftest import two_camera_config

    config = two_camera_config(tmp_path)
    if edit is not None:
        data = yaml.safe_load(config.read_text())
        edit(data)
        config.write_text(yaml.safe_dump(data))
    state = tmp_path / "state"
    proc = start_daemon(config, state, tmp_path / "daemon.out")
    try:
        d = DaemonProc(proc, state, wait_ready(proc, state), (state / "token").read_text().strip(), config)
        _start_streaming(d)
        yield d
    finally:
        stop_daemon(proc)


def _trigger_runs(take: Take, cid: str) -> list[int | None]:
    return [f.trigger_index for f in take.frames(cid, decode=False)]


def test_record_start_stop_commits_a_synchronized_take(daemon: DaemonProc) -> None:
    # refused clearly before the rig streams
    r = daemon.cli("record", "start", "--take", "early")
    assert r.returncode == 1 and "rig stream start" in r.stderr
    _start_streaming(daemon)
    # path tricks never reach the disk
    for bad in ("../evil", "a/b", ".hidden", "x" * 200):
        r = daemon.cli("record", "start", "--take", bad)
        assert r.returncode == 1 and "invalid take id" in r.stderr, (bad, r.stderr)
    assert not (daemon.config.parent / "evil").exists()
    assert _status(daemon)["state"] == "streaming"

    r = daemon.cli("record", "start", "--take", "t1", "--duration", "3", "--notes", "first take", "--wait",
                   "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    last = json.loads(r.stdout)
    assert last["take"] == "t1" and last["reason"] == "duration reached" and last["drops"] == 0
    # the same window on every camera: exactly duration x fps frames, one per trigger, the same triggers
    assert last["frames"] == {"cam0": 90, "cam1": 90}
    take_dir = _takes_dir(daemon) / "t1"
    take = Take.open(take_dir)
    m = take.manifest
    assert m.status == "complete" and m.notes == "first take" and m.drops.count == 0
    assert m.rig_config["name"] == "sim-2cam-test"
    runs = {c: _trigger_runs(take, c) for c in take.camera_ids}
    assert runs["cam0"] == runs["cam1"]
    first = runs["cam0"][0]
    assert first is not None and runs["cam0"] == list(range(first, first + 90))
    sets = list(take.sync_sets())
    assert len(sets) == 90 and all(set(s) == {"cam0", "cam1"} for s in sets)
    assert sets[10]["cam0"].colour_bgr is not None and sets[10]["cam0"].colour_bgr.shape == (800, 1280, 3)
    assert sets[10]["cam1"].depth_mm is not None and sets[10]["cam1"].depth_mm.shape == (400, 640)
    assert m.sync_stats["complete_sets"] == 90 and m.sync_stats["spread_us_max"] < 1000  # the alarm threshold
    report = verify(take_dir)
    assert report.ok, report.problems
    # the mcap library's own reader sees the Foxglove schemas
    with (take_dir / "cam1.mcap").open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        schemas = {s.name for s in reader.get_summary().schemas.values()}  # type: ignore[union-attr]
        assert {"foxglove.CompressedImage", "foxglove.RawImage", "foxglove.CameraCalibration"} <= schemas
        n_colour = sum(1 for _ in reader.iter_decoded_messages(topics=["/cam1/colour"]))
    assert n_colour == 90

    # a take name can be used once; stop without a take is refused; start/stop by hand works
    r = daemon.cli("record", "start", "--take", "t1")
    assert r.returncode == 1 and "already exists" in r.stderr
    r = daemon.cli("record", "stop")
    assert r.returncode == 1 and "no take is recording" in r.stderr
    assert daemon.cli("record", "start", "--take", "t2").returncode == 0
    s = _status(daemon)
    assert s["state"] == "recording" and s["recording"]["take"] == "t2"
    r = daemon.cli("record", "start", "--take", "t3")
    assert r.returncode == 1 and "already recording" in r.stderr
    time.sleep(1.5)
    r = daemon.cli("record", "stop", "--json")
    assert r.returncode == 0, r.stderr
    counts = json.loads(r.stdout)["frames"]
    assert counts["cam0"] == counts["cam1"] > 30
    assert verify(_takes_dir(daemon) / "t2").ok
    kinds = [e["kind"] for e in _events(daemon)]
    assert kinds.count("record_started") == 2 and kinds.count("record_stopped") == 2


def test_camera_that_drops_out_mid_take(daemon: DaemonProc) -> None:
    _start_streaming(daemon)
    assert daemon.cli("record", "start", "--take", "cable").returncode == 0
    time.sleep(1.0)
    with daemon.client() as c:
        r = c.post("/api/cameras/cam0/fault", json={"kind": "disconnect", "duration_s": 1.0})
        assert r.status_code == 200, r.text
    wait_for(lambda: any(e["kind"] == "camera_reconnected" for e in _events(daemon)), timeout=30)
    time.sleep(1.0)
    r = daemon.cli("record", "stop", "--json")
    assert r.returncode == 0, r.stderr
    take = Take.open(_takes_dir(daemon) / "cable")
    m = take.manifest
    gaps = [g for g in m.drops.gaps if g.camera_id == "cam0"]
    assert len(gaps) == 1 and "disconnected" in gaps[0].reason
    assert 20 <= gaps[0].count <= 60  # a 1 s disconnect plus the simulated reboot
    # the other camera is complete: one frame per trigger, no holes; cam0 = cam1 minus the gap
    cam1 = _trigger_runs(take, "cam1")
    assert cam1 == list(range(cam1[0], cam1[0] + len(cam1)))  # type: ignore[operator]
    assert not [g for g in m.drops.gaps if g.camera_id == "cam1"]
    assert m.frame_counts["cam0"] + gaps[0].count == m.frame_counts["cam1"]
    sessions = {f.session for f in take.frames("cam0", decode=False)}
    assert len(sessions) == 2
    assert verify(take.path).ok


def test_worker_killed_mid_take_records_on_after_its_restart(daemon: DaemonProc) -> None:
    _start_streaming(daemon)
    assert daemon.cli("record", "start", "--take", "crash").returncode == 0
    time.sleep(1.5)
    with daemon.client() as c:
        assert c.post("/api/cameras/cam1/fault", json={"kind": "kill"}).status_code == 200
    wait_for(lambda: any(e["kind"] == "record_resumed" for e in _events(daemon)), timeout=60)
    time.sleep(1.5)
    take_dir = _takes_dir(daemon) / "crash"
    assert (take_dir / "cam1.part1.mcap").exists()  # the restarted worker writes a continuation part
    r = daemon.cli("record", "stop", "--json")
    assert r.returncode == 0, r.stderr
    assert not list(take_dir.glob("cam1.part*"))  # merged into cam1.mcap at commit
    assert not (take_dir / "originals").exists()  # only unfinished (no damage): its clean copy replaces it
    take = Take.open(take_dir)
    m = take.manifest
    assert m.status == "complete"
    lost = [g for g in m.drops.gaps if g.camera_id == "cam1"]
    assert len(lost) == 1 and "worker restarted" in lost[0].reason
    assert not [g for g in m.drops.gaps if g.camera_id == "cam0"]
    # cam1 = everything before the kill (less at most ~0.5 s unflushed) + everything after its restart
    assert m.frame_counts["cam1"] + lost[0].count == pytest.approx(m.frame_counts["cam0"], abs=2)
    before_kill = [f for f in take.frames("cam1", decode=False)]
    assert len({f.trigger_index for f in before_kill}) == len(before_kill)  # no duplicates after the merge
    assert verify(take.path).ok
    sets = list(take.sync_sets())
    assert sum(1 for s in sets if len(s) == 2) == m.frame_counts["cam1"]


def _written(d: DaemonProc) -> dict[str, int]:
    s = _status(d)
    return {cid: c["health"].get("recording", {}).get("written", 0) for cid, c in s["cameras"].items()}


def test_sigkill_everything_mid_take_then_recover(tmp_path: Path) -> None:
    """Power-cut semantics: the daemon and every worker die at once; recover loses at most ~0.5 s."""
    from tests.rig.daemon.conftest import RIG_BIN

    with own_daemon(tmp_path) as d:
        assert d.cli("record", "start", "--take", "cut").returncode == 0
        time.sleep(2.0)
        before = _written(d)
        tree = [d.proc.pid] + [c.pid for c in psutil.Process(d.proc.pid).children(recursive=True)]
        for pid in tree:
            os.kill(pid, signal.SIGKILL)
        d.proc.wait(10)
    state = d.state_dir
    take_dir = d.config.parent / "takes" / "cut"
    assert Take.open(take_dir).manifest.status == "recording"
    assert not verify(take_dir).ok
    env = {**os.environ, "RIG_STATE_DIR": str(state)}
    r = subprocess.run([RIG_BIN, "takes", "recover", str(take_dir), "--json"], capture_output=True, text=True,
                       timeout=120, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    take = Take.open(take_dir)
    assert take.manifest.status == "recovered"
    for cid in ("cam0", "cam1"):
        kept = take.manifest.frame_counts[cid]
        # at most 0.5 s unflushed (15 frames) plus the frames waiting for their trigger index
        assert kept >= before[cid] - 0.5 * FPS - 6, (cid, kept, before[cid])
    assert len(list(take.sync_sets())) >= min(take.manifest.frame_counts.values()) - 1
    report = verify(take_dir)
    assert report.ok, report.problems
    # every camera's loss (its unflushed tail, counted from its recorder's progress file; uneven end points) is a
    # gap of at most ~0.5 s, and what each camera had written before the kill is kept or in a gap
    triggers = sorted(take.index())
    accounted = {}
    for cid in ("cam0", "cam1"):
        gaps = [g for g in take.manifest.drops.gaps if g.camera_id == cid]
        accounted[cid] = take.manifest.frame_counts[cid] + sum(g.count for g in gaps)
        tail = sum(g.count for g in gaps if g.reason == REASON_TAIL)
        print(f"after SIGKILL of everything {cid}: written before the kill {before[cid]}, "
              f"{take.manifest.frame_counts[cid]} kept + {sum(g.count for g in gaps)} in gaps (tail {tail})")  # fmt: skip
        assert tail <= 0.5 * FPS + 6, (cid, tail)
        assert accounted[cid] >= before[cid], (cid, accounted[cid], before[cid], gaps)
    assert abs(accounted["cam0"] - accounted["cam1"]) <= 1, accounted  # both cameras recorded the whole take
    assert not list(take_dir.glob(".*.progress.json"))  # the recovered manifest counts every frame now
    assert take.manifest.sync_stats["sync_sets"] == len(triggers)
    assert take.manifest.sync_stats["complete_sets"] == report.complete_sync_sets


def test_free_space_guard_stops_the_take_cleanly(tmp_path: Path) -> None:
    free = shutil.disk_usage(tmp_path).free
    room = (
        200e6  # above the guard: the start needs 50 MB of it; the rest absorbs tests writing beside this one
    )

    def edit(data: dict[str, Any]) -> None:
        data["storage"] = {"takes_dir": "takes", "min_free_gb": (free - room) / 1e9}

    with own_daemon(tmp_path, edit) as d:
        assert d.cli("record", "start", "--take", "full").returncode == 0
        stopped = wait_for(
            lambda: [e for e in _events(d) if e["kind"] == "record_stopped"], timeout=120, every=0.5
        )
        assert stopped[0]["reason"] == "disk free-space guard"
        assert any(e["kind"] == "alarm" and e.get("alarm") == "disk_low" for e in _events(d))
        assert _status(d)["state"] == "streaming"  # the rig keeps streaming; only the take ended
    take_dir = d.config.parent / "takes" / "full"
    written = sum(p.stat().st_size for p in take_dir.rglob("*") if p.is_file())
    assert written < room + 40e6, (
        written
    )  # stopped at the guard (others' writes can only make it stop sooner)
    report = verify(take_dir)
    assert report.ok, report.problems
    m = Take.open(take_dir).manifest
    assert m.status == "complete" and min(m.frame_counts.values()) > 10


def test_software_sync_take_without_a_trigger_box(tmp_path: Path) -> None:
    """No trigger box: cameras free-run, sync sets are matched by timestamp, and their keys index the take."""

    def edit(data: dict[str, Any]) -> None:
        data.pop("trigger_box", None)
        for cam in data["cameras"]:
            cam["sync_role"] = "off"

    with own_daemon(tmp_path, edit) as d:
        assert _status(d)["sync"]["mode"] == "software"
        r = d.cli("record", "start", "--take", "free", "--duration", "3", "--wait", "--json")
        assert r.returncode == 0, r.stderr
    take = Take.open(d.config.parent / "takes" / "free")
    sets = list(take.sync_sets())
    complete = [s for s in sets if set(s) == {"cam0", "cam1"}]
    counts = take.manifest.frame_counts
    # 3 s at 30 fps; a set at either edge may miss a camera
    assert len(complete) >= 85, (len(sets), len(complete), counts, take.manifest.drops)
    spreads = [abs(s["cam0"].rig_ts_s - s["cam1"].rig_ts_s) for s in complete]
    assert max(spreads) < 0.5 / FPS, sorted(spreads)[-5:]  # matched within half a frame
    assert take.manifest.sync_stats["stream"]["mode"] == "software"
    assert verify(take.path).ok
