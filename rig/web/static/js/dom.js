// Small DOM and formatting helpers. Data from the daemon only ever goes in as text (never innerHTML).

/** h("div", {class: "x", dataset: {field: "fps"}, onclick: fn}, child, "text", ...) */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") el.className = value;
    else if (key === "dataset") Object.assign(el.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") el.addEventListener(key.slice(2), value);
    else if (value === true) el.setAttribute(key, "");
    else el.setAttribute(key, String(value));
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return el;
}

/** Sets an element's text only when it changed (no layout churn at 1 Hz). */
export function setText(el, text) {
  const s = String(text);
  if (el.textContent !== s) el.textContent = s;
}

/** A label/value row whose value element carries data-field=NAME (tests and pages find values by it). */
export function field(label, name, extra = {}) {
  const value = h("span", { class: "value", dataset: { field: name }, ...extra }, "–");
  return { row: h("div", { class: "kv" }, h("span", { class: "label" }, label), value), value };
}

/** A finished label/value row: kv("frames", "last_frames", "120", {level: "warn", cls: "path"}). */
export function kv(label, name, value, { level = "", cls = "" } = {}) {
  const span = h("span", { class: `value ${cls}`.trim(), dataset: { field: name, level } }, value);
  return h("div", { class: "kv" }, h("span", { class: "label" }, label), span);
}

export const num = (x, digits = 1) =>
  typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) : "–";

export const int = (x) => (typeof x === "number" && Number.isFinite(x) ? String(Math.round(x)) : "–");

export function duration(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "–";
  const whole = Math.floor(s);
  const m = Math.floor(whole / 60);
  const sec = whole % 60;
  const tenths = Math.floor((s - whole) * 10);
  return m > 0 ? `${m}:${String(sec).padStart(2, "0")}.${tenths}` : `${sec}.${tenths} s`;
}

export function age(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "–";
  if (s < 90) return `${Math.round(s)} s`;
  if (s < 90 * 60) return `${Math.round(s / 60)} min`;
  if (s < 36 * 3600) return `${(s / 3600).toFixed(1)} h`;
  return `${(s / 86400).toFixed(1)} days`;
}

export function bytes(n) {
  if (typeof n !== "number" || !Number.isFinite(n)) return "–";
  const units = ["B", "kB", "MB", "GB", "TB"];
  let i = 0;
  while (n >= 1000 && i < units.length - 1) {
    n /= 1000;
    i += 1;
  }
  return `${n.toFixed(i === 0 ? 0 : 1)} ${units[i]}`;
}

export function clock(epochSeconds) {
  const d = new Date(epochSeconds * 1000);
  return d.toLocaleTimeString([], { hour12: false });
}
