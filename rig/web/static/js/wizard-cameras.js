// The wizard's per-camera view: each camera's last detection (corners drawn by the daemon) with its coverage
// heat map on a canvas over it, progress bar, what is still missing; and the co-visibility graph (SVG).

import { h, int, setText } from "./dom.js";

const PREVIEW_MIN_MS = 400; // re-fetch a camera's detection preview at most this often (detections run at ~3 Hz)
const SVG_NS = "http://www.w3.org/2000/svg";

/** An SVG element with attributes (children appended). */
function svg(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) el.setAttribute(k, String(v));
  for (const c of children) el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return el;
}

const pct = (x) => (typeof x === "number" && Number.isFinite(x) ? `${Math.round(100 * Math.min(1, x))}%` : "–");

/** A progress bar: <div.bar><div.bar-fill></div></div>; set(fraction, enough). */
export function progressBar(name) {
  const fill = h("div", { class: "bar-fill" });
  const el = h("div", { class: "bar", dataset: { field: name }, role: "progressbar", "aria-valuemin": "0",
    "aria-valuemax": "100" }, fill);
  return {
    el,
    set(fraction, enough) {
      const f = Math.max(0, Math.min(1, Number(fraction) || 0));
      fill.style.width = `${(100 * f).toFixed(1)}%`; // CSSOM, allowed by the page's CSP (no inline style attrs)
      el.setAttribute("aria-valuenow", String(Math.round(100 * f)));
      el.dataset.value = f.toFixed(4);
      el.dataset.enough = String(Boolean(enough));
    },
  };
}

/** Colour of one coverage cell: red (nothing seen) through amber to green (covered), translucent. */
export function cellColour(v) {
  const x = Math.max(0, Math.min(1, Number(v) || 0));
  const hue = 355 + x * 125; // 355 (red) .. 480 = 120 (green)
  return `hsla(${hue % 360}, 80%, 50%, ${0.36 - 0.12 * x})`;
}

/** Draws a rows x cols grid of 0..1 values over the canvas (sized to its element). */
export function drawHeatMap(canvas, grid) {
  const rect = canvas.getBoundingClientRect();
  const w = Math.max(1, Math.round(rect.width));
  const hgt = Math.max(1, Math.round(rect.height));
  if (canvas.width !== w || canvas.height !== hgt) {
    canvas.width = w;
    canvas.height = hgt;
  }
  const g = canvas.getContext("2d");
  g.clearRect(0, 0, w, hgt);
  const rows = Array.isArray(grid) ? grid.length : 0;
  const cols = rows ? grid[0].length : 0;
  if (!rows || !cols) return;
  const cw = w / cols;
  const ch = hgt / rows;
  for (let r = 0; r < rows; r += 1) {
    for (let c = 0; c < cols; c += 1) {
      g.fillStyle = cellColour(grid[r][c]);
      g.fillRect(c * cw, r * ch, cw, ch);
    }
  }
  g.strokeStyle = "rgba(255, 255, 255, 0.25)";
  g.lineWidth = 1;
  g.beginPath();
  for (let c = 1; c < cols; c += 1) g.moveTo(Math.round(c * cw) + 0.5, 0), g.lineTo(Math.round(c * cw) + 0.5, hgt);
  for (let r = 1; r < rows; r += 1) g.moveTo(0, Math.round(r * ch) + 0.5), g.lineTo(w, Math.round(r * ch) + 0.5);
  g.stroke();
}

class WizardTile {
  constructor(api, cameraId) {
    this.api = api;
    this.cameraId = cameraId;
    this.img = h("img", { class: "wz-preview-img", alt: `${cameraId}: last detection` });
    this.canvas = h("canvas", { class: "wz-heat", "aria-label": `${cameraId} coverage heat map` });
    this.overlay = h("div", { class: "preview-overlay" }, "waiting for the first detection");
    this.badge = h("span", { class: "badge", dataset: { field: "enough" } }, "–");
    this.bar = progressBar("camera_progress");
    this.percent = h("span", { class: "value", dataset: { field: "camera_fraction" } }, "–");
    this.views = h("span", { class: "value", dataset: { field: "n_views" } }, "–");
    this.corners = h("span", { class: "value", dataset: { field: "corners" } }, "–");
    this.components = h("div", { class: "wz-components" });
    this.missing = h("ul", { class: "wz-missing", dataset: { field: "missing" } });
    this.error = h("div", { class: "tile-error", dataset: { field: "camera_error" }, hidden: true });
    this.el = h(
      "article",
      { class: "tile wz-tile", dataset: { camera: cameraId, previews: "0" } },
      h("header", { class: "tile-head" }, h("h3", {}, cameraId), this.badge),
      h("div", { class: "wz-preview" }, this.img, this.canvas, this.overlay),
      h("div", { class: "wz-tile-body" },
        h("div", { class: "wz-progress-row" }, this.bar.el, this.percent),
        h("div", { class: "kvs" },
          h("div", { class: "kv" }, h("span", { class: "label" }, "views kept"), this.views),
          h("div", { class: "kv" }, h("span", { class: "label" }, "corners now"), this.corners)),
        this.components,
        this.missing),
      this.error,
    );
    this.url = null;
    this.count = 0;
    this.lastKey = null;
    this.fetching = false;
    this.lastFetch = 0;
    this.grid = null;
    this.stopped = false;
    this.img.addEventListener("load", () => this.redraw());
  }

  update(snap, cov, active) {
    const c = (cov.cameras || {})[this.cameraId] || {};
    this.bar.set(c.fraction, c.enough);
    setText(this.percent, pct(c.fraction));
    setText(this.badge, c.enough ? "enough" : "not enough");
    this.badge.dataset.state = c.enough ? "streaming" : "starting";
    this.el.dataset.enough = String(Boolean(c.enough));
    setText(this.views, int(c.n_views));
    const seen = (snap.last_seen || {})[this.cameraId];
    setText(this.corners, seen ? int(seen.corners) : "–");
    const comps = c.components || {};
    const key = JSON.stringify(comps);
    if (key !== this.components.dataset.key) {
      this.components.dataset.key = key;
      this.components.replaceChildren(
        ...Object.entries(comps).map(([name, v]) =>
          h("span", { class: "wz-chip", dataset: { component: name, level: v >= 1 ? "ok" : "" } },
            `${name} ${pct(v)}`)),
      );
    }
    const missing = c.missing || [];
    const mkey = JSON.stringify(missing);
    if (mkey !== this.missing.dataset.key) {
      this.missing.dataset.key = mkey;
      this.missing.replaceChildren(
        ...(missing.length ? missing.map((m) => h("li", {}, m)) : [h("li", { class: "ok" }, "nothing missing")]),
      );
    }
    const err = (snap.errors || {})[this.cameraId];
    this.error.hidden = !err;
    setText(this.error, err ? `detection: ${err}` : "");
    this.grid = c.grid || null;
    this.redraw();
    // a new detection came in (the daemon keeps each camera's last one): fetch its preview
    const stamp = seen ? `${seen.t_rig_s}` : null;
    if (active && stamp !== null && stamp !== this.lastKey) this._fetch(stamp);
  }

  redraw() {
    if (this.grid) drawHeatMap(this.canvas, this.grid);
  }

  async _fetch(stamp) {
    const now = performance.now();
    if (this.fetching || now - this.lastFetch < PREVIEW_MIN_MS || document.hidden) return;
    this.fetching = true;
    this.lastFetch = now;
    try {
      const blob = await this.api.blob(`/api/calibration/session/preview/${encodeURIComponent(this.cameraId)}.jpg`);
      if (this.stopped) return;
      const url = URL.createObjectURL(blob);
      const old = this.url;
      this.url = url;
      this.img.src = url;
      if (old) URL.revokeObjectURL(old);
      this.lastKey = stamp;
      this.count += 1;
      this.el.dataset.previews = String(this.count);
      this.overlay.hidden = true;
    } catch (e) {
      setText(this.overlay, e.message);
      this.overlay.hidden = false;
      this.overlay.classList.toggle("note", this.count > 0);
    } finally {
      this.fetching = false;
    }
  }

  stop() {
    this.stopped = true;
    if (this.url) URL.revokeObjectURL(this.url);
  }
}

export class WizardTiles {
  constructor(api) {
    this.api = api;
    this.el = h("section", { class: "tiles wz-tiles", id: "wizard-tiles", "aria-label": "cameras" });
    this.tiles = new Map();
    this._onResize = () => {
      for (const t of this.tiles.values()) t.redraw();
    };
    window.addEventListener("resize", this._onResize);
  }

  update(snap) {
    const ids = snap ? snap.cameras || [] : [];
    const fresh = !snap || snap.id !== this.sessionId; // a new session: no previews of the last one
    this.sessionId = snap ? snap.id : null;
    for (const [id, t] of this.tiles) {
      if (fresh || !ids.includes(id)) {
        t.stop();
        t.el.remove();
        this.tiles.delete(id);
      }
    }
    if (!snap) return;
    const cov = snap.coverage || {};
    const active = ["collecting", "solving", "solved", "failed"].includes(snap.state);
    ids.forEach((id, i) => {
      let t = this.tiles.get(id);
      if (!t) {
        t = new WizardTile(this.api, id);
        this.tiles.set(id, t);
      }
      if (this.el.children[i] !== t.el) this.el.insertBefore(t.el, this.el.children[i] || null);
      t.update(snap, cov, active);
    });
  }

  destroy() {
    for (const t of this.tiles.values()) t.stop();
    window.removeEventListener("resize", this._onResize);
  }
}

/** The co-visibility graph: cameras on a circle, an edge per pair that shares views or must be linked. */
export class CoVisibilityGraph {
  constructor() {
    this.svg = svg("svg", { viewBox: "0 0 400 300", class: "wz-graph-svg", role: "img",
      "aria-label": "co-visibility graph: cameras and the views they share" });
    this.summary = h("p", { class: "dim", dataset: { field: "pairs_summary" } }, "");
    this.el = h("section", { class: "panel", id: "wizard-graph" }, h("h2", {}, "Cameras seen together"),
      this.svg, this.summary);
    this.key = null;
  }

  update(snap) {
    const cov = (snap && snap.coverage) || {};
    const ids = (snap && snap.cameras) || [];
    const pairs = cov.pairs || [];
    const key = JSON.stringify([ids, pairs, cov.groups]);
    if (key === this.key) return;
    this.key = key;
    const n = ids.length;
    const cx = 200;
    const cy = 150;
    const r = n > 1 ? 110 : 0;
    const at = new Map(ids.map((id, i) => {
      const a = -Math.PI / 2 + (2 * Math.PI * i) / Math.max(1, n);
      return [id, [cx + r * Math.cos(a), cy + r * Math.sin(a)]];
    }));
    const groupOf = new Map();
    (cov.groups || []).forEach((g, gi) => g.forEach((c) => groupOf.set(c, gi)));
    const edges = [];
    const labels = [];
    for (const p of pairs) {
      if (!at.has(p.a) || !at.has(p.b) || (!p.shared_views && !p.required)) continue;
      const [x1, y1] = at.get(p.a);
      const [x2, y2] = at.get(p.b);
      const state = p.linked && p.required ? "linked" : p.required ? "needed" : "shared";
      const weight = p.required ? Math.min(1, p.shared_views / p.required) : Math.min(1, p.shared_views / 8);
      edges.push(svg("line", { x1, y1, x2, y2, class: `wz-edge wz-edge-${state}`, "data-pair": `${p.a}-${p.b}`,
        "data-state": state, "stroke-width": (2 + 6 * weight).toFixed(1),
        "stroke-dasharray": state === "needed" ? "10 8" : null }));
      const text = p.required ? `${p.shared_views}/${p.required}` : String(p.shared_views);
      labels.push(svg("text", { x: (x1 + x2) / 2, y: (y1 + y2) / 2 - 6, class: "wz-edge-label",
        "text-anchor": "middle", "data-pair": `${p.a}-${p.b}` }, text));
    }
    const nodes = ids.map((id) => {
      const [x, y] = at.get(id);
      const g = groupOf.has(id) ? groupOf.get(id) % 6 : 0;
      return svg("g", { class: "wz-node", "data-camera": id, "data-group": g },
        svg("circle", { cx: x, cy: y, r: 26 }),
        svg("text", { x, y: y + 6, "text-anchor": "middle" }, id));
    });
    this.svg.replaceChildren(...edges, ...labels, ...nodes);
    const required = pairs.filter((p) => p.required);
    const linked = required.filter((p) => p.linked).length;
    const groups = (cov.groups || []).length;
    setText(this.summary, required.length
      ? `${linked} of ${required.length} pairs linked; ${groups <= 1 ? "all cameras connected" : `${groups} separate groups`}`
      : "no camera pairs needed in this mode");
  }
}
