"""The daemon's event bus: state changes, alarms, camera stats; kept in a ring, logged, fanned out to streams."""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from collections.abc import AsyncGenerator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class EventBus:
    """Thread-safe publish; asyncio subscribers (the SSE endpoint) get every event after they subscribe."""

    def __init__(self, log_path: Path | None = None, history: int = 1000) -> None:
        self._lock = threading.Lock()
        self._history: collections.deque[dict[str, Any]] = collections.deque(maxlen=history)
        self._seq = 0
        self._subscribers: set[tuple[asyncio.AbstractEventLoop, asyncio.Queue[dict[str, Any]]]] = set()
        self._log_path = log_path
        self._log_file = log_path.open("a", encoding="utf-8") if log_path is not None else None

    def publish(self, kind: str, **fields: Any) -> dict[str, Any]:
        with self._lock:
            self._seq += 1
            event = {"seq": self._seq, "time": time.time(), "kind": kind, **fields}
            if kind != "stats":  # periodic stats are live-only; the history keeps what happened
                self._history.append(event)
            subscribers = list(self._subscribers)
            if self._log_file is not None and kind != "stats":
                self._log_file.write(json.dumps(event) + "\n")
                self._log_file.flush()
        for loop, queue in subscribers:
            try:
                loop.call_soon_threadsafe(_offer, queue, event)
            except RuntimeError:  # the subscriber's loop is closed
                with self._lock:
                    self._subscribers.discard((loop, queue))
        if kind in ("alarm", "camera_crashed", "camera_hung", "error"):
            log.warning("event %s: %s", kind, fields)
        elif kind != "stats":
            log.info("event %s: %s", kind, fields)
        return event

    def history(self, since: int = 0) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self._history if e["seq"] > since]

    async def subscribe(self, since: int | None = None) -> AsyncGenerator[dict[str, Any], None]:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        entry = (loop, queue)
        with self._lock:
            backlog = [e for e in self._history if since is not None and e["seq"] > since]
            self._subscribers.add(entry)
        try:
            for e in backlog:
                yield e
            while True:
                yield await queue.get()
        finally:
            with self._lock:
                self._subscribers.discard(entry)

    def close(self) -> None:
        with self._lock:
            if self._log_file is not None:
                self._log_file.close()
                self._log_file = None


def _offer(queue: asyncio.Queue[dict[str, Any]], event: dict[str, Any]) -> None:
    if queue.full():  # a slow client loses the oldest events, never blocks the daemon
        queue.get_nowait()
    queue.put_nowait(event)
