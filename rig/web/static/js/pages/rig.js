// The rig page: streaming controls, every camera's tile, sync and trigger box, recording, calibration, alarms.

import { h } from "../dom.js";
import { AlarmsPanel, CalibrationPanel, SyncPanel } from "../panels.js";
import { RecordingPanel, StreamControls } from "../recording.js";
import { CameraTiles } from "../tiles.js";

function mount(container, ctx) {
  const controls = new StreamControls(ctx);
  const tiles = new CameraTiles(ctx.api);
  const sync = new SyncPanel();
  const recording = new RecordingPanel(ctx);
  const calibration = new CalibrationPanel();
  const alarms = new AlarmsPanel();
  container.append(
    controls.el,
    tiles.el,
    h("div", { class: "panels" }, recording.el, sync.el, calibration.el, alarms.el),
  );
  const update = (status) => {
    controls.update(status);
    tiles.update(status);
    sync.update(status);
    recording.update(status);
    calibration.update(status);
  };
  for (const e of ctx.store.events) alarms.add(e);
  const offStatus = ctx.store.on("status", update);
  const offEvent = ctx.store.on("event", (e) => alarms.add(e));
  if (ctx.store.status) update(ctx.store.status);
  return () => {
    offStatus();
    offEvent();
    tiles.destroy();
  };
}

export const rigPage = { id: "rig", title: "Rig", mount };
