// One pair for researchers: its clips with the model's per-step reward under each (static/strips.js).
import { mountPair } from "./strips.js";
const page = document.getElementById("pair-page");
const view = document.getElementById("pair-view");

const resp = await fetch(`/api/review/pairs/${encodeURIComponent(page.dataset.pairId)}`, { credentials: "same-origin",
  headers: { Accept: "application/json" } });
if (resp.status === 401) window.location.assign("/login?next=" + encodeURIComponent(location.pathname));
const data = await resp.json().catch(() => null);
if (resp.status === 200) mountPair(view, data);
else view.textContent = (data && data.error) || `Could not load the pair (${resp.status}).`;
