// The rig's calibrations (GET /api/calibration): every version, the current one marked, how each was made,
// and a Restore button for each earlier one (POST /api/calibration/restore).

import { age, h, setText } from "./dom.js";

function created(iso) {
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? String(iso || "–") : d.toLocaleString([], { hour12: false });
}

export class CalibrationsList {
  constructor(ctx) {
    this.ctx = ctx;
    this.current = h("p", { class: "big-value", dataset: { field: "current_calibration" } }, "–");
    this.rows = h("tbody", {});
    this.empty = h("p", { class: "dim" }, "No calibration installed yet: a full session makes the first one.");
    this.table = h("table", { class: "cams-table wz-versions", id: "calibration-versions" },
      h("thead", {}, h("tr", {}, ["id", "created", "RMS", "made by", ""].map((c) => h("th", {}, c)))),
      this.rows);
    this.el = h("section", { class: "panel panel-wide", id: "calibrations-panel" },
      h("h2", {}, "Calibrations"), this.current, this.empty, this.table);
    this.key = null;
  }

  async refresh() {
    try {
      this.render(await this.ctx.api.get("/api/calibration"));
    } catch (e) {
      setText(this.current, `calibrations unavailable: ${e.message}`);
    }
  }

  render(data) {
    const key = JSON.stringify([data.versions, data.history, data.current && data.current.id]);
    const cur = data.current;
    setText(this.current, cur
      ? `current: ${cur.id} (${typeof cur.rms_px === "number" ? cur.rms_px.toFixed(3) : "–"} px, ${age(cur.age_s)} old)`
      : "not calibrated");
    this.current.dataset.id = cur ? cur.id : "";
    if (key === this.key) return;
    this.key = key;
    const how = new Map();
    for (const e of data.history || []) how.set(e.id, e.how); // the latest entry per id wins
    const versions = [...(data.versions || [])].reverse(); // newest first
    this.empty.hidden = versions.length > 0;
    this.table.hidden = versions.length === 0;
    this.rows.replaceChildren(...versions.map((v) => {
      const button = h("button", { class: "btn btn-stop wz-restore", type: "button", dataset: { id: v.id } },
        "Restore");
      button.addEventListener("click", () => this._restore(button, v.id));
      const mark = v.current ? h("span", { class: "badge", dataset: { state: "streaming" } }, "current") : button;
      return h("tr", { dataset: { id: v.id, current: String(Boolean(v.current)) } },
        h("td", {}, v.id), h("td", {}, created(v.created)),
        h("td", {}, typeof v.rms_px === "number" ? `${v.rms_px.toFixed(3)} px` : "–"),
        h("td", { class: "wz-how" }, how.get(v.id) || "–"), h("td", {}, mark));
    }));
  }

  async _restore(button, id) {
    if (!window.confirm(`Make ${id} the rig's current calibration again?`)) return;
    button.disabled = true;
    try {
      await this.ctx.api.post("/api/calibration/restore", { id });
      this.ctx.notify(`${id} is the rig's current calibration again`);
    } catch (e) {
      this.ctx.notify(e.message, "error");
      button.disabled = false;
    }
    await this.refresh();
    this.ctx.store.refresh();
  }
}
