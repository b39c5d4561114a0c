"""Takes through faults (issue 19, "nothing lost"): the trigger box lost mid-take, a write error, a commit that
fails, a stop inside the start delay, an overloaded rig. Real daemon processes and camera workers; every check is
on frames, gaps and states: what a take holds, plus what its gaps say it lost, is its window's frames."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

from capture.reader import Take
from capture.verify import verify
from rig.daemon.events import EventBus
from rig.daemon.supervisor import RECORDING_HANG_TIMEOUT_S
from rig.daemon.takes import MAX_REJOINS, TakeSession, continue_take
from tests.conftest import two_camera_config
from tests.rig.daemon.conftest import (
    CLIP_FRAMES,
    RIG_BIN,
    DaemonProc,
    start_daemon,
    stop_daemon,
    wait_for,
    wait_ready,
    warm_clips,
)

FPS = 30.0
OVERLOAD_NICE = 10  # the rig's priority beside a busy process on its core: it gets a small share of that core


def _status(d: DaemonProc) -> dict[str, Any]:
    with d.client() as c:
        return dict(c.get("/api/status").json())


def _events(d: DaemonProc) -> list[dict[str, Any]]:
    with d.client() as c:
        return list(c.get("/api/events/history").json())


def _alarms(d: DaemonProc, alarm: str) -> list[dict[str, Any]]:
    return [e for e in _events(d) if e["kind"] == "alarm" and e.get("alarm") == alarm]


def _all_streaming(d: DaemonProc, min_fps: float = 20.0) -> bool:
    cams = _status(d)["cameras"].values()
    return all(c["status"] == "streaming" and c["fps"] > min_fps for c in cams)


def _written(d: DaemonProc) -> dict[str, int]:
    s = _status(d)
    return {cid: c["health"].get("recording", {}).get("written", 0) for cid, c in s["cameras"].items()}


def _committed(d: DaemonProc, take: str) -> dict[str, Any] | None:
    s = _status(d)
    last = s.get("last_take") or {}
    return last if s["state"] == "streaming" and last.get("take") == take else None


def _window_frames(take: Take) -> int:
    start, stop = take.manifest.sync_stats["window_rig_s"]
    return round((float(stop) - float(start)) * FPS)


def _lost(take: Take, cid: str, contains: str = "") -> int:
    return sum(g.count for g in take.manifest.drops.gaps if g.camera_id == cid and contains in g.reason)


@contextlib.contextmanager
def _daemon(
    tmp_path: Path,
    edit: Callable[[dict[str, Any]], None] | None = None,
    *,
    config: Path | None = None,
    cpus: set[int] | None = None,
    nice: int = 0,
) -> Iterator[DaemonProc]:
    """A daemon of its own (the two-camera rig unless ``config``), streaming when yielded; ``cpus`` pins it and
    every worker it spawns to those cores, at priority ``nice``."""
    config = config or two_camera_config(tmp_path)
    if edit is not None:
        data = yaml.safe_load(config.read_text())
        edit(data)
        config.write_text(yaml.safe_dump(data))
    state = tmp_path / "state"
    pin: Callable[[], None] | None = None
    if cpus is not None:  # the daemon and every worker it spawns share those cores, at a low priority

        def pin() -> None:
            os.sched_setaffinity(0, cpus)
            os.nice(nice)

    proc = start_daemon(config, state, tmp_path / "daemon.out", preexec_fn=pin)
    try:
        d = DaemonProc(proc, state, wait_ready(proc, state), (state / "token").read_text().strip(), config)
        r = d.cli("stream", "start")
        assert r.returncode == 0, r.stderr
        wait_for(lambda: _all_streaming(d, 20.0 if cpus is None else 0.0))
        yield d
    finally:
        stop_daemon(proc)


def test_trigger_box_lost_and_regained_mid_take_every_camera_records_on(tmp_path: Path) -> None:
    """Unplugging the trigger box mid-take is a new epoch (software sync), not frames out of order: every camera
    records to the end; frames + frames in gaps = the window's frames; replugging changes nothing mid-take."""
    with _daemon(tmp_path) as d:
        wait_for(lambda: (_status(d)["sync"] or {}).get("complete_sets", 0) >= 30, timeout=60)
        with d.client() as c:
            c.post("/api/record/start", json={"take": "unplug", "duration_s": 5.0}).raise_for_status()
            wait_for(lambda: min(_written(d).values()) >= 40, timeout=30)
            assert c.post("/api/trigger-box/fault", json={"kind": "unplug"}).status_code == 200
            wait_for(lambda: any(e["kind"] == "record_epoch" for e in _events(d)), timeout=20)
            wait_for(lambda: min(_written(d).values()) >= 100, timeout=30)
            assert c.post("/api/trigger-box/fault", json={"kind": "replug"}).status_code == 200
        last = wait_for(lambda: _committed(d, "unplug"), timeout=60)
        assert not _alarms(d, "record_error"), _alarms(d, "record_error")  # no writer refused a frame
    assert last["status"] == "complete" and last["reason"] == "duration reached"
    take = Take.open(d.config.parent / "takes" / "unplug")
    m = take.manifest
    assert [e["mode"] for e in m.sync_stats["epochs"]] == ["hardware", "software"]
    switch = m.sync_stats["epochs"][1]["from_rig_s"]
    window = _window_frames(take)
    stop = m.sync_stats["window_rig_s"][1]
    for cid in take.camera_ids:
        frames = list(take.frames(cid, decode=False))
        # recorded to the end, through the reopening of its pipeline: two sessions, in order
        assert frames[-1].rig_ts_s > stop - 0.25, (cid, frames[-1].rig_ts_s, stop)
        assert len({f.session for f in frames}) == 2
        keys = [(f.session, f.sequence) for f in frames]
        assert keys == sorted(keys)
        # the frames lost while the pipeline reopened (none when it was quick) are the epoch's, not a reconnect
        assert _lost(take, cid) == _lost(take, cid, "sync mode changed"), m.drops.gaps
        assert abs(m.frame_counts[cid] + _lost(take, cid) - window) <= 2, (cid, m.frame_counts, m.drops.gaps)
    # the software epoch's frames are keyed by their sync sets: the take's sets go on after the switch
    sets_after = [s for s in take.sync_sets() if len(s) == 2 and min(f.rig_ts_s for f in s.values()) > switch]
    assert len(sets_after) >= 30, len(sets_after)
    assert m.sync_stats["complete_sets"] + m.sync_stats["incomplete_sets"] == m.sync_stats["sync_sets"]
    report = verify(take.path)
    assert report.ok, report.problems


def test_write_error_failed_commit_early_stop_frozen_closer_and_sigterm_mid_take(tmp_path: Path) -> None:
    """On one daemon, take after take: a write error (ENOSPC injected at the camera's MCAP file: the write lands
    half its bytes, then fails, as a filling disk does) ends the take at once, keeps what was written where it
    is, and the lost time is a gap. A commit that fails (a real OSError: index.json cannot be replaced) is an
    alarm saying what to do, and the take is recoverable. A stop inside the start delay waits for the start. A
    worker frozen while it closes its take is waited for, not killed. SIGTERM mid-take commits the take."""
    with _daemon(tmp_path) as d:
        takes = d.config.parent / "takes"
        # -- ENOSPC on cam0 mid-take
        with d.client() as c:
            c.post("/api/record/start", json={"take": "full"}).raise_for_status()
            wait_for(lambda: min(_written(d).values()) >= 45, timeout=30)
            r = c.post("/api/cameras/cam0/fault", json={"kind": "disk_full"})
            assert r.status_code == 200, r.text
        last = wait_for(lambda: _committed(d, "full"), timeout=60)  # nobody stops it: the error does
        assert last["status"] == "complete", last
        assert last["reason"].startswith("write error on cam0") and "No space left" in last["reason"], last
        assert "cam0" in last["errors"] and _alarms(d, "record_error")
        # where it was written: cam0.mcap (the commit finished it; recover keeps the unfinished one aside)
        names = sorted(p.name for p in (takes / "full").iterdir() if p.suffix != ".json")
        assert names in (["cam0.mcap", "cam1.mcap"], ["cam0.mcap", "cam1.mcap", "originals"]), names
        take = Take.open(takes / "full")
        m = take.manifest
        window = _window_frames(take)
        assert m.status == "complete"
        assert _lost(take, "cam0", "write error") > 0 and not _lost(take, "cam1")
        assert m.frame_counts["cam1"] == window
        # what cam0 wrote before the error is kept (all but its unflushed last ~0.5 s), the rest is a gap
        assert m.frame_counts["cam0"] >= 45 - 0.5 * FPS - 6
        assert abs(m.frame_counts["cam0"] + _lost(take, "cam0") - window) <= 1, (m.frame_counts, m.drops.gaps)
        report = verify(take.path)
        assert report.ok, report.problems

        # -- the commit fails (index.json cannot be written): an alarm with what to do, the rig streams on
        with d.client() as c:
            c.post("/api/record/start", json={"take": "nocommit"}).raise_for_status()
            wait_for(lambda: min(_written(d).values()) >= 20, timeout=30)
            (takes / "nocommit" / "index.json").mkdir()
        stop = d.cli("record", "stop")  # the operator's command says so, and fails
        assert stop.returncode == 1 and "was NOT committed" in stop.stderr, (stop.stdout, stop.stderr)
        assert "rig takes recover" in stop.stderr
        last = _status(d)["last_take"]
        assert last["status"] == "commit_failed" and "rig takes recover" in last["error"], last
        alarm = _alarms(d, "record_commit_failed")
        assert alarm and "rig takes recover" in alarm[0]["message"], alarm
        assert _status(d)["state"] == "streaming"
        assert Take.open(takes / "nocommit").manifest.status == "recording"
        (takes / "nocommit" / "index.json").rmdir()
        env = {**os.environ, "RIG_STATE_DIR": str(d.state_dir)}
        r2 = subprocess.run([RIG_BIN, "takes", "recover", str(takes / "nocommit")], capture_output=True,
                            text=True, timeout=120, env=env)  # fmt: skip
        assert r2.returncode == 0, r2.stderr
        assert Take.open(takes / "nocommit").manifest.status == "recovered"
        assert verify(takes / "nocommit").ok

        # -- a stop right after the start (inside its 0.2 s delay) waits for the start: one frame at least
        with d.client() as c:
            started = c.post("/api/record/start", json={"take": "quick"}).json()
            last = c.post("/api/record/stop").json()["last_take"]
        inside = started["recording"]["elapsed_s"] < 0  # the start had not come when the stop was asked
        assert last["take"] == "quick" and last["status"] == "complete", last
        assert last["duration_s"] > 0 and min(last["frames"].values()) >= 1, (inside, last)
        assert last["frames"]["cam0"] == last["frames"]["cam1"], last
        m = Take.open(takes / "quick").manifest
        assert m.start_rig_ts_s is not None and m.stop_rig_ts_s is not None
        assert m.start_rig_ts_s <= m.stop_rig_ts_s
        assert verify(takes / "quick").ok

        # -- a worker frozen while it closes its take (silent for longer than any hang limit but the closing
        # one) is not killed: it closes its file once it runs again, and the status says what finishing waits for
        with d.client() as c:
            c.post("/api/record/start", json={"take": "frozen"}).raise_for_status()
        wait_for(lambda: min(_written(d).values()) >= 30, timeout=30)
        pid = _status(d)["cameras"]["cam1"]["pid"]
        stopped: list[Any] = []

        def stop_take() -> None:
            with d.client() as c2:
                stopped.append(c2.post("/api/record/stop"))

        os.kill(pid, signal.SIGSTOP)
        try:
            stopper = threading.Thread(target=stop_take)
            stopper.start()
            finishing = wait_for(lambda: (_status(d)["recording"] or {}).get("finishing"), timeout=10)
            assert finishing["stage"] == "closing files", finishing
            wait_for(lambda: _status(d)["recording"]["finishing"]["waiting_for"] == ["cam1"], timeout=10)
            time.sleep(RECORDING_HANG_TIMEOUT_S + 1.0)
        finally:
            os.kill(pid, signal.SIGCONT)
        stopper.join(60)
        assert stopped and stopped[0].status_code == 200, stopped
        assert stopped[0].json()["last_take"]["status"] == "complete"
        s = _status(d)
        assert s["cameras"]["cam1"]["pid"] == pid and s["cameras"]["cam1"]["restarts"] == 0
        assert not [e for e in _events(d) if e["kind"] == "camera_hung"]
        take = Take.open(takes / "frozen")
        for cid in take.camera_ids:
            assert abs(take.manifest.frame_counts[cid] + _lost(take, cid) - _window_frames(take)) <= 1
        assert verify(take.path).ok

        # -- SIGTERM of the daemon while a take records commits it
        with d.client() as c:
            c.post("/api/record/start", json={"take": "sigterm"}).raise_for_status()
        wait_for(lambda: min(_written(d).values()) >= 20, timeout=30)
    assert d.proc.returncode == 0  # the context's exit sent SIGTERM
    take = Take.open(takes / "sigterm")
    assert take.manifest.status == "complete" and min(take.manifest.frame_counts.values()) >= 20
    assert verify(take.path).ok


def test_an_overloaded_rig_degrades_and_its_take_ends_bounded(tmp_path: Path) -> None:
    """Four cameras and the daemon pinned to one core that a busy process shares (about 2x what fits): the take
    with a duration still ends and commits, no camera records past its end or more than its window's frames,
    restarted workers do not loop, and every frame lost is in a gap."""
    data = yaml.safe_load((Path(__file__).resolve().parents[3] / "configs/rigs/sim-4cam.yaml").read_text())
    data["name"] = "sim-4cam-overload"
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(data))
    warm_clips(config, CLIP_FRAMES)
    core = max(os.sched_getaffinity(0))
    with _daemon(tmp_path, config=config, cpus={core}, nice=OVERLOAD_NICE) as d:
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                preexec_fn=lambda: os.sched_setaffinity(0, {core}))  # fmt: skip
        try:
            with d.client() as c:
                c.post("/api/record/start", json={"take": "load", "duration_s": 4.0}).raise_for_status()
            last = wait_for(lambda: _committed(d, "load"), timeout=180, every=0.5)
            status = _status(d)
        finally:
            busy.send_signal(signal.SIGKILL)
            busy.wait(10)
    assert last["status"] == "complete" and last["reason"] == "duration reached", last
    take_dir = d.config.parent / "takes" / "load"
    assert not list(take_dir.glob("*.part*")) and not list(take_dir.glob("*.orig"))
    take = Take.open(take_dir)
    m = take.manifest
    window = _window_frames(take)
    assert window == round(4.0 * FPS)
    stop = m.sync_stats["window_rig_s"][1]
    for cid in take.camera_ids:
        frames = list(take.frames(cid, decode=False))
        assert len(frames) <= window, (cid, len(frames))  # bounded by duration x rate, whatever happened
        assert all(f.rig_ts_s <= stop for f in frames)  # nothing past the take's end
        assert abs(m.frame_counts[cid] + _lost(take, cid) - window) <= 2, (cid, m.frame_counts, m.drops.gaps)
    assert all(c["restarts"] <= MAX_REJOINS + 2 for c in status["cameras"].values()), status["cameras"]
    st = m.sync_stats
    assert st["expected_sets"] == window
    assert st["complete_sets"] + st["incomplete_sets"] == st["sync_sets"]
    assert set(st["frames_without_trigger_index"]) == set(take.camera_ids)
    report = verify(take_dir)
    assert report.ok, report.problems


class _Supervisor:
    """Stands in for the supervisor where only the take's policy is under test: what would be sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, tuple[Any, ...]]] = []

    def send(self, camera_id: str, msg: tuple[Any, ...]) -> bool:
        self.sent.append((camera_id, msg))
        return True


def test_restarted_workers_rejoin_with_the_takes_window_at_most_max_rejoins_and_never_while_finishing(
    tmp_path: Path,
) -> None:
    from capture.manifest import TakeManifest

    events = EventBus(tmp_path / "events.jsonl")
    manifest = TakeManifest.model_construct(
        take_id="t", created=datetime.now(UTC), status="recording", rig_config={}, cameras=[]
    )
    session = TakeSession("t", tmp_path, manifest, 10.0, 5.0, FPS, True, recording={"cam0", "cam1"})
    session.stop_rig_s = 15.0
    sup = _Supervisor()
    for _ in range(MAX_REJOINS + 2):
        continue_take(sup, events, session, "cam0")  # type: ignore[arg-type]
    # each rejoin gets the take's window (start and planned stop), into the next part; then the camera leaves
    assert [m[6] for _, m in sup.sent] == list(range(1, MAX_REJOINS + 1))
    assert all(m[4] == 10.0 and m[7] == 15.0 for _, m in sup.sent)
    assert "cam0" in session.left
    assert any(e.get("alarm") == "record_camera_lost" for e in events.history())
    session.finishing_since = 0.0
    continue_take(sup, events, session, "cam1")  # type: ignore[arg-type]
    assert not [c for c, _ in sup.sent if c == "cam1"]
    events.close()
