// The pseudo-labels of a run's self-training fit (GET /api/review/<run>/pseudo[?fit=N]): per pair both clips side
// by side, played together, the teacher's soft label and confidence, the student's final P and the simulator's
// own preference. A card whose teacher the simulator contradicts is red, says so, and comes first. Looked at
// again every 2 s while pairs are being rendered, else every 15 s (a later fit brings a new sample). A picker
// (a plain <select>: arrow keys, type-ahead) shows the newest fit's, following new fits, or an earlier kept one.
const fmt = (x) => (x === null || x === undefined ? "–" : x.toFixed(2));
const POLL_MS = 2000;
const IDLE_MS = 15000;

function html(tag, cls, text) {
  const node = document.createElement(tag);
  if (cls) node.className = cls;
  if (text !== undefined) node.textContent = text;
  return node;
}

function verdict(row) {
  if (row.agrees === false) return html("p", "verdict wrong", `✗ Teacher wrong: the simulator prefers the ${row.truth} clip`);
  if (row.agrees === true) return html("p", "verdict agrees", "✓ Simulator agrees");
  return html("p", "verdict tie", "= Simulator: a tie (equal true returns)");
}

// Both clips from the start, the left one the clock (as static/strips.js), until the left one ends.
function playBoth(videos, fps, btn) {
  const [a, b] = videos;
  for (const v of videos) { v.currentTime = 0; v.play().catch(() => {}); }
  btn.textContent = "Playing…";
  const tick = () => {
    if (a.ended || a.paused) { b.pause(); btn.textContent = "Play both"; return; }
    if (b.readyState >= 2 && Math.abs(b.currentTime - a.currentTime) > 1 / (2 * fps)) b.currentTime = a.currentTime;
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}

function card(row, onOpen) {
  const kind = row.agrees === false ? "wrong" : row.agrees === true ? "agrees" : "tie";
  const art = html("article", `pseudo-card ${kind}`);
  art.dataset.pairId = row.pair_id;
  art.dataset.agrees = String(row.agrees);
  art.dataset.render = row.render_status;
  art.append(verdict(row));
  const clips = html("div", "pseudo-clips");
  const videos = [];
  for (const side of ["left", "right"]) {
    const fig = html("figure", "clip");
    fig.dataset.side = side;
    fig.append(html("figcaption", "", side === "left" ? "Left" : "Right"));
    if (row[`${side}_url`]) {
      const v = document.createElement("video");
      Object.assign(v, { muted: true, playsInline: true, preload: "auto", src: row[`${side}_url`] });
      v.setAttribute("aria-label", `pseudo-label ${side} clip`);
      fig.append(v);
      videos.push(v);
    } else {
      fig.append(html("p", "muted pending", row.render_status === "failed" ? "clip failed to render" : "rendering…"));
    }
    const picks = html("p", "picks"); // one line under every clip, so both clips stay level
    if (row.teacher_choice === side) picks.append(html("span", "pick teacher", "teacher's pick"));
    if (row.truth === side) picks.append(html("span", "pick simulator", "simulator's pick"));
    fig.append(picks);
    clips.append(fig);
  }
  art.append(clips);
  const facts = html("p", "pseudo-facts");
  facts.textContent = `Teacher: ${row.teacher_choice}, P(left ≻ right) ${fmt(row.p_teacher)}, confidence ${fmt(row.confidence)}`
    + ` · Student: P(left ≻ right) ${fmt(row.p_student)} ± ${fmt(row.p_student_std)}`;
  art.append(facts);
  const actions = html("p", "pseudo-actions");
  const play = html("button", "", "Play both");
  play.type = "button";
  play.disabled = videos.length < 2;
  play.addEventListener("click", () => playBoth(videos, row.fps || 30, play));
  const open = html("button", "", "Open with strips");
  open.type = "button";
  open.disabled = videos.length < 2;
  open.addEventListener("click", () => onOpen(row));
  actions.append(play, open);
  art.append(actions);
  return art;
}

function summary(view) {
  if (!view.fit) return "No pseudo-labels yet: they come after the first fit of a method that pseudo-labels (pl, surf, fixmatch, ns, strapper).";
  const n = view.pairs.length;
  const newest = view.fits.length ? view.fits[0].fit : view.fit;
  return `Fit ${view.fit}${view.fit === newest ? "" : ` (an earlier fit; the newest is ${newest})`}`
    + ` (env step ${view.env_step.toLocaleString()}), round ${view.round}: ${n} of the`
    + ` ${view.kept.toLocaleString()} pseudo-labels the teacher kept (of ${view.candidates.toLocaleString()} unlabeled`
    + ` pairs) · the simulator disagrees with ${view.disagree}, agrees with ${view.agree}`
    + `${view.ties ? `, ties ${view.ties}` : ""} · ${view.rendered} of ${n} rendered`;
}

// The picker's options: the newest fit (followed as new fits come), then every kept fit, newest first.
function fillPicker(picker, view, chosen, notice) {
  const sig = JSON.stringify(view.fits);
  if (picker.select.dataset.fits !== sig) {
    picker.select.dataset.fits = sig;
    const newest = view.fits.length ? ` (fit ${view.fits[0].fit})` : "";
    picker.select.replaceChildren(new Option(`the newest fit${newest}`, ""), ...view.fits.map((f) => new Option(
      `fit ${f.fit} · env step ${f.env_step.toLocaleString()} · ${f.pairs} pairs, teacher wrong on ${f.disagree}`,
      String(f.fit))));
  }
  picker.select.value = chosen === null ? "" : String(chosen);
  picker.note.textContent = notice + (view.fits.length ? `${view.fits.length} kept: a run keeps the samples of its`
    + ` newest ${view.keep_fits} fits (older ones are pruned)` : "");
}

// Fill `grid` (and `summaryEl`) with `run`'s sample; `api(method, url)` as review.js's; `onOpen(row)` plays a
// pair with its strips; `picker` ({select, note}) chooses the fit. Returns a function that stops the polling.
export function mountPseudo(grid, summaryEl, run, api, onOpen, picker) {
  let timer = 0;
  let stopped = false;
  let fit = null;
  let chosen = null; // null: the newest fit, whichever it is
  let notice = ""; // why the picker went back to the newest fit
  const listening = new AbortController();
  picker.select.dataset.fits = "";
  picker.select.addEventListener("change", () => {
    chosen = picker.select.value ? Number(picker.select.value) : null;
    notice = "";
    clearTimeout(timer);
    load();
  }, { signal: listening.signal });
  async function load() {
    const asked = chosen;
    const query = asked === null ? "" : `?fit=${asked}`;
    const { status, data } = await api("GET", `/api/review/${encodeURIComponent(run)}/pseudo${query}`);
    if (stopped || asked !== chosen) return; // stopped, or another fit was picked meanwhile
    if (status === 404 && asked !== null) { // pruned since it was listed: back to the newest
      chosen = null;
      notice = `Fit ${asked}'s sample was pruned since; showing the newest. `;
      load();
      return;
    }
    if (status !== 200) { summaryEl.textContent = (data && data.error) || `Could not load (${status}).`; return; }
    fillPicker(picker, data, chosen, notice);
    summaryEl.textContent = summary(data);
    const have = new Map([...grid.children].map((c) => [c.dataset.pairId, c]));
    if (data.fit !== fit) { grid.replaceChildren(); have.clear(); fit = data.fit; }
    const cards = data.pairs.map((row) => {
      const old = have.get(row.pair_id);
      return old && old.dataset.render === row.render_status ? old : card(row, onOpen); // playing cards stay
    });
    grid.replaceChildren(...cards);
    grid.dataset.fit = String(data.fit ?? "");
    const rendering = data.pairs.some((r) => r.render_status === "pending" || r.render_status === "rendering");
    timer = setTimeout(load, rendering ? POLL_MS : IDLE_MS); // idle: a later fit's sample replaces this one
  }
  load();
  return () => { stopped = true; clearTimeout(timer); listening.abort(); };
}
