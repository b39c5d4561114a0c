"""The daemon's HTTP/JSON API (FastAPI). Every endpoint needs the bearer token (or the web page's session
cookie, see rig/web/auth.py) except ``GET /healthz`` and the web page's static files.

Errors are JSON ``{"error": "...what is wrong and what to do"}`` with a 4xx status; nothing a client sends can
crash the daemon or read files outside its folders (there are no path parameters that reach the filesystem).
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import AsyncIterator
from typing import Any, Literal

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from rig import __version__
from rig.daemon.api_calibration import add_calibration_routes
from rig.daemon.core import Daemon
from rig.daemon.state import TransitionError
from rig.errors import DeviceError, RigError
from rig.web.auth import check_request
from rig.web.routes import add_web_routes

log = logging.getLogger(__name__)

PREVIEW_MIN_INTERVAL_S = 0.2  # at most 5 previews per second per camera, whatever clients ask


class FaultRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["disconnect", "stall", "crash", "hang", "block", "kill", "disk_full", "io_error"] = Field(
        description="fault to inject (hang: the worker process freezes; block: its main loop is stuck in a call "
        "for duration_s while the process lives; disk_full / io_error: the camera's next write of the take being "
        "recorded fails with ENOSPC / EIO)"
    )
    duration_s: float = Field(1.0, gt=0, le=600, description="how long a disconnect, stall or block lasts")


class RecordRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    take: str = Field(description="take id: the folder name under the takes dir (letters, digits, . _ -)")
    duration_s: float | None = Field(None, gt=0, le=24 * 3600, description="stop by itself after this long")
    notes: str = Field("", max_length=10_000, description="free-form notes stored in the manifest")


class BoxFaultRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["unplug", "replug"] = Field(description="unplug the built-in trigger box, or plug it back")


def create_app(daemon: Daemon, token: str) -> FastAPI:
    app = FastAPI(
        title="rigcap daemon",
        version=__version__,
        description="Controls a multi-camera RGB-D capture rig. Authenticate with `Authorization: Bearer <token>` "
        "(the token is in the daemon's state directory, file `token`).",
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    previews: dict[str, tuple[float, bytes]] = {}
    preview_lock = threading.Lock()

    def auth(request: Request) -> None:
        # the bearer header (CLI) or the web page's session cookie with its CSRF rules: rig/web/auth.py
        check_request(request, token)

    guarded = [Depends(auth)]

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse({"error": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = []
        for e in exc.errors():
            where = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
            problems.append(f"{where}: {e.get('msg')}")
        return JSONResponse({"error": "bad request: " + "; ".join(problems)}, status_code=422)

    @app.exception_handler(TransitionError)
    async def conflict(request: Request, exc: TransitionError) -> JSONResponse:
        return JSONResponse({"error": str(exc), "state": exc.current.value}, status_code=409)

    @app.exception_handler(KeyError)
    async def not_found(request: Request, exc: KeyError) -> JSONResponse:
        return JSONResponse({"error": str(exc.args[0]) if exc.args else "not found"}, status_code=404)

    @app.exception_handler(DeviceError)
    async def device_error(request: Request, exc: DeviceError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=503)

    @app.exception_handler(RigError)
    async def rig_error(request: Request, exc: RigError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=409)

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error serving %s %s", request.method, request.url.path)
        return JSONResponse(
            {
                "error": f"internal error (a bug): {type(exc).__name__}; details in {daemon.state_dir}/logs/daemon.log"
            },
            status_code=500,
        )

    @app.get("/healthz", summary="liveness probe (no token needed)")
    def healthz() -> dict[str, Any]:
        return {"ok": True}

    @app.get("/api/openapi.json", dependencies=guarded, summary="this API's OpenAPI description")
    def openapi() -> dict[str, Any]:
        return app.openapi()

    @app.get("/api/status", dependencies=guarded, summary="rig state, cameras, sync")
    def status() -> dict[str, Any]:
        return daemon.status()

    @app.get("/api/devices", dependencies=guarded, summary="devices every backend can see")
    def devices() -> dict[str, Any]:
        from rig.daemon.discovery import discover_all

        return discover_all(daemon.rig)

    @app.post("/api/stream/start", dependencies=guarded, summary="start streaming every camera")
    def stream_start() -> dict[str, Any]:
        return daemon.start_stream()

    @app.post("/api/stream/stop", dependencies=guarded, summary="stop streaming")
    def stream_stop() -> dict[str, Any]:
        return daemon.stop_stream()

    @app.post("/api/record/start", dependencies=guarded, summary="start recording a take (rig streaming)")
    def record_start(body: RecordRequest) -> dict[str, Any]:
        return daemon.start_record(body.take, body.duration_s, body.notes)

    @app.post("/api/record/stop", dependencies=guarded, summary="stop the take and commit it")
    def record_stop() -> dict[str, Any]:
        return daemon.stop_record()

    @app.get(
        "/api/cameras/{camera_id}/preview.jpg",
        dependencies=guarded,
        summary="latest colour frame as JPEG (rate-limited)",
        response_class=Response,
    )
    def preview(camera_id: str) -> Response:
        daemon.require_camera(camera_id)
        now = time.monotonic()
        with preview_lock:
            cached = previews.get(camera_id)
        if cached is not None and now - cached[0] < PREVIEW_MIN_INTERVAL_S:
            return Response(cached[1], media_type="image/jpeg", headers={"X-Preview-Cached": "1"})
        jpeg = daemon.preview(camera_id)
        with preview_lock:
            previews[camera_id] = (now, jpeg)
        return Response(jpeg, media_type="image/jpeg")

    @app.post(
        "/api/cameras/{camera_id}/fault", dependencies=guarded, summary="inject a fault (simulated cameras)"
    )
    def fault(camera_id: str, body: FaultRequest) -> dict[str, Any]:
        return daemon.inject_fault(camera_id, body.kind, body.duration_s)

    @app.post(
        "/api/trigger-box/fault", dependencies=guarded, summary="unplug the built-in trigger box emulator"
    )
    def trigger_box_fault(body: BoxFaultRequest) -> dict[str, Any]:
        return daemon.trigger_box_fault(body.kind)

    @app.get("/api/events/history", dependencies=guarded, summary="events the daemon remembers (no stats)")
    def event_history(since: int = 0) -> list[dict[str, Any]]:
        return daemon.events.history(since)

    @app.get("/api/events", dependencies=guarded, summary="server-sent events: state, alarms, camera stats")
    async def events(request: Request, since: int | None = None) -> StreamingResponse:
        async def stream() -> AsyncIterator[bytes]:
            yield b": rigcap event stream\n\n"
            agen = daemon.events.subscribe(since)
            try:
                while True:
                    try:
                        event = await asyncio.wait_for(agen.__anext__(), timeout=15.0)
                    except TimeoutError:
                        if await request.is_disconnected():
                            return
                        yield b": keep-alive\n\n"
                        continue
                    yield f"id: {event['seq']}\nevent: {event['kind']}\ndata: {json.dumps(event)}\n\n".encode()
            finally:
                await agen.aclose()

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
        )

    add_calibration_routes(app, daemon, guarded)
    add_web_routes(app, token)  # the operator's page at / (docs/web.md)
    return app
