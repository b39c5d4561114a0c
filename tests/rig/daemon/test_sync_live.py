"""Live hardware sync through the daemon: the built-in trigger box on a real pty drives the simulated cameras."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.rig.daemon.conftest import (
    DaemonProc,
    start_daemon,
    stop_daemon,
    two_camera_config,
    wait_for,
    wait_ready,
)


def _daemon(tmp_path: Path, on_loss: str) -> Iterator[DaemonProc]:
    config = two_camera_config(tmp_path)
    data = yaml.safe_load(config.read_text())
    data["trigger_box"]["on_loss"] = on_loss
    config.write_text(yaml.safe_dump(data))
    state = tmp_path / "state"
    proc = start_daemon(config, state, tmp_path / "daemon.out")
    try:
        url = wait_ready(proc, state)
        yield DaemonProc(proc, state, url, (state / "token").read_text().strip(), config)
    finally:
        stop_daemon(proc)


@pytest.fixture
def fallback_daemon(tmp_path: Path) -> Iterator[DaemonProc]:
    yield from _daemon(tmp_path, "fallback_software")


@pytest.fixture
def stopping_daemon(tmp_path: Path) -> Iterator[DaemonProc]:
    yield from _daemon(tmp_path, "stop")


def _status(d: DaemonProc) -> dict[str, Any]:
    with d.client() as c:
        return dict(c.get("/api/status").json())


def _kinds(d: DaemonProc) -> list[str]:
    with d.client() as c:
        return [e.get("alarm", e["kind"]) for e in c.get("/api/events/history").json()]


def _synced(d: DaemonProc, sets: int) -> dict[str, Any] | None:
    s = _status(d)
    sync = s.get("sync") or {}
    if sync.get("complete_sets", 0) >= sets and all(
        c["status"] == "streaming" for c in s["cameras"].values()
    ):
        return s
    return None


def test_hardware_sync_sets_are_exact_and_tight(fallback_daemon: DaemonProc) -> None:
    d = fallback_daemon
    assert d.cli("stream", "start").returncode == 0
    status = wait_for(lambda: _synced(d, 90), timeout=90)
    sync, box = status["sync"], status["trigger_box"]
    assert box["connected"] and box["running"] and box["pulses"] > 90
    assert box["clock_residual_us"] < 200
    assert sync["mode"] == "hardware"
    # FSYNC'd sensors expose within ~10 us; the clock model maps their timestamps to the rig clock
    assert sync["spread_us_p95"] < 1000
    for cam, fit in sync["clock_fits"].items():
        assert fit["unmatched"] == 0, cam
        # every one of the >= 90 complete sets holds a matched frame of each camera
        assert fit["matched"] >= 90, cam
        assert fit["pinned_by"] == "references", cam


def test_trigger_box_lost_falls_back_to_software_sync_and_says_so(fallback_daemon: DaemonProc) -> None:
    d = fallback_daemon
    d.cli("stream", "start")
    wait_for(lambda: _synced(d, 30), timeout=90)
    with d.client() as c:
        assert c.post("/api/trigger-box/fault", json={"kind": "unplug"}).status_code == 200
    wait_for(lambda: "fallback_software" in _kinds(d), timeout=20)
    kinds = _kinds(d)
    assert "trigger_box_lost" in kinds
    status = _status(d)
    assert status["state"] == "streaming" and status["sync"]["mode"] == "software"
    assert not status["trigger_box"]["connected"]
    before = {k: v["frames"] for k, v in status["cameras"].items()}
    wait_for(lambda: all(_status(d)["cameras"][k]["frames"] > n + 30 for k, n in before.items()), timeout=30)
    with d.client() as c:
        c.post("/api/trigger-box/fault", json={"kind": "replug"})
    wait_for(lambda: "trigger_box_reconnected" in _kinds(d), timeout=30)


def test_trigger_box_lost_with_stop_policy_stops_the_rig(stopping_daemon: DaemonProc) -> None:
    d = stopping_daemon
    d.cli("stream", "start")
    wait_for(lambda: _synced(d, 30), timeout=90)
    with d.client() as c:
        c.post("/api/trigger-box/fault", json={"kind": "unplug"})
    wait_for(lambda: _status(d)["state"] == "idle", timeout=30)
    assert "stop_requested" in _kinds(d)
