"""The daemon as operators and their tools meet it: a real process, real sockets, the real CLI."""

from __future__ import annotations

import json
import os
import signal
import stat
import threading
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from tests.rig.daemon.conftest import DaemonProc, start_daemon, stop_daemon, wait_for, wait_ready


def _status(d: DaemonProc) -> dict[str, Any]:
    with d.client() as c:
        return dict(c.get("/api/status").json())


def _streaming(d: DaemonProc, cams: tuple[str, ...] = ("cam0", "cam1")) -> bool:
    s = _status(d)
    return all(s["cameras"][c]["status"] == "streaming" and s["cameras"][c]["fps"] > 20 for c in cams)


def test_token_required_except_liveness(daemon: DaemonProc) -> None:
    assert httpx.get(f"{daemon.url}/healthz").json() == {"ok": True}
    for path in ("/api/status", "/api/devices", "/api/events", "/api/openapi.json"):
        r = httpx.get(f"{daemon.url}{path}")
        assert r.status_code == 401, path
        assert "bearer token" in r.json()["error"]
    with daemon.client(token="wrong") as c:
        assert c.get("/api/status").status_code == 401
        assert c.post("/api/stream/start").status_code == 401
    assert stat.S_IMODE((daemon.state_dir / "token").stat().st_mode) == 0o600
    with daemon.client() as c:
        spec = c.get("/api/openapi.json").json()
        assert "/api/stream/start" in spec["paths"]


def test_cli_streams_shows_status_and_previews(daemon: DaemonProc, tmp_path: Path) -> None:
    r = daemon.cli("stream", "start", "--json")
    assert r.returncode == 0, r.stderr
    wait_for(lambda: _streaming(daemon))
    r = daemon.cli("status", "--json")
    status = json.loads(r.stdout)
    assert status["state"] == "streaming"
    assert set(status["cameras"]) == {"cam0", "cam1"}
    out = tmp_path / "p.jpg"
    r = daemon.cli("preview", "cam1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    img = cv2.imdecode(np.frombuffer(out.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (800, 1280, 3)
    # a second start is refused clearly, and the state is unchanged
    r = daemon.cli("stream", "start")
    assert r.returncode == 1 and "already streaming" in r.stderr
    r = daemon.cli("events", "--history", "--count", "3", "--json")
    kinds = [json.loads(line)["kind"] for line in r.stdout.splitlines()]
    assert kinds[0] == "daemon_started"
    r = daemon.cli("stream", "stop")
    assert r.returncode == 0 and _status(daemon)["state"] == "idle"


def test_killed_worker_restarts_and_others_keep_streaming(daemon: DaemonProc) -> None:
    daemon.cli("stream", "start")
    wait_for(lambda: _streaming(daemon))
    before = _status(daemon)["cameras"]
    os.kill(before["cam1"]["pid"], signal.SIGKILL)
    after = wait_for(lambda: (s := _status(daemon)["cameras"])["cam1"]["restarts"] >= 1 and s)
    assert "exited" in (after["cam1"]["last_error"] or "")
    wait_for(lambda: _streaming(daemon))
    now = _status(daemon)["cameras"]
    assert now["cam1"]["pid"] != before["cam1"]["pid"]
    assert now["cam0"]["restarts"] == 0 and now["cam0"]["frames"] > before["cam0"]["frames"] + 30


def test_hung_worker_is_killed_and_restarted(daemon: DaemonProc) -> None:
    daemon.cli("stream", "start")
    wait_for(lambda: _streaming(daemon))
    with daemon.client() as c:
        assert c.post("/api/cameras/cam0/fault", json={"kind": "hang"}).status_code == 200
    wait_for(lambda: _status(daemon)["cameras"]["cam0"]["restarts"] >= 1, timeout=30)
    wait_for(lambda: _streaming(daemon))
    with daemon.client() as c:
        kinds = [e["kind"] for e in _history(c)]
    assert "camera_hung" in kinds


def _history(c: httpx.Client) -> list[dict[str, Any]]:
    return list(c.get("/api/events/history").json())


def test_simulated_disconnect_reconnects_without_stopping_others(daemon: DaemonProc) -> None:
    daemon.cli("stream", "start")
    wait_for(lambda: _streaming(daemon))
    frames0 = _status(daemon)["cameras"]["cam0"]["frames"]
    with daemon.client() as c:
        r = c.post("/api/cameras/cam1/fault", json={"kind": "disconnect", "duration_s": 1.0})
        assert r.status_code == 200, r.text
        events = wait_for(lambda: [e for e in _history(c) if e["kind"] == "camera_reconnected"], timeout=20)
    assert events[0]["camera"] == "cam1"
    wait_for(lambda: _streaming(daemon))
    assert _status(daemon)["cameras"]["cam0"]["frames"] > frames0 + 30


def test_bad_requests_get_clear_4xx(daemon: DaemonProc) -> None:
    with daemon.client() as c:
        r = c.post(
            "/api/cameras/cam0/fault", content=b"{not json", headers={"content-type": "application/json"}
        )
        assert r.status_code == 422 and "bad request" in r.json()["error"]
        r = c.post("/api/cameras/cam0/fault", json={"kind": "explode"})
        assert r.status_code == 422 and "kind" in r.json()["error"]
        r = c.post("/api/cameras/cam0/fault", json={"kind": "stall", "duration_s": -1})
        assert r.status_code == 422
        r = c.get("/api/cameras/nope/preview.jpg")
        assert r.status_code == 404 and "cam0" in r.json()["error"]
        r = c.get("/api/cameras/..%2F..%2Fetc%2Fpasswd/preview.jpg")
        assert r.status_code == 404
        r = c.post("/api/stream/stop")
        assert r.status_code == 409 and "not streaming" in r.json()["error"]
        r = c.get("/api/cameras/cam0/preview.jpg")
        assert r.status_code == 409 and "stream start" in r.json()["error"]
        assert c.get("/api/status").status_code == 200  # still alive


def test_conflicting_commands_leave_one_consistent_state(daemon: DaemonProc) -> None:
    codes: list[int] = []

    def start() -> None:
        with daemon.client() as c:
            codes.append(c.post("/api/stream/start").status_code)

    threads = [threading.Thread(target=start) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes) == [200, 409, 409, 409]
    assert _status(daemon)["state"] == "streaming"


def test_sigkill_then_restart_without_cleanup(daemon: DaemonProc, tmp_path: Path) -> None:
    daemon.cli("stream", "start")
    daemon.proc.kill()
    daemon.proc.wait(10)
    # the lock is free (flock dies with the process); the stale address file is replaced
    proc = start_daemon(daemon.config, daemon.state_dir, tmp_path / "again.out")
    try:
        url = wait_ready(proc, daemon.state_dir)
        token = (daemon.state_dir / "token").read_text().strip()
        assert token == daemon.token  # clients keep working with the same token
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}) as c:
            assert c.get("/api/status").json()["state"] == "idle"
    finally:
        assert stop_daemon(proc) == 0


def test_second_daemon_on_same_state_dir_is_refused(daemon: DaemonProc, tmp_path: Path) -> None:
    proc = start_daemon(daemon.config, daemon.state_dir, tmp_path / "second.out")
    assert proc.wait(60) == 2
    text = (tmp_path / "second.out").read_text()
    assert "another rig daemon is running" in text and "Traceback" not in text


def test_sigterm_stops_cleanly(daemon: DaemonProc) -> None:
    daemon.cli("stream", "start")
    wait_for(lambda: _streaming(daemon))
    pids = [c["pid"] for c in _status(daemon)["cameras"].values()]
    assert stop_daemon(daemon.proc) == 0
    assert not (daemon.state_dir / "daemon.json").exists()
    for pid in pids:
        assert (
            not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
        )
    log = (daemon.state_dir / "logs" / "events.jsonl").read_text().splitlines()
    assert json.loads(log[-1])["kind"] == "daemon_stopped"


def test_cli_without_daemon_says_what_to_do(tmp_path: Path) -> None:
    import subprocess

    from tests.rig.daemon.conftest import RIG_BIN

    env = {**os.environ, "RIG_STATE_DIR": str(tmp_path / "none")}
    r = subprocess.run([RIG_BIN, "status"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 3
    assert "rig daemon" in r.stderr and "Traceback" not in r.stderr


def test_doctor_reports_every_check(tmp_path: Path) -> None:
    import subprocess

    from tests.rig.daemon.conftest import RIG_BIN

    r = subprocess.run([RIG_BIN, "doctor", "--takes-dir", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    checks = {c["name"]: c for c in json.loads(r.stdout)}
    assert {"depthai", "libusb", "free disk", "disk write speed", "trigger box"} <= set(checks)
    assert checks["libusb"]["status"] == "ok"  # set-up installs libusb-1.0-0
    assert "MB/s" in checks["disk write speed"]["detail"]
    assert checks["trigger box"]["status"] == "ok" and "rigcap-trigger-box" in checks["trigger box"]["detail"]
    assert r.returncode == (1 if any(c["status"] == "fail" for c in checks.values()) else 0)
