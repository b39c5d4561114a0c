// The calibration wizard page: start a session (mode, camera), follow it live (instructions, per-camera detection
// previews with coverage heat maps, the co-visibility graph, counts), solve, accept or keep collecting; the rig's
// calibrations with Restore. The session is read from GET /api/calibration/session twice a second while the
// page is visible, and at once after any calibration event; a running session is attached to, not restarted.

import { CalibrationsList } from "../calibrations.js";
import { h } from "../dom.js";
import { StreamControls } from "../recording.js";
import { Actions, Instructions, LIVE, Progress, Result, StartForm } from "../wizard.js";
import { CoVisibilityGraph, WizardTiles } from "../wizard-cameras.js";

const POLL_MS = 500;
const RETRY_MS = 2000;

function mount(container, ctx) {
  const stream = new StreamControls(ctx);
  const calibrations = new CalibrationsList(ctx);
  const head = new Instructions();
  const progress = new Progress();
  const result = new Result();
  const tiles = new WizardTiles(ctx.api);
  const graph = new CoVisibilityGraph();
  let snap = null;
  let timer = null;
  let stopped = false;
  let inFlight = false;
  let again = false;

  const show = (s) => {
    snap = s;
    container.dataset.session = s ? s.state : "none";
    start.el.hidden = Boolean(s && LIVE.has(s.state));
    session.hidden = !s;
    if (!s) {
      tiles.update(null);
      return;
    }
    head.update(s);
    actions.update(s);
    progress.update(s);
    result.update(s);
    tiles.update(s);
    graph.update(s);
    live.hidden = !LIVE.has(s.state); // a finished session shows its outcome, not stale previews
  };
  const onSnap = (s) => {
    if (s) show(s);
    poll(0);
  };
  const start = new StartForm(ctx, onSnap);
  const actions = new Actions(ctx, (s) => {
    onSnap(s);
    calibrations.refresh();
    ctx.store.refresh();
  });
  const live = h("div", { class: "wz-live" }, tiles.el, h("div", { class: "panels" }, progress.el, graph.el));
  const session = h("div", { class: "wz-session", id: "wizard-session", hidden: true },
    head.el, actions.el, result.el, live);
  container.append(stream.el, start.el, session, calibrations.el);

  async function read() {
    try {
      show(await ctx.api.get("/api/calibration/session"));
      return POLL_MS;
    } catch (e) {
      if (e.status === 404) {
        show(null); // no session since the daemon started
        return POLL_MS * 2;
      }
      return RETRY_MS;
    }
  }

  function poll(ms) {
    clearTimeout(timer);
    timer = null;
    if (stopped || document.hidden) return;
    timer = setTimeout(tick, ms);
  }

  async function tick() {
    timer = null;
    if (inFlight) {
      again = true; // asked again while a read is on its way: read once more right after it
      return;
    }
    inFlight = true;
    const next = await read();
    inFlight = false;
    // a finished session changes no more: slow down (events still bring a new one at once)
    const idle = !snap || !LIVE.has(snap.state);
    poll(again ? 0 : idle ? Math.max(next, POLL_MS * 4) : next);
    again = false;
  }

  const onStatus = (status) => {
    stream.update(status);
    start.update(status);
  };
  const offStatus = ctx.store.on("status", onStatus);
  const offEvent = ctx.store.on("event", (e) => {
    if (!e.kind || !e.kind.startsWith("calibration_")) return;
    if (e.kind !== "calibration_view") poll(0);
    if (e.kind === "calibration_installed") calibrations.refresh();
  });
  const onVisibility = () => poll(0);
  document.addEventListener("visibilitychange", onVisibility);
  if (ctx.store.status) onStatus(ctx.store.status);
  calibrations.refresh();
  poll(0);
  return () => {
    stopped = true;
    clearTimeout(timer);
    offStatus();
    offEvent();
    document.removeEventListener("visibilitychange", onVisibility);
    tiles.destroy();
  };
}

export const wizardPage = { id: "wizard", title: "Calibration", mount };
