// The web app's frame: top bar (rig name, state, connection), page navigation (#/<page id>), banner for
// messages. Pages are modules listed in pages/index.js; each gets the shared store and the API client.

import { api } from "./api.js";
import { setText } from "./dom.js";
import { PAGES } from "./pages/index.js";
import { Store } from "./store.js";

const store = new Store();
let bannerTimer = null;

/** Shows a message under the top bar ("error" messages stay until replaced or dismissed by a tap). */
function notify(message, level = "info") {
  const banner = document.getElementById("banner");
  banner.textContent = message;
  banner.dataset.level = level;
  banner.hidden = false;
  clearTimeout(bannerTimer);
  if (level !== "error") bannerTimer = setTimeout(() => (banner.hidden = true), 6000);
}

function frame() {
  const state = document.getElementById("state");
  const link = document.getElementById("link");
  const rigName = document.getElementById("rig-name");
  store.on("status", (s) => {
    setText(rigName, s.rig || "");
    setText(state, s.state);
    state.dataset.state = s.state;
    document.title = `rigcap: ${s.rig} (${s.state})`;
  });
  store.on("link", (ok) => {
    link.dataset.ok = String(ok);
    link.title = ok ? "connected to the daemon" : "the daemon does not answer";
    if (!ok) {
      state.dataset.state = "unknown";
      setText(state, "no daemon");
    }
  });
  document.getElementById("banner").addEventListener("click", (e) => (e.currentTarget.hidden = true));
}

function router() {
  const nav = document.getElementById("nav");
  const container = document.getElementById("page");
  const links = new Map();
  for (const page of PAGES) {
    const a = document.createElement("a");
    a.href = `#/${page.id}`;
    a.textContent = page.title;
    a.className = "nav-link";
    nav.append(a);
    links.set(page.id, a);
  }
  let unmount = null;
  const show = () => {
    const id = (window.location.hash.match(/^#\/([\w-]+)/) || [])[1] || PAGES[0].id;
    const page = PAGES.find((p) => p.id === id) || PAGES[0];
    for (const [pid, a] of links) a.classList.toggle("active", pid === page.id);
    if (unmount) unmount();
    container.replaceChildren();
    container.dataset.page = page.id;
    unmount = page.mount(container, { store, api, notify }) || null;
  };
  window.addEventListener("hashchange", show);
  show();
}

frame();
router();
store.start();
