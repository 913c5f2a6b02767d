// Review of a run's labels: one page of answers sorted on the server (disagreement, spread, ...), the pair
// of a row with the model's per-step reward under each clip (an oracle run's pair is rendered when opened),
// per row "make gold" / "exclude" (a person's answer, or an oracle run's), and the pseudo-label sample of
// the newest or an earlier kept fit (static/pseudo.js).
import { button } from "./ui.js";
import { mountPair } from "./strips.js";
import { mountPseudo } from "./pseudo.js";
const $ = (id) => document.getElementById(id);
const csrf = document.querySelector('meta[name="csrf-token"]').content;
const PER_PAGE = 25;
const NAMES = { left: "Left", right: "Right", equal: "Equal", skip: "Can't tell" };

let page = 1;
let total = 0;
let player = null;
let selected = null; // pair id shown below the table
let stopPseudo = null;
let pseudoRun = null;

async function api(method, url, body) {
  const headers = { "X-CSRFToken": csrf, Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const resp = await fetch(url, { method, headers, credentials: "same-origin",
    body: body === undefined ? undefined : JSON.stringify(body) });
  if (resp.status === 401) window.location.assign("/login?next=" + encodeURIComponent(location.pathname + location.search));
  return { status: resp.status, data: await resp.json().catch(() => null) };
}

const fmt = (x) => (x === null || x === undefined ? "–" : x.toFixed(2));
function cell(text, cls) { const td = document.createElement("td"); td.textContent = text; if (cls) td.className = cls; return td; }

function query() {
  const params = new URLSearchParams({ sort: $("sort").value, order: $("order").value, gold: $("gold").value,
    page: String(page), per_page: String(PER_PAGE) });
  if ($("annotator").value) params.set("annotator", $("annotator").value);
  return params;
}

async function load() {
  const run = $("run").value;
  if (!run) { $("review-summary").textContent = "No runs yet."; return; }
  const params = query();
  history.replaceState(null, "", `?run=${encodeURIComponent(run)}&${params}`);
  const t0 = performance.now();
  const { status, data } = await api("GET", `/api/review/${encodeURIComponent(run)}?${params}`);
  if (status !== 200) { $("review-status").textContent = (data && data.error) || `Could not load (${status}).`; return; }
  total = data.total;
  const pages = Math.max(1, Math.ceil(total / PER_PAGE));
  $("page").textContent = `page ${page} of ${pages}`;
  $("prev").disabled = page <= 1;
  $("next").disabled = page >= pages;
  $("review-summary").textContent = `${total.toLocaleString()} answers · beliefs of fit ${data.fit ?? "– (none yet)"}`
    + ` · ${Math.round(performance.now() - t0)} ms`;
  fillAnnotators(data.annotators);
  $("review-table").tBodies[0].replaceChildren(...data.rows.map((row) => rowOf(run, row)));
  if (!selected && data.rows.length) showPair(data.rows[0].pair_id);
  if (pseudoRun !== run) {
    if (stopPseudo) stopPseudo();
    pseudoRun = run;
    stopPseudo = mountPseudo($("pseudo-grid"), $("pseudo-summary"), run, api, showPseudo,
      { select: $("pseudo-fit"), note: $("pseudo-kept") });
  }
}

// A pseudo-label's pair in the player, with the student's strips (it has no answers: nobody is shown it).
function showPseudo(row) {
  selected = null;
  for (const tr of $("review-table").tBodies[0].rows) tr.classList.remove("selected");
  if (player) player.destroy();
  $("pair-title").textContent = `${row.pair_id} (pseudo-label: teacher ${row.teacher_choice}, simulator ${row.truth})`;
  player = mountPair($("pair-view"), { ...row, labels: [] });
  $("pair-title").scrollIntoView({ block: "start" });
}

function fillAnnotators(names) {
  const sel = $("annotator");
  const have = [...sel.options].map((o) => o.value);
  for (const n of names) if (!have.includes(n)) sel.add(new Option(n, n));
}

function rowOf(run, row) {
  const tr = document.createElement("tr");
  tr.dataset.labelId = row.label_id;
  tr.dataset.pairId = row.pair_id;
  if (row.pair_id === selected) tr.classList.add("selected");
  if (row.excluded) tr.classList.add("excluded");
  const pair = cell("");
  const link = document.createElement("a");
  link.href = `/research/pairs/${encodeURIComponent(row.pair_id)}`;
  link.textContent = row.pair_id.slice(-8);
  link.title = row.pair_id;
  pair.append(link);
  const actions = document.createElement("td");
  const gold = button(`Gold: ${row.choice}`, () => act(
    `/api/runs/${encodeURIComponent(run)}/gold`, { pair_id: row.pair_id, answer: row.choice },
    `Pair ${row.pair_id} is gold with answer ${row.choice}.`));
  gold.disabled = !["left", "right"].includes(row.choice) || !row.ready || Boolean(row.gold_answer);
  gold.title = row.ready ? "Make the pair gold with this answer (learner's order): it then checks every annotator"
    : "no clips rendered yet: Show renders them";
  const oracle = row.source === "oracle" && row.oracle_pair; // an oracle run's answer the researcher judges wrong
  const exclude = button(row.excluded ? "Excluded" : "Exclude", () => act(
    `/api/labels/${row.label_id}/exclude`, undefined, (d) => (d.answered_as_skip
      ? `Oracle answer ${row.label_id} excluded; the learner drops it (a skip): an oracle pair is never asked again.`
      : `Answer ${row.label_id} excluded; its pair is asked again and the learner is told.`)));
  exclude.disabled = row.excluded || !(row.source === "human" || oracle);
  exclude.title = row.source === "human" ? "Exclude this answer: its pair is asked again; the learner drops it"
    : oracle ? "Exclude this oracle answer: the learner drops it (as a skip); an oracle pair is never asked again"
      : "a mixed run's oracle audit never reaches the learner: nothing to exclude";
  const show = button("Show", () => showPair(row.pair_id));
  actions.append(show, gold, exclude);
  tr.append(pair, cell(row.annotator), cell(NAMES[row.pressed] + (row.swapped ? " (swapped)" : "")),
    cell(NAMES[row.choice]), cell(fmt(row.p_left)), cell(fmt(row.p_shown_left)),
    cell(fmt(row.disagreement), "num disagreement"), cell(fmt(row.p_std), "num"), cell(row.gold_answer || ""), actions);
  return tr;
}

async function act(url, body, ok) {
  const { status, data } = await api("POST", url, body ?? {});
  $("review-status").textContent = status < 300 ? (typeof ok === "function" ? ok(data) : ok)
    : (data && data.error) || `Refused (${status}).`;
  await load();
  if (selected) showPair(selected);
}

async function showPair(pairId) {
  selected = pairId;
  for (const tr of $("review-table").tBodies[0].rows) tr.classList.toggle("selected", tr.dataset.pairId === pairId);
  let { status, data } = await api("GET", `/api/review/pairs/${encodeURIComponent(pairId)}`);
  if (status !== 200) return;
  if (["imported", "failed", "pending", "rendering"].includes(data.render_status)) {
    data = await rendered(pairId, data);
    if (selected !== pairId) return; // another row was picked meanwhile
    if (data.render_status === "ready") await load(); // its row's Gold button can now be used
  }
  if (player) player.destroy();
  $("pair-title").textContent = pairId;
  player = mountPair($("pair-view"), data);
}

// An oracle run's pair has no clips (nobody was shown it): ask for them, then wait until they are made.
async function rendered(pairId, data) {
  const url = `/api/review/pairs/${encodeURIComponent(pairId)}`;
  if (data.render_status === "imported" || data.render_status === "failed") {
    const r = await api("POST", `${url}/render`, {});
    if (r.status !== 202) { $("review-status").textContent = (r.data && r.data.error) || `No clips (${r.status}).`; return data; }
  }
  if (player) { player.destroy(); player = null; }
  $("pair-title").textContent = pairId;
  $("pair-view").replaceChildren(Object.assign(document.createElement("p"), { className: "muted", textContent: "Rendering the clips…" }));
  for (let i = 0; i < 90 && selected === pairId; i++) {
    await new Promise((done) => setTimeout(done, 1000));
    const r = await api("GET", url);
    if (r.status === 200 && !["pending", "rendering"].includes(r.data.render_status)) return r.data;
  }
  return data;
}

for (const id of ["run", "sort", "order", "annotator", "gold"]) {
  $(id).addEventListener("change", () => { page = 1; if (id === "run") selected = null; load(); });
}
$("prev").addEventListener("click", () => { page = Math.max(1, page - 1); load(); });
$("next").addEventListener("click", () => { page += 1; load(); });
const start = new URLSearchParams(location.search);
for (const id of ["sort", "order", "gold"]) if (start.get(id)) $(id).value = start.get(id);
if (start.get("annotator")) { $("annotator").add(new Option(start.get("annotator"), start.get("annotator"))); $("annotator").value = start.get("annotator"); }
page = Math.max(1, Number(start.get("page")) || 1);
load();
