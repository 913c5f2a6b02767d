// The research view's pair player: both clips in the learner's order, played in sync (the left clip is the
// clock), under each the model's per-step reward (ensemble mean, a ±1 std band; the model's own scale) and
// the simulator's true per-step reward on a scale of its own, with a cursor that follows the shared playhead;
// beside them the model's P(left ≻ right) and every answer, mapped to what its person was shown.
const SVG = "http://www.w3.org/2000/svg";
const W = 600; // viewBox width; the strip is stretched to its column
const H = 56;
const PAD = 3;

function el(tag, attrs = {}, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  return node;
}

function html(tag, cls, text) {
  const node = document.createElement(tag);
  if (cls) node.className = cls;
  if (text !== undefined) node.textContent = text;
  return node;
}

const fmt = (p) => (p === null || p === undefined ? "–" : p.toFixed(2));
const NAMES = { left: "Left", right: "Right", equal: "Equal", skip: "Can't tell" };

// One strip: `series` = [{values, band?, cls}], all on the range `lo..hi`; returns {svg, cursor}.
function strip(series, lo, hi, title) {
  const n = Math.max(1, series[0].values.length);
  const x = (i) => ((i + 0.5) / n) * W;
  const y = (v) => PAD + (1 - (v - lo) / (hi - lo || 1)) * (H - 2 * PAD);
  const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, preserveAspectRatio: "none", class: "strip", role: "img",
    "aria-label": title });
  svg.append(el("title", {}, title));
  if (lo < 0 && hi > 0) svg.append(el("line", { x1: 0, x2: W, y1: y(0), y2: y(0), class: "zero" }));
  for (const s of series) {
    if (s.band) {
      const up = s.values.map((v, i) => `${x(i)},${y(v + s.band[i])}`);
      const down = s.values.map((v, i) => `${x(i)},${y(v - s.band[i])}`).reverse();
      svg.append(el("polygon", { points: [...up, ...down].join(" "), class: `band ${s.cls}` }));
    }
    svg.append(el("polyline", { points: s.values.map((v, i) => `${x(i)},${y(v)}`).join(" "), class: `line ${s.cls}` }));
  }
  const cursor = el("line", { x1: 0, x2: 0, y1: 0, y2: H, class: "cursor" });
  svg.append(cursor);
  return { svg, cursor };
}

function range(arrays) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const a of arrays) for (const v of a) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return [-1, 1];
  const pad = (hi - lo) * 0.05 || 0.05;
  return [lo - pad, hi + pad];
}

function makeVideo(url, label) {
  const v = document.createElement("video");
  v.muted = true;
  v.playsInline = true;
  v.preload = "auto";
  v.setAttribute("aria-label", label);
  if (url) v.src = url;
  return v;
}

// Per side: the learned strip (mean ± std, both sides on one scale) and the true one (its own scale).
function sideStrips(view, side) {
  const out = [];
  const b = view.belief;
  if (b) {
    const [lo, hi] = range(["left", "right"].flatMap((s) => [
      b[`${s}_mean`].map((m, i) => m + b[`${s}_std`][i]), b[`${s}_mean`].map((m, i) => m - b[`${s}_std`][i])]));
    const s = strip([{ values: b[`${side}_mean`], band: b[`${side}_std`], cls: "learned" }], lo, hi,
      `learned reward per step, ${side} clip`);
    out.push({ ...s, caption: `learned r̂ (ensemble mean ± std; ${lo.toFixed(2)} to ${hi.toFixed(2)})`, kind: "learned" });
  }
  if (view.true_reward) {
    const [lo, hi] = range([view.true_reward.left, view.true_reward.right]);
    const s = strip([{ values: view.true_reward[side], cls: "true" }], lo, hi, `true reward per step, ${side} clip`);
    out.push({ ...s, caption: `true r (simulator; ${lo.toFixed(2)} to ${hi.toFixed(2)})`, kind: "true" });
  }
  return out;
}

function answers(view) {
  const list = html("ul", "answers-list");
  for (const lab of view.labels) {
    const li = html("li");
    if (lab.excluded) li.classList.add("excluded");
    const shown = lab.swapped ? "saw the learner's right clip on their left" : "saw the clips in the learner's order";
    const mapped = lab.swapped && lab.pressed !== lab.choice ? ` (= learner's ${NAMES[lab.choice]})` : "";
    li.textContent = `${lab.annotator}: pressed ${NAMES[lab.pressed]}${mapped}; ${lab.source === "human" ? shown : "oracle, learner's order"}`
      + `; model P(their left ≻ their right) = ${fmt(lab.p_shown_left)}${lab.excluded ? " · excluded" : ""}`;
    li.dataset.labelId = lab.label_id;
    list.append(li);
  }
  if (!view.labels.length) list.append(html("li", "muted", "no answers yet"));
  return list;
}

// Mount the player for `view` (GET /api/review/pairs/<id>) into `root`; returns {destroy, videos}.
export function mountPair(root, view) {
  const n = view.segment_length;
  const fps = view.fps || 30;
  const clips = html("div", "clips research-clips");
  const players = [];
  const cursors = [];
  for (const side of ["left", "right"]) {
    const fig = html("figure", "clip");
    fig.dataset.side = side;
    fig.append(html("figcaption", "", `Learner's ${side}`));
    const frame = html("div", "frame");
    const v = makeVideo(view[`${side}_url`], `learner's ${side} clip`);
    frame.append(v);
    fig.append(frame);
    if (!view[`${side}_url`]) fig.append(html("p", "muted", "no clip rendered for this pair"));
    for (const s of sideStrips(view, side)) {
      s.svg.dataset.kind = s.kind;
      fig.append(s.svg, html("p", "strip-caption muted", s.caption));
      cursors.push(s);
    }
    players.push(v);
    clips.append(fig);
  }
  const b = view.belief;
  const head = html("p", "belief");
  head.textContent = b
    ? `Model (fit ${b.fit}, env step ${b.env_step.toLocaleString()}): P(left ≻ right) = ${fmt(b.p_left)} ± ${fmt(b.p_std)} across members`
    : "The reward model has not been fitted on this pair's run since it was asked.";
  if (view.gold_answer) head.textContent += ` · gold answer: ${view.gold_answer}`;
  if (!view.true_reward) head.textContent += " · no true reward stored";
  const transport = html("div", "transport");
  const play = html("button", "", "Pause");
  play.type = "button";
  const scrub = html("input");
  Object.assign(scrub, { type: "range", min: 0, max: 1000, value: 0 });
  scrub.setAttribute("aria-label", "Position in both clips");
  const time = html("span", "time", "0.0 s");
  transport.append(play, scrub, time);
  root.replaceChildren(head, clips, transport, answers(view));
  root.dataset.pairId = view.pair_id;

  let playing = true;
  let raf = 0;
  const [a, c] = players;
  const duration = () => Math.min(a.duration || n / fps, c.duration || a.duration || n / fps);
  play.addEventListener("click", () => {
    playing = !playing;
    play.textContent = playing ? "Pause" : "Play";
    for (const v of players) (playing ? v.play().catch(() => {}) : v.pause());
  });
  scrub.addEventListener("input", () => { for (const v of players) v.currentTime = (scrub.value / 1000) * duration(); });
  for (const v of players) v.addEventListener("loadeddata", () => playing && v.play().catch(() => {}));

  function tick() {
    const dur = duration();
    const t = a.currentTime || 0;
    const frame = 1 / fps;
    if (a.readyState >= 2 && dur && (a.ended || t >= dur - frame / 2)) {
      for (const v of players) v.currentTime = 0;
      if (playing) for (const v of players) v.play().catch(() => {});
    } else if (c.readyState >= 2 && Math.abs(c.currentTime - t) > frame / 2) {
      c.currentTime = t;
    }
    const step = Math.min(n - 1, Math.max(0, Math.floor(t * fps)));
    const x = Math.min(W, (t / (dur || 1)) * W);
    for (const s of cursors) {
      s.cursor.setAttribute("x1", x);
      s.cursor.setAttribute("x2", x);
      s.svg.dataset.step = String(step);
    }
    root.dataset.step = String(step);
    if (dur) scrub.value = String(Math.round((t / dur) * 1000));
    time.textContent = `${t.toFixed(1)} / ${dur.toFixed(1)} s · step ${step + 1} of ${n}`;
    raf = requestAnimationFrame(tick);
  }
  raf = requestAnimationFrame(tick);
  return {
    videos: players,
    destroy() { cancelAnimationFrame(raf); for (const v of players) { v.pause(); v.removeAttribute("src"); v.load(); } },
  };
}
