// The web app's pages, in navigation order: {id, title, mount(container, {store, api, notify}) -> unmount}.
// A new page (the calibration wizard) is a module beside this one, added to this list.

import { rigPage } from "./rig.js";
import { wizardPage } from "./wizard.js";

export const PAGES = [rigPage, wizardPage];
