// The calibration wizard's session panels: the start form (mode, camera), the instructions, overall progress
// and view counts, the session's buttons (solve, accept, keep collecting, cancel), the solve's key figures and
// a check's verdict. The page (pages/wizard.js) feeds them the session snapshot (GET /api/calibration/session).

import { h, int, kv, num, setText } from "./dom.js";
import { progressBar } from "./wizard-cameras.js";

export const MODES = [
  { id: "full", title: "Full rig", hint: "every camera's intrinsics and poses" },
  { id: "intrinsics", title: "One camera", hint: "one camera's intrinsics (lens)" },
  { id: "extrinsics", title: "Extrinsics refresh", hint: "camera poses only, after a camera was bumped" },
  { id: "check", title: "Check", hint: "measure the current calibration, flag drift" },
];
export const LIVE = new Set(["collecting", "solving", "solved", "failed"]); // a session that blocks a new one

/** Runs one POST from a button: disabled while in flight; the daemon's refusal goes to onError. */
export async function post(button, ctx, path, body, onError) {
  const label = button.textContent;
  button.disabled = true;
  button.dataset.busy = "true";
  button.textContent = `${label}…`;
  try {
    return await ctx.api.post(path, body);
  } catch (e) {
    ctx.notify(e.message, "error");
    if (onError) onError(e);
    return null;
  } finally {
    button.textContent = label;
    button.disabled = false; // the next update sets it by the session's state
    delete button.dataset.busy;
  }
}

export class StartForm {
  constructor(ctx, onStarted) {
    this.ctx = ctx;
    this.choices = MODES.map((m) => {
      const input = h("input", { type: "radio", name: "wizard-mode", value: m.id, id: `wizard-mode-${m.id}` });
      input.checked = m.id === "full";
      input.addEventListener("change", () => this._mode());
      return h("label", { class: "wz-choice", for: `wizard-mode-${m.id}` }, input,
        h("span", { class: "wz-choice-title" }, m.title), h("span", { class: "wz-choice-hint" }, m.hint));
    });
    this.camera = h("select", { id: "wizard-camera", "aria-label": "camera to calibrate" });
    this.cameraRow = h("label", { class: "wz-camera", hidden: true },
      h("span", { class: "label" }, "camera"), this.camera);
    this.button = h("button", { class: "btn btn-go", id: "wizard-start", type: "button" }, "Start");
    this.error = h("p", { class: "wz-error", id: "wizard-start-error", role: "alert", hidden: true });
    this.hint = h("p", { class: "dim", id: "wizard-start-hint" }, "");
    this.button.addEventListener("click", () => this._start(onStarted));
    this.el = h("section", { class: "panel panel-wide", id: "wizard-start-panel" },
      h("h2", {}, "New calibration session"),
      h("fieldset", { class: "wz-modes" }, h("legend", { class: "label" }, "what to calibrate"), this.choices),
      this.cameraRow,
      h("div", { class: "controls" }, this.button),
      this.hint, this.error);
  }

  get mode() {
    const checked = this.el.querySelector("input[name=wizard-mode]:checked");
    return checked ? checked.value : "full";
  }

  _mode() {
    this.cameraRow.hidden = this.mode !== "intrinsics";
  }

  update(status) {
    const ids = Object.keys((status && status.cameras) || {});
    const have = [...this.camera.options].map((o) => o.value);
    if (JSON.stringify(ids) !== JSON.stringify(have)) {
      const keep = this.camera.value;
      this.camera.replaceChildren(...ids.map((id) => h("option", { value: id }, id)));
      if (ids.includes(keep)) this.camera.value = keep;
    }
    const state = status ? status.state : "unknown";
    setText(this.hint, state === "streaming" ? "Hold the board where the cameras see it, then Start."
      : `The rig is ${state}: the wizard needs it streaming (Start streaming above).`);
  }

  async _start(onStarted) {
    this.error.hidden = true;
    const mode = this.mode;
    const body = { mode, cameras: mode === "intrinsics" ? [this.camera.value] : null, target: null, rate_hz: 3.0 };
    const snap = await post(this.button, this.ctx, "/api/calibration/session", body, (e) => {
      setText(this.error, e.message);
      this.error.hidden = false;
    });
    if (snap) this.ctx.notify(`calibration session ${snap.id} started (${mode})`); // replaces an old refusal
    onStarted(snap);
  }
}

/** The instructions, the first one largest; the session's state and message above them. */
export class Instructions {
  constructor() {
    this.state = h("span", { class: "badge", id: "wizard-state", dataset: { state: "unknown" } }, "–");
    this.title = h("span", { class: "wz-session-title", dataset: { field: "session" } }, "");
    this.message = h("p", { class: "wz-message", id: "wizard-message", hidden: true });
    this.list = h("ol", { class: "wz-instructions", id: "wizard-instructions" });
    this.el = h("section", { class: "panel panel-wide wz-top", id: "wizard-session-head" },
      h("div", { class: "wz-head" }, this.title, this.state), this.message, this.list);
    this.key = null;
  }

  update(snap) {
    setText(this.state, snap.state);
    this.state.dataset.state = snap.state;
    this.el.dataset.state = snap.state;
    const mode = (MODES.find((m) => m.id === snap.mode) || { title: snap.mode }).title;
    setText(this.title, `${mode}: ${(snap.cameras || []).join(", ")}`);
    this.message.hidden = !snap.message;
    setText(this.message, snap.message || "");
    const lines = snap.state === "collecting" ? snap.instructions || [] : [];
    const key = JSON.stringify(lines);
    if (key === this.key) return;
    this.key = key;
    this.list.replaceChildren(...lines.map((line, i) => h("li", { class: i === 0 ? "wz-first" : "" }, line)));
    this.list.hidden = lines.length === 0;
  }
}

/** Overall progress, pairs, and how many views were offered, kept, and rejected (by reason). */
export class Progress {
  constructor() {
    this.bar = progressBar("overall_progress");
    this.percent = h("span", { class: "big-value", dataset: { field: "overall_fraction" } }, "–");
    this.enough = h("span", { class: "value", dataset: { field: "coverage_enough" } }, "–");
    this.pairs = h("span", { class: "value", dataset: { field: "pairs_fraction" } }, "–");
    this.offered = h("span", { class: "value", dataset: { field: "offered" } }, "–");
    this.accepted = h("span", { class: "value", dataset: { field: "accepted" } }, "–");
    this.rejected = h("ul", { class: "wz-rejected", dataset: { field: "rejected" } });
    const row = (label, value) => h("div", { class: "kv" }, h("span", { class: "label" }, label), value);
    this.el = h("section", { class: "panel", id: "wizard-progress" }, h("h2", {}, "Progress"),
      h("div", { class: "wz-progress-row" }, this.bar.el, this.percent),
      h("div", { class: "kvs" }, row("coverage", this.enough), row("camera pairs", this.pairs),
        row("views offered", this.offered), row("views kept", this.accepted)),
      h("h3", {}, "Rejected"), this.rejected);
  }

  update(snap) {
    const cov = snap.coverage || {};
    this.bar.set(cov.fraction, cov.enough);
    setText(this.percent, typeof cov.fraction === "number" ? `${Math.round(100 * cov.fraction)}%` : "–");
    setText(this.enough, cov.enough ? "enough: solve now" : "not enough yet");
    this.enough.dataset.level = cov.enough ? "ok" : "";
    setText(this.pairs, typeof cov.pairs_fraction === "number" ? `${Math.round(100 * cov.pairs_fraction)}%` : "–");
    const counts = cov.counts || {};
    setText(this.offered, int(counts.offered));
    setText(this.accepted, snap.mode === "check" ? `${int(snap.check_views)} (check)` : int(counts.accepted));
    const rejected = Object.entries(counts.rejected || {}).sort((a, b) => b[1] - a[1]);
    const key = JSON.stringify(rejected);
    if (key === this.rejected.dataset.key) return;
    this.rejected.dataset.key = key;
    this.rejected.replaceChildren(...(rejected.length
      ? rejected.map(([reason, n]) => h("li", { dataset: { reason } },
        h("span", {}, reason.replace(/_/g, " ")), h("span", { class: "value" }, String(n))))
      : [h("li", { class: "dim" }, "none")]));
  }
}

/** Solve / Solve anyway / Accept / Keep collecting / Cancel, enabled by the session's state. */
export class Actions {
  constructor(ctx, onSnap) {
    const b = (id, cls, label) => h("button", { class: `btn ${cls}`, id, type: "button" }, label);
    this.solve = b("wizard-solve", "btn-go", "Solve");
    this.anyway = b("wizard-solve-anyway", "btn-stop", "Solve anyway");
    this.accept = b("wizard-accept", "btn-go", "Accept");
    this.resume = b("wizard-resume", "btn-stop", "Keep collecting");
    this.cancel = b("wizard-cancel", "btn-rec", "Cancel");
    const run = (button, path, ask) => button.addEventListener("click", async () => {
      if (ask && !window.confirm(ask())) return;
      const snap = await post(button, ctx, path);
      onSnap(snap);
    });
    run(this.solve, "/api/calibration/session/solve");
    run(this.anyway, "/api/calibration/session/solve",
      () => "Coverage is not enough yet: the result may be poor. Solve with the views collected so far?");
    run(this.accept, "/api/calibration/session/accept");
    run(this.resume, "/api/calibration/session/resume");
    run(this.cancel, "/api/calibration/session/cancel",
      () => "Cancel this calibration session? Nothing is installed.");
    this.el = h("section", { class: "controls wz-actions", id: "wizard-actions" },
      this.solve, this.anyway, this.accept, this.resume, this.cancel);
  }

  update(snap) {
    const s = snap.state;
    const enough = Boolean(snap.coverage && snap.coverage.enough);
    const solving = snap.mode !== "check";
    const show = {
      solve: solving && s === "collecting",
      anyway: solving && s === "collecting" && !enough,
      accept: s === "solved",
      resume: s === "solved" || s === "failed",
      cancel: LIVE.has(s),
    };
    for (const [name, visible] of Object.entries(show)) {
      const button = this[name];
      button.hidden = !visible;
      if (!button.dataset.busy) button.disabled = name === "solve" ? !enough : s === "solving";
    }
    this.solve.title = enough ? "" : "coverage is not enough yet: keep collecting, or Solve anyway";
    this.el.hidden = !Object.values(show).some(Boolean);
  }
}

const mm = (x) => (typeof x === "number" ? `${x.toFixed(2)} mm` : "–");
const px = (x) => (typeof x === "number" ? `${x.toFixed(3)} px` : "–");
const deg = (x) => (typeof x === "number" ? `${x.toFixed(3)}°` : "–");

function table(id, columns, rows) {
  return h("table", { class: "cams-table", id },
    h("thead", {}, h("tr", {}, columns.map((c) => h("th", {}, c)))),
    h("tbody", {}, rows));
}

/** The solve's key figures, the check's verdict, or what was installed. */
export class Result {
  constructor() {
    this.body = h("div", { id: "wizard-result-body" });
    this.el = h("section", { class: "panel panel-wide", id: "wizard-result", hidden: true },
      h("h2", {}, "Result"), this.body);
    this.key = null;
  }

  update(snap) {
    const key = JSON.stringify([snap.state, snap.result, snap.check, snap.installed]);
    if (key === this.key) return;
    this.key = key;
    const parts = [];
    if (snap.installed) {
      const text = snap.installed === "intrinsics" ? "intrinsics saved" : `installed as ${snap.installed}`;
      parts.push(h("p", { class: "big-value wz-installed", dataset: { field: "installed", level: "ok" } }, text));
    }
    if (snap.state === "solving") parts.push(h("p", { class: "big-value", dataset: { field: "solving" } }, "solving…"));
    const r = snap.result;
    if (r && r.error) parts.push(h("p", { class: "wz-error", dataset: { field: "result_error" } }, r.error));
    else if (r) parts.push(...this._solve(r));
    if (snap.check) parts.push(...this._check(snap.check));
    this.body.replaceChildren(...parts);
    this.el.hidden = parts.length === 0;
    this.el.dataset.state = snap.state;
  }

  _solve(r) {
    const good = r.good && !(r.warnings || []).length;
    const out = [
      h("p", { class: "big-value", dataset: { field: "result_verdict", level: good ? "ok" : "warn" } },
        good ? "good calibration" : "solved, with warnings"),
      h("div", { class: "kvs wz-figures" },
        kv("RMS error", "result_rms", px(r.rms_px)),
        kv("board distance error (median)", "result_board_mm", mm(r.board_distance_median_mm)),
        kv("views used", "result_views", int(r.views)),
        kv("solve time", "result_solve_s", typeof r.solve_s === "number" ? `${num(r.solve_s, 1)} s` : "–")),
    ];
    const gt = r.ground_truth;
    const perCam = Object.entries(r.per_camera_rms_px || {}).map(([cam, v]) => {
      const g = (gt && gt.cameras && gt.cameras[cam]) || {};
      return h("tr", { dataset: { camera: cam } }, h("td", {}, cam),
        h("td", { dataset: { field: "rms" } }, px(v)),
        gt ? h("td", { dataset: { field: "gt_rotation" } }, deg(g.rotation_error_deg)) : null,
        gt ? h("td", { dataset: { field: "gt_translation" } }, mm(g.translation_error_mm)) : null);
    });
    const cols = gt ? ["camera", "RMS", "rotation error", "position error"] : ["camera", "RMS"];
    out.push(table("wizard-result-cameras", cols, perCam));
    if (gt) {
      out.push(h("h3", {}, "Against the simulator's ground truth"), h("div", { class: "kvs" },
        kv("rotation error (median)", "gt_rotation_median", deg(gt.median_rotation_error_deg)),
        kv("position error (median)", "gt_translation_median", mm(gt.median_translation_error_mm))));
    }
    if ((r.warnings || []).length) {
      out.push(h("h3", {}, "Warnings"),
        h("ul", { class: "wz-warnings", id: "wizard-warnings" }, r.warnings.map((w) => h("li", {}, w))));
    }
    return out;
  }

  _check(c) {
    const drifted = new Set(c.drifted || []);
    const rows = Object.entries(c.cameras || {}).map(([cam, x]) => h("tr",
      { dataset: { camera: cam, drifted: String(drifted.has(cam) || Boolean(x.drifted)),
        level: drifted.has(cam) || x.drifted ? "bad" : "" } },
      h("td", {}, cam), h("td", {}, px(x.rms_px)), h("td", {}, px(x.p95_px)), h("td", {}, deg(x.rotation_deg)),
      h("td", {}, mm(x.translation_mm)), h("td", {}, drifted.has(cam) || x.drifted ? "DRIFTED" : "ok")));
    return [
      h("p", { class: "big-value", dataset: { field: "check_verdict", level: drifted.size ? "bad" : "ok" } },
        c.verdict || "–"),
      table("wizard-check-cameras", ["camera", "RMS", "p95", "rotation", "position", ""], rows),
    ];
  }
}
