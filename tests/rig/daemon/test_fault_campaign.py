"""The fault campaign inside one take (issue 19's goal): a disconnect, a stall, a crash, a hang and a kill of the
cameras, the trigger box unplugged and plugged back, then a full disk, all in one take of a real daemon. Every
camera records to the end of the take except for its own faults' spans, and for every camera the frames recorded
plus the frames in its gaps are the frames the take's window expects."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from capture.reader import Take
from capture.verify import verify
from tests.rig.daemon.test_take_faults import FPS, _committed, _daemon, _events, _window_frames

#: (seconds into the take, what, camera or None for the trigger box, duration_s)
CAMPAIGN: list[tuple[float, str, str | None, float]] = [
    (1.0, "disconnect", "cam0", 1.0),
    (3.5, "stall", "cam1", 1.0),
    (6.0, "crash", "cam0", 0.0),
    (9.0, "hang", "cam1", 0.0),
    (13.0, "kill", "cam0", 0.0),
    (17.0, "unplug", None, 0.0),
    (19.0, "replug", None, 0.0),
    (22.0, "disk_full", "cam1", 0.0),
]


def test_every_fault_in_one_take_is_a_gap_and_nothing_else_is_lost(tmp_path: Path) -> None:
    with _daemon(tmp_path) as d:
        with d.client() as c:
            c.post("/api/record/start", json={"take": "campaign", "duration_s": 40.0}).raise_for_status()
            t0 = time.monotonic()
            restarts: dict[str, int] = {}  # per camera, the faults posted so far that restart its worker
            for at, kind, cam, duration in CAMPAIGN:
                time.sleep(max(0.0, t0 + at - time.monotonic()))
                if cam is not None and restarts.get(cam):
                    # the faults are one after another: a camera whose worker restarts from an earlier fault
                    # takes the next one after it rejoined the take and recorded in its new part (a loaded
                    # machine may take seconds to restart it; a fault before it recorded again would make one
                    # gap of both)
                    _wait_resumed(d, cam, restarts[cam])
                if kind in ("crash", "hang", "kill") and cam is not None:
                    restarts[cam] = restarts.get(cam, 0) + 1
                if cam is None:
                    r = c.post("/api/trigger-box/fault", json={"kind": kind})
                else:
                    # a camera restarting from an earlier fault takes the next one when it streams again
                    deadline = time.monotonic() + 30.0
                    while True:
                        body: dict[str, Any] = {"kind": kind}
                        if duration:
                            body["duration_s"] = duration
                        r = c.post(f"/api/cameras/{cam}/fault", json=body)
                        if r.status_code == 200 or time.monotonic() > deadline:
                            break
                        time.sleep(0.25)
                assert r.status_code == 200, (kind, cam, r.text)
        last = _wait_committed(d)
    assert last["status"] == "complete", last
    assert "write error on cam1" in last["reason"], last  # the full disk ended the take at once
    take = Take.open(tmp_path / "takes" / "campaign")
    m = take.manifest
    window = _window_frames(take)
    assert window >= 21 * FPS  # the take ran past every fault but the last
    gaps = {c: [g for g in m.drops.gaps if g.camera_id == c] for c in ("cam0", "cam1")}
    reasons = {c: " | ".join(g.reason for g in gs) for c, gs in gaps.items()}
    # each camera's own faults are its gaps, with their reasons
    assert "disconnected" in reasons["cam0"] and reasons["cam0"].count("worker restarted") >= 2, reasons
    assert "worker restarted" in reasons["cam1"] and "write error" in reasons["cam1"], reasons
    assert "sequence gap" in reasons["cam1"], reasons  # the stall: the device dropped frames meanwhile
    for cid, gs in gaps.items():
        lost = sum(g.count for g in gs)
        print(f"fault campaign {cid}: {m.frame_counts[cid]} recorded + {lost} in {len(gs)} gaps = "
              f"{m.frame_counts[cid] + lost} of {window} expected")  # fmt: skip
        # frames recorded + frames in gaps = the window's frames (each gap's count is a time span in frames: at
        # most one frame of rounding per gap)
        assert abs(m.frame_counts[cid] + lost - window) <= len(gs), (
            cid,
            m.frame_counts[cid],
            lost,
            window,
            gs,
        )
    # cam0, whose faults all lay before the end, records to the end of the take, through the sync-mode change
    frames0 = list(take.frames("cam0", decode=False))
    stop = float(m.sync_stats["window_rig_s"][1])
    assert frames0[-1].rig_ts_s > stop - 0.2
    epochs = m.sync_stats["epochs"]
    assert [e["mode"] for e in epochs] == ["hardware", "software"], epochs
    switch = float(epochs[1]["from_rig_s"])
    # after the switch cam0 records on: its frames there, plus the part of its gaps that lies after the switch (a
    # restart from an earlier fault still running, the pipeline's reopen: however long a loaded machine takes),
    # cover the rest of the take. A gap spans the frame periods after its last recorded frame
    after = sum(1 for f in frames0 if f.rig_ts_s > switch)
    spans = [(g.rig_ts_s, g.rig_ts_s + g.count / FPS) for g in gaps["cam0"] if g.rig_ts_s is not None]
    overlapping = [(a, b) for a, b in spans if b > switch and a < stop]
    in_gaps = sum((min(b, stop) - max(a, switch)) * FPS for a, b in overlapping)
    expected = (stop - switch) * FPS
    assert after >= FPS and abs(after + in_gaps - expected) <= 2 + len(overlapping), (
        after,
        in_gaps,
        expected,
        gaps["cam0"],
    )
    assert (
        len({f.session for f in frames0}) >= 2
    )  # the reconnect's and the reopen's sessions (restarts: parts)
    report = verify(take.path)
    assert report.ok, report.problems


def _wait_resumed(d: Any, cam: str, count: int) -> None:
    """Until ``cam`` has resumed recording ``count`` times in this take, then one second more if it just did."""
    deadline = time.monotonic() + 60.0
    waited = False
    while sum(1 for e in _events(d) if e["kind"] == "record_resumed" and e.get("camera") == cam) < count:
        if time.monotonic() > deadline:
            raise AssertionError(f"{cam} did not resume recording: {[e['kind'] for e in _events(d)][-30:]}")
        waited = True
        time.sleep(0.25)
    if waited:
        time.sleep(1.0)


def _wait_committed(d: Any) -> dict[str, Any]:
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        last = _committed(d, "campaign")
        if last is not None:
            return last
        time.sleep(0.5)
    raise AssertionError(f"the take was not committed: {[e['kind'] for e in _events(d)][-30:]}")
