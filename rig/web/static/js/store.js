// What every page shares: the daemon's latest status (GET /api/status, once a second and right after any
// event) and its events (history first, then the server-sent event stream, resumed after a break with
// ?since=<last seq> so nothing is shown twice or lost while the daemon remembers it; a restarted daemon's
// events are taken from its start).

import { api } from "./api.js";

const STATUS_PERIOD_MS = 1000;
const RECONNECT_MS = 2000;
const KEEP_EVENTS = 300;

export class Store {
  constructor() {
    this.status = null;
    this.statusError = null;
    this.events = []; // every event but the periodic stats, oldest first
    this.lastSeq = 0; // the last event seen, stats included
    this.lastEventSeq = 0; // the last event kept (the daemon's history holds these, not the stats)
    this.streamUp = false;
    this._listeners = { status: new Set(), event: new Set(), link: new Set() };
    this._timer = null;
    this._refreshing = null;
    this._again = false;
  }

  /** fn(payload) for "status" (the status object), "event" (one event), "link" (connected: bool). */
  on(kind, fn) {
    this._listeners[kind].add(fn);
    return () => this._listeners[kind].delete(fn);
  }

  _emit(kind, payload) {
    for (const fn of this._listeners[kind]) {
      try {
        fn(payload);
      } catch (e) {
        console.error(`listener for ${kind} failed`, e);
      }
    }
  }

  get connected() {
    return this.statusError === null && this.status !== null;
  }

  start() {
    this._loop();
    this._events();
  }

  /** Re-reads the status now (coalesces calls made while one is in flight). */
  refresh() {
    if (this._refreshing) {
      this._again = true;
      return this._refreshing;
    }
    this._refreshing = (async () => {
      try {
        this.status = await api.get("/api/status");
        this.statusError = null;
        this._emit("status", this.status);
      } catch (e) {
        this.statusError = e;
      }
      this._emit("link", this.connected);
      this._refreshing = null;
      if (this._again) {
        this._again = false;
        this.refresh();
      }
    })();
    return this._refreshing;
  }

  async _loop() {
    await this.refresh();
    this._timer = setTimeout(() => this._loop(), STATUS_PERIOD_MS);
  }

  _accept(event) {
    if (typeof event.seq !== "number" || event.seq <= this.lastSeq) return;
    this.lastSeq = event.seq;
    if (event.kind === "stats") return; // the 1 Hz status poll shows the same figures, and more
    this.lastEventSeq = event.seq;
    this.events.push(event);
    if (this.events.length > KEEP_EVENTS) this.events.splice(0, this.events.length - KEEP_EVENTS);
    this._emit("event", event);
    this.refresh();
  }

  async _events() {
    try {
      // the remembered events first (on every connect: they cover a break in the stream); a daemon that
      // restarted numbers its events from 1 again, seen as a history that ends before the last event shown
      const history = await api.get("/api/events/history");
      const top = history.length ? history[history.length - 1].seq : 0;
      if (top < this.lastEventSeq) {
        this.lastSeq = 0;
        this.lastEventSeq = 0;
      }
      for (const e of history) this._accept(e);
      const response = await fetch(`/api/events?since=${this.lastSeq}`, {
        credentials: "same-origin",
        cache: "no-store",
        headers: { Accept: "text/event-stream" },
      });
      if (response.status === 401) {
        window.location.assign("/");
        return;
      }
      if (!response.ok || !response.body) throw new Error(`HTTP ${response.status}`);
      this.streamUp = true;
      const reader = response.body.getReader();
      const decoder = new TextDecoder();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          const data = block
            .split("\n")
            .filter((line) => line.startsWith("data: "))
            .map((line) => line.slice(6))
            .join("\n");
          if (data) {
            try {
              this._accept(JSON.parse(data));
            } catch (e) {
              console.error("bad event from the daemon", e);
            }
          }
        }
      }
    } catch (e) {
      console.warn("event stream interrupted", e);
    }
    this.streamUp = false;
    setTimeout(() => this._events(), RECONNECT_MS);
  }
}
