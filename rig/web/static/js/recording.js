// Streaming controls and the recording panel: take name, duration, notes, start/stop, elapsed, per-camera
// frames written/dropped while recording, and what the last take committed.

import { bytes, duration, h, int, kv, setText } from "./dom.js";

const TAKE_NAME = /^[A-Za-z0-9._-]+$/;
const COLUMNS = ["camera", "written", "dropped", "queued", "bytes"];

function suggestedTake() {
  const d = new Date();
  const p = (n) => String(n).padStart(2, "0");
  const day = `${d.getFullYear()}${p(d.getMonth() + 1)}${p(d.getDate())}`;
  return `take-${day}-${p(d.getHours())}${p(d.getMinutes())}${p(d.getSeconds())}`;
}

/** Runs one daemon command from a button: disables it while in flight, shows the daemon's refusal. */
async function command(button, ctx, path, body, done) {
  const label = button.textContent;
  button.disabled = true;
  button.dataset.busy = "true";
  button.textContent = `${label}…`;
  try {
    const result = await ctx.api.post(path, body);
    if (done) done(result);
  } catch (e) {
    ctx.notify(e.message, "error");
  } finally {
    button.textContent = label;
    delete button.dataset.busy;
    ctx.store.refresh();
  }
}

export class StreamControls {
  constructor(ctx) {
    this.start = h("button", { class: "btn btn-go", id: "stream-start", type: "button" }, "Start streaming");
    this.stop = h("button", { class: "btn btn-stop", id: "stream-stop", type: "button" }, "Stop streaming");
    this.start.addEventListener("click", () => command(this.start, ctx, "/api/stream/start"));
    this.state = null;
    this.stop.addEventListener("click", () => {
      // a stray tap on the tablet must not end a take
      const ask = "Stop streaming? The take being recorded ends here.";
      if (this.state === "recording" && !window.confirm(ask)) return;
      command(this.stop, ctx, "/api/stream/stop");
    });
    this.el = h("section", { class: "controls", id: "stream-controls" }, this.start, this.stop);
  }

  update(status) {
    this.state = status.state;
    if (this.start.dataset.busy || this.stop.dataset.busy) return;
    this.start.disabled = status.state !== "idle";
    this.stop.disabled = !["streaming", "recording"].includes(status.state);
  }
}

export class RecordingPanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.take = h("input", {
      id: "take-name", type: "text", value: suggestedTake(), autocomplete: "off", spellcheck: "false",
      pattern: "[A-Za-z0-9._\\-]+", "aria-label": "take name",
    });
    this.duration = h("input", {
      id: "take-duration", type: "number", min: "0.1", step: "any", inputmode: "decimal",
      placeholder: "until stopped", "aria-label": "duration in seconds",
    });
    this.notes = h("textarea", {
      id: "take-notes", rows: "2", placeholder: "notes stored with the take", "aria-label": "notes",
    });
    this.start = h("button", { class: "btn btn-rec", id: "record-start", type: "button" }, "Start recording");
    this.stop = h("button", { class: "btn btn-stop", id: "record-stop", type: "button" }, "Stop recording");
    this.start.addEventListener("click", () => this._start());
    this.stop.addEventListener("click", () => command(this.stop, ctx, "/api/record/stop"));
    this.now = h("div", { class: "recording-now", id: "recording-now" });
    this.elapsed = h("span", { class: "big-value", dataset: { field: "elapsed" } }, "–");
    this.nowTake = h("span", { class: "value", dataset: { field: "recording_take" } }, "");
    this.perCamera = h("tbody", {});
    this.now.append(
      h("div", { class: "kv" }, h("span", { class: "label" }, "recording"), this.nowTake),
      h("div", { class: "kv" }, h("span", { class: "label" }, "elapsed"), this.elapsed),
      h(
        "table",
        { class: "cams-table", id: "recording-cameras" },
        h("thead", {}, h("tr", {}, COLUMNS.map((c) => h("th", {}, c)))),
        this.perCamera,
      ),
    );
    const none = h("p", { class: "dim" }, "No take recorded since the daemon started.");
    this.last = h("div", { class: "last-take", id: "last-take" }, none);
    this._lastKey = null;
    this.el = h(
      "section",
      { class: "panel panel-wide", id: "recording-panel" },
      h("h2", {}, "Recording"),
      h("div", { class: "form" },
        h("label", {}, h("span", { class: "label" }, "take name"), this.take),
        h("label", {}, h("span", { class: "label" }, "duration (s)"), this.duration),
        h("label", { class: "form-wide" }, h("span", { class: "label" }, "notes"), this.notes)),
      h("div", { class: "controls" }, this.start, this.stop),
      this.now,
      h("h3", {}, "Last take"),
      this.last,
    );
  }

  _start() {
    const take = this.take.value.trim();
    if (!TAKE_NAME.test(take)) {
      this.ctx.notify("the take name may only hold letters, digits, '.', '_' and '-'", "error");
      this.take.focus();
      return;
    }
    const body = { take, notes: this.notes.value };
    const d = this.duration.value.trim();
    if (d) {
      const s = Number(d);
      if (!Number.isFinite(s) || s <= 0) {
        this.ctx.notify("the duration must be a number of seconds above 0 (or empty: until stopped)", "error");
        return;
      }
      body.duration_s = s;
    }
    command(this.start, this.ctx, "/api/record/start", body);
  }

  update(status) {
    if (!this.start.dataset.busy && !this.stop.dataset.busy) {
      this.start.disabled = status.state !== "streaming";
      this.stop.disabled = status.state !== "recording";
    }
    const rec = status.recording;
    this.now.hidden = !rec;
    this.el.dataset.recording = rec ? "true" : "false";
    if (rec) {
      setText(this.nowTake, rec.take);
      const elapsed = duration(rec.elapsed_s);
      setText(this.elapsed, rec.duration_s ? `${elapsed} of ${duration(rec.duration_s)}` : elapsed);
      this._rows(rec, status);
    }
    this._lastTake(status.last_take);
  }

  _rows(rec, status) {
    const rows = (rec.cameras || []).map((id) => {
      const r = (((status.cameras || {})[id] || {}).health || {}).recording || {};
      const dropped = r.dropped ?? (rec.drops || {})[id];
      return h(
        "tr",
        { dataset: { camera: id } },
        h("td", {}, id),
        h("td", { dataset: { field: "written" } }, int(r.written)),
        h("td", { dataset: { field: "dropped", level: dropped > 0 ? "warn" : "" } }, int(dropped)),
        h("td", { dataset: { field: "queued" } }, r.queue_capacity ? `${int(r.queued)} / ${r.queue_capacity}` : "–"),
        h("td", { dataset: { field: "bytes" } }, bytes(r.bytes)),
      );
    });
    this.perCamera.replaceChildren(...rows);
  }

  _lastTake(last) {
    const key = JSON.stringify(last ?? null);
    if (key === this._lastKey) return;
    this._lastKey = key;
    if (!last) return;
    // that name is taken now (stopped here, elsewhere, or by its duration): offer a fresh one
    if (this.take.value.trim() === last.take && document.activeElement !== this.take) {
      this.take.value = suggestedTake();
    }
    const frames = last.frames || {};
    const total = Object.values(frames).reduce((a, b) => a + b, 0);
    const perCamera = Object.entries(frames)
      .map(([cam, n]) => `${cam} ${n}`)
      .join(", ");
    this.last.replaceChildren(
      kv("take", "last_take", last.take),
      kv("stopped by", "last_reason", last.reason || "–"),
      kv("frames", "last_frames", `${total} (${perCamera})`),
      kv("drops", "last_drops", int(last.drops), { level: last.drops > 0 ? "warn" : "" }),
      kv("folder", "last_path", last.path || "–", { cls: "path" }),
    );
  }
}
