// The labeling page: two clips played in sync, answers by button or key, next pair preloaded, undo.
import { button } from "./ui.js";
const $ = (id) => document.getElementById(id);
const csrf = document.querySelector('meta[name="csrf-token"]').content;
const root = $("labeler");
const UNDO_MS = Number(root.dataset.undoSeconds) * 1000;
const NAMES = { left: "Left", right: "Right", equal: "Equal", skip: "Can't tell" };
const KEYS = {
  ArrowLeft: "left", ArrowRight: "right", ArrowUp: "equal", "=": "equal",
  s: "skip", S: "skip", ArrowDown: "skip",
};

let deck = []; // [{pair, left, right}] — deck[0] is on screen, deck[1] preloaded
let playing = true;
let speed = 1;
let busy = false;
let last = null; // {pairId, until}
let undoTimer = 0;
let emptyTimer = 0;
let briefed = sessionStorage.getItem("preflab.briefed") || ""; // the task last shown in full this session
let paused = false; // "done for now": no answers, no polling until Continue
let focused = true; // the window has the focus (blur / focus events)

async function api(method, url, body) {
  const opts = { method, headers: { "X-CSRFToken": csrf, Accept: "application/json" }, credentials: "same-origin" };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const resp = await fetch(url, opts);
  // A session that ended (logout elsewhere, expiry) sends the person to log in and back here.
  if (resp.status === 401) window.location.assign("/login?next=" + encodeURIComponent(location.pathname));
  const data = resp.status === 204 ? null : await resp.json().catch(() => null);
  return { status: resp.status, data };
}

function makeVideo(mp4, webm, label) {
  const v = document.createElement("video");
  v.setAttribute("aria-label", label);
  v.muted = true;
  v.playsInline = true;
  v.preload = "auto";
  for (const [src, type] of [[mp4, 'video/mp4; codecs="avc1.42E01E"'], [webm, "video/webm"]]) {
    if (!src) continue;
    const s = document.createElement("source");
    s.src = src;
    s.type = type;
    v.appendChild(s);
  }
  v.load();
  return v;
}

function makeCard(pair) {
  const card = { pair, left: makeVideo(pair.left_url, pair.left_webm_url, "Left clip"),
    right: makeVideo(pair.right_url, pair.right_webm_url, "Right clip"),
    watched: pair.watch_first === false, seen: 0, lastT: 0 };
  $("preload").append(card.left, card.right);
  return card;
}

function current() { return deck[0]; }

async function fetchPair() {
  const exclude = deck.map((c) => c.pair.pair_id).join(",");
  const { status, data } = await api("GET", "/api/pairs/next" + (exclude ? "?exclude=" + encodeURIComponent(exclude) : ""));
  return status === 200 ? data : null;
}

async function fillDeck() {
  if (paused) return; // "Done for now" holds no pairs: none is fetched (and reserved) until Continue
  while (deck.length < 2) {
    const pair = await fetchPair();
    if (!pair) break;
    deck.push(makeCard(pair));
    if (deck.length === 1) { show(); refreshProgress(); } // the queue line counted before this pair came
  }
  if (deck.length === 0) showEmpty();
}

// No pair: say why (from the learner's schedule) and ask again when the server says it is worth it.
async function showEmpty() {
  if (paused) return;
  $("empty").hidden = false;
  $("clips").hidden = $("transport").hidden = $("answers").hidden = true;
  clearTimeout(emptyTimer);
  const { status, data } = await api("GET", "/api/queue/why");
  const ok = status === 200 && data;
  $("empty-why").textContent = ok ? data.message : "No pairs are waiting for you right now.";
  root.dataset.emptyReason = ok ? data.reason : "";
  showChecks(ok && data.checks ? data.checks : []);
  const wait = ok ? Math.min(30, Math.max(2, Number(data.retry_after_s) || 4)) : 4;
  emptyTimer = setTimeout(() => fillDeck(), wait * 1000);
}

// Failed check pairs: each one's clips with my answer and the expected one (the checks are final then).
function showChecks(checks) {
  $("checks").hidden = !checks.length;
  $("checks-list").replaceChildren(...checks.map((c, i) => {
    const li = document.createElement("li");
    const head = document.createElement("p");
    const right = c.you === c.expected;
    head.textContent = `Check ${i + 1}: you chose ${NAMES[c.you]}, expected ${NAMES[c.expected]}${right ? " ✓" : " ✗"}`;
    const clips = document.createElement("div");
    clips.className = "history-clips";
    for (const [url, webm, name] of [[c.left_url, c.left_webm_url, "Left"], [c.right_url, c.right_webm_url, "Right"]]) {
      const fig = document.createElement("figure");
      const v = makeVideo(url, webm, `${name} clip of check ${i + 1}`);
      v.controls = true;
      v.preload = "metadata";
      const cap = document.createElement("figcaption");
      cap.textContent = name;
      fig.append(v, cap);
      clips.append(fig);
    }
    li.append(head, clips);
    return li;
  }));
}

// The task in full before the first pair of a session (and whenever it changes), then one line above the clips.
function brief(pair) {
  const task = `${pair.env || ""}\n${pair.instruction || ""}`;
  $("task-env").textContent = pair.env || "";
  $("task-text").textContent = pair.instruction || "";
  $("task").hidden = !pair.instruction;
  if (!pair.instruction || task === briefed) return false;
  $("intro-title").textContent = `Task: ${pair.env}`;
  $("intro-text").textContent = pair.instruction;
  $("intro").hidden = false;
  $("task").hidden = true; // the same words are in the box
  $("clips").hidden = $("transport").hidden = $("answers").hidden = true;
  $("intro-start").focus();
  return true;
}

function startLabeling() {
  const card = current();
  if ($("intro").hidden || !card) return;
  briefed = `${card.pair.env || ""}\n${card.pair.instruction || ""}`;
  sessionStorage.setItem("preflab.briefed", briefed);
  $("intro").hidden = true;
  $("intro-start").blur();
  show();
}

function show() {
  const card = current();
  if (paused) return;
  $("empty").hidden = true;
  if (brief(card.pair)) return;
  $("clips").hidden = $("transport").hidden = $("answers").hidden = false;
  $("left-slot").replaceChildren(card.left);
  $("right-slot").replaceChildren(card.right);
  root.dataset.pairId = card.pair.pair_id;
  for (const v of [card.left, card.right]) {
    v.playbackRate = speed;
    v.currentTime = 0;
  }
  card.shownAt = null; // set at the first frame the person can see (tick), not behind the task box
  card.seen = 0;
  card.lastT = 0;
  setWatched(card, card.watched);
  if (playing) playBoth();
}

// Answers wait until both clips have played through once (a run setting): seconds played count, jumps
// (scrubbing) do not. The response time runs from the pair's first moment on screen, watching included.
function setWatched(card, yes) {
  card.watched = yes;
  root.classList.toggle("unwatched", !yes);
  for (const b of document.querySelectorAll("[data-choice]")) b.disabled = !yes;
  $("watch-hint").hidden = yes;
}

function videos() { const c = current(); return c ? [c.left, c.right] : []; }

function playBoth() {
  for (const v of videos()) v.play().catch(() => {});
}

function togglePlay() {
  playing = !playing;
  $("play-label").textContent = playing ? "Pause" : "Play";
  if (playing) playBoth(); else for (const v of videos()) v.pause();
}

function setSpeed(rate) {
  speed = rate;
  for (const v of videos()) v.playbackRate = rate;
  for (const b of document.querySelectorAll("[data-speed]")) b.classList.toggle("on", Number(b.dataset.speed) === rate);
}

function seekBoth(t) { for (const v of videos()) v.currentTime = t; }

// Whether the person can see the clips now: on screen (not behind the task box or the summary), the tab
// visible, the window focused. Only then do clips play and does playing count toward watch_first.
function onScreen() {
  return !$("clips").hidden && $("intro").hidden && $("summary").hidden && !paused
    && document.visibilityState === "visible" && focused;
}

// Left clip is the clock: the right one follows within a frame; both restart together at the end.
function tick() {
  const card = current();
  if (card && card.left.readyState >= 2 && !onScreen()) {
    card.lastT = card.left.currentTime; // time played out of sight is not watching
  } else if (card && card.left.readyState >= 2) {
    if (card.shownAt == null) card.shownAt = performance.now();
    const [a, b] = [card.left, card.right];
    const frame = 1 / (card.pair.fps || 30);
    const dur = Math.min(a.duration || 0, b.duration || a.duration || 0);
    const step = a.currentTime - card.lastT;
    if (!card.watched && step > 0 && step < 0.25) {
      card.seen += step;
      if (dur && card.seen >= dur - 2 * frame) setWatched(card, true);
    }
    card.lastT = a.currentTime;
    if (dur && (a.ended || b.ended || a.currentTime >= dur - frame / 2)) {
      seekBoth(0);
      if (playing) playBoth();
    } else if (Math.abs(b.currentTime - a.currentTime) > frame / 2 && b.readyState >= 2) {
      b.currentTime = a.currentTime;
    }
    if (playing && a.paused && !a.seeking) playBoth();
    if (dur) $("scrub").value = String(Math.round((a.currentTime / dur) * 1000));
    $("time").textContent = `${a.currentTime.toFixed(1)} / ${dur.toFixed(1)} s`;
  }
  requestAnimationFrame(tick);
}

async function answer(choice) {
  const card = current();
  if (!card || busy || paused) return;
  if (!card.watched) { say("Watch both clips to the end first.", false); return; }
  busy = true;
  root.classList.add("busy");
  const ms = Math.round(performance.now() - (card.shownAt ?? performance.now()));
  try {
    const { status, data } = await api("POST", `/api/pairs/${encodeURIComponent(card.pair.pair_id)}/label`, { choice, response_ms: ms });
    if (status === 201) {
      say(`Saved: ${NAMES[choice]}.`, true);
      last = { pairId: card.pair.pair_id, until: Date.now() + UNDO_MS };
    } else {
      say((data && data.error) || `Not saved (${status}).`, false);
    }
    if (status === 201 || status === 409 || status === 404) advance();
  } finally {
    busy = false;
    root.classList.remove("busy");
  }
}

function advance() {
  const done = deck.shift();
  if (done) done.left.remove(), done.right.remove();
  if (deck.length) show();
  fillDeck();
  refreshProgress();
  loadHistory();
}

async function undo() {
  if (!last || Date.now() > last.until || busy) return;
  busy = true;
  try {
    const { status, data } = await api("POST", `/api/pairs/${encodeURIComponent(last.pairId)}/undo`);
    if (status === 200) {
      const dropped = deck.splice(1); // keep the deck at two: the undone pair, then the one on screen
      for (const c of dropped) c.left.remove(), c.right.remove();
      const again = makeCard(data);
      again.watched = true; // seen before the answer that was taken back
      deck.unshift(again);
      show();
      say("Answer taken back — answer this pair again.", false);
      last = null;
      refreshProgress();
    } else {
      say((data && data.error) || "Could not undo.", false);
    }
  } finally {
    busy = false;
  }
}

// ----- my last answers (change one within the undo window) and "done for now" -----

async function loadHistory() {
  if (!$("history").open) return;
  const { status, data } = await api("GET", "/api/me/history?limit=10");
  if (status !== 200) return;
  $("history-list").replaceChildren(...data.answers.map((a) => {
    const li = document.createElement("li");
    const when = new Date(a.answered_at).toLocaleTimeString();
    const head = document.createElement("p");
    head.textContent = `${when}: you chose ${NAMES[a.choice]}` + (a.response_ms === null ? "" : ` after ${(a.response_ms / 1000).toFixed(1)} s`);
    const clips = document.createElement("div");
    clips.className = "history-clips";
    for (const [url, webm, name, side] of [[a.left_url, a.left_webm_url, "Left", "left"],
      [a.right_url, a.right_webm_url, "Right", "right"]]) {
      // "#t=0.1": the browser shows that frame, not a black box, until the clip is played
      const v = makeVideo(url && `${url}#t=0.1`, webm && `${webm}#t=0.1`, `${name} clip of your answer at ${when}`);
      v.controls = true;
      const fig = document.createElement("figure");
      const cap = document.createElement("figcaption");
      const mine = a.choice === side;
      cap.textContent = mine ? `${name} — your answer` : name;
      fig.classList.toggle("chosen", mine);
      fig.append(v, cap);
      clips.append(fig);
    }
    li.append(head, clips);
    if (a.can_change) li.append(button(`Change this answer`, () => changeAnswer(a.pair_id)));
    return li;
  }));
}


async function changeAnswer(pairId) {
  if (busy) return;
  busy = true;
  try {
    const { status, data } = await api("POST", `/api/pairs/${encodeURIComponent(pairId)}/undo`);
    if (status === 200) {
      const again = makeCard(data);
      again.watched = true;
      const dropped = deck.splice(1);
      for (const c of dropped) c.left.remove(), c.right.remove();
      deck.unshift(again);
      show();
      say("Answer taken back — answer this pair again.", false);
      last = null;
      refreshProgress();
      loadHistory();
      window.scrollTo(0, 0);
    } else {
      say((data && data.error) || "Could not change it.", false);
    }
  } finally {
    busy = false;
  }
}

async function doneForNow() {
  const { status, data } = await api("GET", "/api/me/history?limit=1");
  if (status !== 200) return;
  const t = data.today;
  const pace = t.median_response_ms === null ? "" : `, median ${(t.median_response_ms / 1000).toFixed(1)} s per label`;
  $("summary-text").textContent = `Today: ${t.labels_today} label${t.labels_today === 1 ? "" : "s"}${pace}. Thank you!`;
  paused = true;
  clearTimeout(emptyTimer);
  for (const v of videos()) v.pause();
  $("summary").hidden = false;
  say("", false);
  $("watch-hint").hidden = true;
  $("clips").hidden = $("transport").hidden = $("answers").hidden = $("empty").hidden = $("done").hidden = true;
  $("resume").focus();
}

function resume() {
  paused = false;
  $("summary").hidden = true;
  $("done").hidden = false;
  if (current()) show(); else fillDeck();
}

function say(text, canUndo) {
  $("status-text").textContent = text;
  $("undo").hidden = !canUndo;
  clearTimeout(undoTimer);
  if (canUndo) undoTimer = setTimeout(() => { $("undo").hidden = true; }, UNDO_MS);
}

async function refreshProgress() {
  const { status, data } = await api("GET", "/api/me/progress");
  if (status === 200) {
    const left = data.queue_left_more ? `${data.queue_left}+ pairs` : data.queue_left === 1 ? "1 pair" : `${data.queue_left} pairs`;
    $("progress").textContent = `Today: ${data.done_today} labeled · ${left} left in the queue`;
  }
}

document.addEventListener("keydown", (e) => {
  if (e.ctrlKey || e.metaKey || e.altKey) return;
  if (e.target instanceof HTMLInputElement && e.target.type !== "range") return;
  // A focused control keeps its own keys: ←/→ move the scrubber, Space/Enter press a focused button.
  if (e.target instanceof HTMLInputElement && e.target.type === "range" && (e.key === "ArrowLeft" || e.key === "ArrowRight")) return;
  if (e.target instanceof HTMLButtonElement && (e.key === " " || e.key === "Enter")) return;
  if (e.target instanceof HTMLVideoElement) return; // a history clip keeps its keys
  if (e.target.closest?.("summary") && (e.key === " " || e.key === "Enter")) return; // the history toggle
  if (paused) return;
  if (!$("intro").hidden) { // the task first: only Enter / Space (the focused button) go on
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); startLabeling(); }
    return;
  }
  let handled = true;
  if (KEYS[e.key]) answer(KEYS[e.key]);
  else if (e.key === " ") togglePlay();
  else if (e.key === "u" || e.key === "U") undo();
  else if (e.key === "1") setSpeed(0.5);
  else if (e.key === "2") setSpeed(1);
  else if (e.key === "3") setSpeed(2);
  else handled = false;
  if (handled) e.preventDefault();
});

for (const b of document.querySelectorAll("[data-choice]")) {
  b.addEventListener("click", (e) => {
    // After a mouse click the button would keep focus, and Enter would then answer the next, unseen pair.
    if (e.detail > 0) b.blur();
    answer(b.dataset.choice);
  });
}
for (const b of document.querySelectorAll("[data-speed]")) b.addEventListener("click", () => setSpeed(Number(b.dataset.speed)));
$("play").addEventListener("click", togglePlay);
$("intro-start").addEventListener("click", startLabeling);
$("done").addEventListener("click", doneForNow);
$("resume").addEventListener("click", resume);
$("history").addEventListener("toggle", loadHistory);
// After a click the toggle would keep the focus; the page's keys must go on working.
$("history").querySelector("summary").addEventListener("click", (e) => { if (e.detail > 0) setTimeout(() => e.target.blur()); });
window.addEventListener("blur", () => { focused = false; });
window.addEventListener("focus", () => { focused = true; });
// Leaving the page gives my pairs back at once, not after the lease (others need not wait for them).
window.addEventListener("pagehide", () => {
  const form = new FormData();
  form.append("csrf_token", csrf);
  navigator.sendBeacon("/api/pairs/release", form);
});
window.addEventListener("pageshow", (e) => { if (e.persisted) window.location.reload(); }); // back from the cache: pairs were given back
$("undo").addEventListener("click", undo);
$("scrub").addEventListener("input", (e) => {
  const v = current() && current().left;
  if (v && v.duration) seekBoth((Number(e.target.value) / 1000) * v.duration);
});

refreshProgress();
fillDeck();
requestAnimationFrame(tick);
