"""The calibration endpoints of the daemon's API: wizard sessions, the rig's calibrations, checks.

``POST /api/calibration/session`` starts a session (``mode`` full | intrinsics | extrinsics | check), ``GET`` the
same path gives its live state (coverage, instructions, result), ``.../solve``, ``.../accept``, ``.../resume``,
``.../cancel`` drive it; ``.../preview/{camera}.jpg`` is the camera's last detection with its corners drawn.
``GET /api/calibration`` lists the rig's calibrations; ``POST /api/calibration/restore`` makes an earlier one
current; ``POST /api/calibration/install`` installs a calibration file solved elsewhere (its text: no client
path ever reaches the daemon's filesystem).
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import FastAPI
from fastapi.params import Depends
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from rig.daemon.core import Daemon


class SessionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: Literal["full", "intrinsics", "extrinsics", "check"] = Field(
        "full",
        description="full rig; one camera's intrinsics; extrinsics refresh; check the current calibration",
    )
    cameras: list[str] | None = Field(None, description="cameras to calibrate (default: all)")
    target: str | dict[str, Any] | None = Field(
        None,
        description="a target name from configs/targets/ (the daemon opens no other file a request names), or the "
        "target's definition itself (what a target YAML holds, as JSON); default: the rig's simulated board, "
        "else aprilgrid-6x6",
    )
    rate_hz: float = Field(3.0, gt=0, le=15, description="sync sets examined per second")


class RestoreRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(description="calibration id, e.g. cal-0002 (`rig calibrate list`)")


class InstallRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    yaml: str = Field(
        max_length=5_000_000, description="the calibration file's text (from `rig calibrate solve`)"
    )
    source: str = Field("upload", max_length=500, description="where it came from (recorded in the history)")


def add_calibration_routes(app: FastAPI, daemon: Daemon, guarded: list[Depends]) -> None:
    cal = daemon.calibration

    @app.post("/api/calibration/session", dependencies=guarded, summary="start a calibration session")
    def session_start(body: SessionRequest) -> dict[str, Any]:
        return cal.start(body.mode, body.cameras, body.target, body.rate_hz)

    @app.get("/api/calibration/session", dependencies=guarded, summary="the calibration session's live state")
    def session_get() -> dict[str, Any]:
        snap = cal.snapshot()
        if snap is None:
            raise KeyError("no calibration session: POST /api/calibration/session starts one")
        return snap

    @app.post(
        "/api/calibration/session/solve", dependencies=guarded, summary="solve with the views collected"
    )
    def session_solve() -> dict[str, Any]:
        return cal.solve()

    @app.post(
        "/api/calibration/session/accept", dependencies=guarded, summary="install the solved calibration"
    )
    def session_accept() -> dict[str, Any]:
        return cal.accept()

    @app.post(
        "/api/calibration/session/resume", dependencies=guarded, summary="keep collecting after a solve"
    )
    def session_resume() -> dict[str, Any]:
        return cal.resume()

    @app.post(
        "/api/calibration/session/cancel", dependencies=guarded, summary="end the session, install nothing"
    )
    def session_cancel() -> dict[str, Any]:
        return cal.cancel()

    @app.get(
        "/api/calibration/session/preview/{camera_id}.jpg",
        dependencies=guarded,
        summary="the camera's last detection frame with its corners drawn",
        response_class=Response,
    )
    def session_preview(camera_id: str) -> Response:
        daemon.require_camera(camera_id)
        s = cal.require()
        jpeg = s.previews.get(camera_id)
        if jpeg is None:
            raise KeyError(f"no detection from {camera_id} yet")
        return Response(jpeg, media_type="image/jpeg")

    @app.get("/api/calibration", dependencies=guarded, summary="the rig's calibrations and the current one")
    def calibrations() -> dict[str, Any]:
        return {"current": cal.store.info(), "versions": cal.store.listing(), "history": cal.store.history()}

    @app.post("/api/calibration/restore", dependencies=guarded, summary="make an earlier calibration current")
    def restore(body: RestoreRequest) -> dict[str, Any]:
        return cal.restore(body.id)

    @app.post("/api/calibration/install", dependencies=guarded, summary="install a calibration file")
    def install(body: InstallRequest) -> dict[str, Any]:
        return cal.install_text(body.yaml, body.source)
