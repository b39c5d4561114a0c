// Camera tiles: live preview (polled as JPEG while the tile is on screen and the rig streams), status, what a
// starting camera prepares (a first start builds the body model and renders clips: minutes), fps, frames, drops,
// temperature, restarts, missing sync sets, clock-fit residual (sync), last error.

import { h, field, int, num, setText } from "./dom.js";

const PREVIEW_PERIOD_MS = 250; // 4 Hz per visible camera; the daemon caps at 5 Hz whatever we ask
const PREVIEW_RETRY_MS = 1000;
const TEMP_WARN_C = 85; // OAK-D-Lite shuts down at 105 C (docs/oak.md); warn well before
const TEMP_HOT_C = 95;
const LIVE_STATES = new Set(["streaming", "recording"]);

/** Polls one camera's preview.jpg into an <img> (blob: URLs, the previous one revoked once replaced). */
class PreviewFeed {
  constructor(api, cameraId, img, overlay, tile) {
    this.api = api;
    this.cameraId = cameraId;
    this.img = img;
    this.overlay = overlay;
    this.tile = tile;
    this.visible = true;
    this.live = false;
    this.timer = null;
    this.url = null;
    this.count = 0;
    this.stopped = false;
    this.idle = "not streaming";
  }

  setLive(live) {
    if (live === this.live) return;
    this.live = live;
    if (!live) this._show(this.idle, true);
    this._schedule(0);
  }

  /** What the tile says while it shows no live image: "not streaming", or what the camera prepares. */
  setIdle(message) {
    if (message === this.idle) return;
    this.idle = message;
    if (!this.live) this._show(message, true);
  }

  setVisible(visible) {
    this.visible = visible;
    this._schedule(0);
  }

  // a message covers the tile until the first image; after that it is a strip under the last image shown
  _show(message, cover = false) {
    setText(this.overlay, message || "");
    this.overlay.hidden = !message;
    this.overlay.classList.toggle("note", this.count > 0 && !cover);
  }

  _schedule(ms) {
    clearTimeout(this.timer);
    this.timer = null;
    if (this.stopped || !this.live || !this.visible || document.hidden) return;
    this.timer = setTimeout(() => this._tick(), ms);
  }

  async _tick() {
    let next = PREVIEW_PERIOD_MS;
    try {
      const blob = await this.api.preview(this.cameraId);
      if (this.stopped) return;
      const url = URL.createObjectURL(blob);
      const old = this.url;
      this.url = url;
      this.img.src = url;
      if (old) URL.revokeObjectURL(old);
      this.count += 1;
      this.tile.dataset.previews = String(this.count);
      this._show("");
    } catch (e) {
      this._show(e.message);
      next = PREVIEW_RETRY_MS;
    }
    this._schedule(next);
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.url) URL.revokeObjectURL(this.url);
  }
}

export class CameraTiles {
  constructor(api) {
    this.api = api;
    this.el = h("section", { class: "tiles", id: "tiles", "aria-label": "cameras" });
    this.tiles = new Map();
    this.observer = new IntersectionObserver((entries) => {
      for (const entry of entries) {
        const tile = this.tiles.get(entry.target.dataset.camera);
        if (tile) tile.feed.setVisible(entry.isIntersecting);
      }
    });
    this._onVisibility = () => {
      for (const t of this.tiles.values()) t.feed.setVisible(t.feed.visible);
    };
    document.addEventListener("visibilitychange", this._onVisibility);
  }

  _make(cameraId) {
    const img = h("img", { alt: `${cameraId} live preview`, class: "preview-img" });
    const overlay = h("div", { class: "preview-overlay" }, "not streaming");
    const badge = h("span", { class: "badge", dataset: { field: "status" } }, "–");
    const f = {
      fps: field("fps", "fps"),
      frames: field("frames", "frames"),
      drops: field("drops", "drops"),
      temp: field("temp", "temperature"),
      restarts: field("restarts", "restarts"),
      missing: field("missing sets", "missing_sets"),
      clock: field("clock fit σ", "clock_sigma"),
      link: field("link", "link"),
    };
    const error = h("div", { class: "tile-error", dataset: { field: "last_error" }, hidden: true });
    const prepText = h("span", { dataset: { field: "preparing" } });
    const prepBar = h("progress", { max: "1", dataset: { field: "preparing_progress" }, hidden: true });
    const preparing = h("div", { class: "tile-preparing", hidden: true }, prepText, prepBar);
    const el = h(
      "article",
      { class: "tile", dataset: { camera: cameraId, previews: "0" } },
      h("header", { class: "tile-head" }, h("h3", {}, cameraId), badge),
      preparing,
      h("div", { class: "preview" }, img, overlay),
      h("div", { class: "kvs" }, Object.values(f).map((x) => x.row)),
      error,
    );
    const feed = new PreviewFeed(this.api, cameraId, img, overlay, el);
    this.observer.observe(el);
    return { el, badge, f, error, feed, prep: { el: preparing, text: prepText, bar: prepBar } };
  }

  update(status) {
    const cameras = status.cameras || {};
    const ids = Object.keys(cameras);
    for (const [id, tile] of this.tiles) {
      if (!(id in cameras)) {
        tile.feed.stop();
        this.observer.unobserve(tile.el);
        tile.el.remove();
        this.tiles.delete(id);
      }
    }
    ids.forEach((id, i) => {
      let tile = this.tiles.get(id);
      if (!tile) {
        tile = this._make(id);
        this.tiles.set(id, tile);
      }
      if (this.el.children[i] !== tile.el) this.el.insertBefore(tile.el, this.el.children[i] || null);
      this._fill(tile, cameras[id], status);
    });
  }

  _fill(tile, cam, status) {
    const health = cam.health || {};
    const sync = (status.sync && status.sync.cameras && status.sync.cameras[tile.el.dataset.camera]) || {};
    setText(tile.badge, cam.status || "–");
    tile.badge.dataset.state = cam.status || "unknown";
    tile.el.dataset.status = cam.status || "unknown";
    setText(tile.f.fps.value, num(cam.fps, 1));
    setText(tile.f.frames.value, int(cam.frames));
    const drops = (cam.sequence_gaps || 0) + (health.frames_dropped_device || 0);
    setText(tile.f.drops.value, typeof cam.sequence_gaps === "number" ? String(drops) : "–");
    tile.f.drops.value.dataset.level = drops > 0 ? "warn" : "";
    const t = health.chip_temperature_c;
    setText(tile.f.temp.value, typeof t === "number" ? `${t.toFixed(1)} °C` : "–");
    tile.f.temp.value.dataset.level = t >= TEMP_HOT_C ? "bad" : t >= TEMP_WARN_C ? "warn" : "";
    setText(tile.f.restarts.value, int(cam.restarts));
    tile.f.restarts.value.dataset.level = cam.restarts > 0 ? "warn" : "";
    setText(tile.f.missing.value, typeof sync.missing_sets === "number" ? String(sync.missing_sets) : "–");
    const fit = (status.sync && status.sync.clock_fits && status.sync.clock_fits[tile.el.dataset.camera]) || {};
    setText(tile.f.clock.value, typeof fit.sigma_us === "number" ? `${fit.sigma_us.toFixed(1)} µs` : "–");
    const link = health.usb_speed || (health.link_mbps ? `${health.link_mbps} Mbps` : null);
    setText(tile.f.link.value, link || (health.connected === false ? "disconnected" : "–"));
    const err = cam.last_error || health.last_error;
    tile.error.hidden = !err;
    setText(tile.error, err ? `last error: ${err}` : "");
    this._preparing(tile, cam.status === "starting" ? cam.preparing : null);
    tile.feed.setLive(LIVE_STATES.has(status.state) && cam.status === "streaming");
  }

  // a starting camera: its phase ("rendering clip 5/8"), seconds in it, and a bar where the phase has steps
  _preparing(tile, prep) {
    const { el, text, bar } = tile.prep;
    el.hidden = !prep;
    tile.el.dataset.preparing = prep ? prep.phase : "";
    setText(text, prep ? `${prep.message} (${Math.round(prep.elapsed_s || 0)} s)` : "");
    const steps = prep && typeof prep.total === "number" && prep.total > 0;
    bar.hidden = !steps;
    if (steps) bar.value = Math.min(1, (prep.done || 0) / prep.total);
    tile.feed.setIdle(prep ? `starting: ${prep.message}` : "not streaming");
  }

  destroy() {
    for (const t of this.tiles.values()) t.feed.stop();
    this.observer.disconnect();
    document.removeEventListener("visibilitychange", this._onVisibility);
  }
}
