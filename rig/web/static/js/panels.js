// The rig page's status panels: sync and trigger box, alarms (from events), calibration.

import { age, clock, field, h, int, kv, num, setText } from "./dom.js";

export class SyncPanel {
  constructor() {
    this.f = {
      mode: field("mode", "sync_mode"),
      p50: field("spread p50", "spread_p50"),
      p95: field("spread p95", "spread_p95"),
      max: field("spread max", "spread_max"),
      sets: field("complete sets", "complete_sets"),
      alarms: field("sync alarms", "sync_alarms"),
    };
    this.box = {
      connected: field("trigger box", "box_connected"),
      pulses: field("pulses", "box_pulses"),
      missed: field("missed reports", "box_missed"),
      residual: field("clock residual", "box_residual"),
      drift: field("clock drift", "box_drift"),
    };
    this.el = h(
      "section",
      { class: "panel", id: "sync-panel" },
      h("h2", {}, "Sync"),
      h("div", { class: "kvs" }, Object.values(this.f).map((x) => x.row)),
      h("h2", {}, "Trigger box"),
      h("div", { class: "kvs" }, Object.values(this.box).map((x) => x.row)),
    );
  }

  update(status) {
    const s = status.sync;
    const us = (x) => (typeof x === "number" ? `${x.toFixed(1)} µs` : "–");
    setText(this.f.mode.value, s ? s.mode : "not streaming");
    this.f.mode.value.dataset.level = s && s.mode !== "hardware" ? "warn" : "";
    setText(this.f.p50.value, us(s && s.spread_us_p50));
    setText(this.f.p95.value, us(s && s.spread_us_p95));
    setText(this.f.max.value, us(s && s.spread_us_max));
    const over = s && typeof s.spread_us_p95 === "number" && s.spread_us_p95 > (s.spread_threshold_us || 1000);
    this.f.p95.value.dataset.level = over ? "bad" : "";
    setText(this.f.sets.value, s ? `${int(s.complete_sets)} of ${int(s.sets)}` : "–");
    setText(this.f.alarms.value, s ? int(s.alarms) : "–");
    const b = status.trigger_box;
    if (!b) {
      setText(this.box.connected.value, "none configured (software sync)");
      for (const k of ["pulses", "missed", "residual", "drift"]) setText(this.box[k].value, "–");
      return;
    }
    setText(this.box.connected.value, b.connected ? `connected (${b.device || b.port})` : "not connected");
    this.box.connected.value.dataset.level = b.connected || !b.enabled ? "" : "bad";
    setText(this.box.pulses.value, int(b.pulses));
    setText(this.box.missed.value, int(b.missed_reports));
    const residual = b.clock_residual_us;
    setText(this.box.residual.value, typeof residual === "number" ? `${num(residual)} µs` : "–");
    const drift = b.clock_drift_ppm;
    setText(this.box.drift.value, typeof drift === "number" ? `${num(drift, 2)} ppm` : "–");
  }
}

// events worth the operator's attention, and how each reads
const ALARM_KINDS = new Set([
  "alarm",
  "camera_crashed",
  "camera_hung",
  "camera_error",
  "trigger_box_lost",
  "sync_mode",
  "record_drop",
  "error",
]);

export function alarmLine(e) {
  const what = e.kind === "alarm" ? e.alarm : e.kind.replace(/_/g, " ");
  let message = e.message || "";
  if (e.kind === "sync_mode") message = `sync is now ${e.mode}${e.reason ? `: ${e.reason}` : ""}`;
  if (e.kind === "record_drop") message = `${e.count} frame(s) dropped while recording: ${e.reason}`;
  const level = e.kind === "alarm" && e.alarm === "recovered" ? "ok" : e.kind === "record_drop" ? "warn" : "bad";
  return { what, message, level };
}

export class AlarmsPanel {
  constructor(limit = 50) {
    this.limit = limit;
    this.count = h("span", { class: "count", dataset: { field: "alarm_count" } }, "0");
    this.list = h("ol", { class: "alarms", id: "alarms" });
    this.empty = h("p", { class: "dim" }, "No alarms.");
    const title = h("h2", {}, "Alarms ", this.count);
    this.el = h("section", { class: "panel", id: "alarms-panel" }, title, this.empty, this.list);
    this.shown = 0;
  }

  add(e) {
    if (!ALARM_KINDS.has(e.kind)) return;
    const { what, message, level } = alarmLine(e);
    const item = h(
      "li",
      { class: "alarm", dataset: { level, kind: e.kind, camera: e.camera || "" } },
      h("span", { class: "alarm-time" }, clock(e.time)),
      h("span", { class: "alarm-what" }, [e.camera, what].filter(Boolean).join(" · ")),
      h("span", { class: "alarm-message" }, message),
    );
    this.list.prepend(item);
    while (this.list.children.length > this.limit) this.list.lastElementChild.remove();
    this.shown += 1;
    this.empty.hidden = true;
    setText(this.count, String(this.shown));
  }
}

/** status.calibration, once the daemon reports one: {age_s (or age, seconds), rms_px, id?, path?, cameras?}. */
export function renderCalibration(el, status) {
  const c = status && status.calibration;
  el.replaceChildren();
  const ageS = c ? (typeof c.age_s === "number" ? c.age_s : c.age) : undefined;
  if (!c || typeof c !== "object" || (typeof ageS !== "number" && typeof c.rms_px !== "number")) {
    el.dataset.calibrated = "false";
    el.append(
      h("p", { class: "big-value", dataset: { field: "calibration" } }, "not calibrated"),
      h("p", { class: "dim" }, "The daemon reports no calibration for this rig."),
    );
    return;
  }
  el.dataset.calibrated = "true";
  const rows = [
    ["age", "calibration_age", age(ageS)],
    ["RMS error", "calibration_rms", typeof c.rms_px === "number" ? `${c.rms_px.toFixed(2)} px` : "–"],
  ];
  if (c.id) rows.push(["id", "calibration_id", c.id]);
  if (c.path) rows.push(["file", "calibration_path", c.path]);
  el.append(
    h("p", { class: "big-value", dataset: { field: "calibration" } }, "calibrated"),
    h("div", { class: "kvs" }, rows.map(([label, name, value]) => kv(label, name, value))),
  );
}

export class CalibrationPanel {
  constructor() {
    this.body = h("div", { id: "calibration" });
    this.el = h("section", { class: "panel", id: "calibration-panel" }, h("h2", {}, "Calibration"), this.body);
    this.last = undefined;
  }

  update(status) {
    const key = JSON.stringify(status.calibration ?? null);
    if (key === this.last) return;
    this.last = key;
    renderCalibration(this.body, status);
  }
}
