// Researcher dashboard: runs table and controls, live curves from Metric rows, pseudo-labels, agreement.
import { button } from "./ui.js";
import { lineChart } from "./charts.js";
import { showCampaign, wireUpload } from "./campaign.js";
const $ = (id) => document.getElementById(id);
const csrf = document.querySelector('meta[name="csrf-token"]').content;
const POLL_MS = 5000;

let selected = null; // run id whose curves are plotted
let selectedIsCampaign = false; // its panel is the campaign's (no learner, so no curves to speak of)
let points = []; // metric rows of the selected run
let lastMetric = 0;

async function api(method, url, body, raw) {
  const headers = { "X-CSRFToken": csrf, Accept: "application/json" };
  if (body !== undefined && !raw) headers["Content-Type"] = "application/json";
  const resp = await fetch(url, { method, headers, credentials: "same-origin", body: raw ? body : body === undefined ? undefined : JSON.stringify(body) });
  const data = await resp.json().catch(() => null);
  // A session that ended (logout elsewhere, expiry) sends the person to log in and back here.
  if (resp.status === 401) window.location.assign("/login?next=" + encodeURIComponent(location.pathname));
  return { status: resp.status, data };
}

function cell(text) { const td = document.createElement("td"); td.textContent = text; return td; }


async function loadRuns() {
  const { status, data } = await api("GET", "/api/runs");
  if (status !== 200) return;
  const body = $("runs").tBodies[0];
  body.replaceChildren(...data.map(runRow));
  const mine = data.find((r) => r.run_id === selected);
  if (mine && mine.campaign !== selectedIsCampaign) {
    selectedIsCampaign = mine.campaign;
    showCampaign(api, selected, selectedIsCampaign);
  }
  if (mine && instructionShown === null) {
    $("instruction").value = instructionShown = mine.instruction;
    $("watch-first").checked = mine.watch_first;
    $("gold-first").value = mine.gold_first;
    $("gold-pass").value = mine.gold_pass;
    $("gold-rate").value = +(mine.gold_rate * 100).toFixed(2);
    $("gold-margin").value = +(mine.gold_margin * 100).toFixed(2);
  }
  // Open on the run that is training (the newest of them), else the newest run.
  const running = data.find((r) => r.status === "running");
  if (!selected && data.length) selectRun((running || data[0]).run_id);
}

function runRow(run) {
  const tr = document.createElement("tr");
  if (run.run_id === selected) tr.classList.add("selected");
  const teacher = document.createElement("select");
  for (const t of ["human", "oracle", "mixed"]) teacher.add(new Option(t, t, false, t === run.teacher));
  teacher.addEventListener("change", () => act("PUT", `/api/runs/${run.run_id}/teacher`, { teacher: teacher.value }));
  const tdTeacher = document.createElement("td");
  tdTeacher.append(teacher);
  const status = cell(run.waiting_labels ? `${run.status} · waiting for ${run.waiting_labels} labels` : run.status);
  status.className = "run-" + run.status;
  if (run.error) {
    // A learner crash is shown in full, not only as a hover title.
    const details = document.createElement("details");
    const summary = document.createElement("summary");
    summary.textContent = "traceback";
    const pre = document.createElement("pre");
    pre.textContent = run.error;
    details.append(summary, pre);
    status.append(details);
  }
  const actions = document.createElement("td");
  const start = button("Start", () => act("POST", `/api/runs/${run.run_id}/start`));
  const stop = button("Stop", () => confirm(`Stop run ${run.run_id}? Its learner checkpoints and exits; Start resumes it.`)
    && act("POST", `/api/runs/${run.run_id}/stop`));
  start.disabled = !["created", "stopped", "failed"].includes(run.status); // what the server allows (runs.TRANSITIONS)
  stop.disabled = !["created", "running"].includes(run.status);
  const review = button("Review", () => location.assign(`/research/review?run=${encodeURIComponent(run.run_id)}`));
  review.title = "Its labels with what the reward model believes about each (disagreement, spread, per-step reward)";
  actions.append(start, stop, button("Plot", () => selectRun(run.run_id)), review);
  tr.append(cell(run.run_id), cell(run.env), cell(run.method), tdTeacher, status,
    cell(`${run.labels_used} / ${run.budget}` + (run.labels_withdrawn ? ` (${run.labels_withdrawn} withdrawn)` : "")),
    cell(run.env_steps.toLocaleString()), actions);
  return tr;
}

async function act(method, url, body) {
  const { status, data } = await api(method, url, body);
  $("run-status").textContent = status < 300 ? `Run ${data.run_id}: ${data.status}, teacher ${data.teacher}.` : data.error;
  loadRuns();
}

function selectRun(id) {
  selected = id;
  selectedIsCampaign = false; // until the runs table says (loadRuns below)
  $("campaign-panel").hidden = true;
  points = [];
  lastMetric = 0;
  $("plot-run").textContent = `(run ${id})`;
  $("export-link").href = `/export.jsonl?run=${encodeURIComponent(id)}`;
  $("export-human").href = `/export.jsonl?run=${encodeURIComponent(id)}&source=human`;
  $("instruction-form").hidden = false;
  $("instruction-run").textContent = id;
  instructionShown = null;
  loadRuns();
  refresh();
}

let instructionShown = null; // the selected run's instruction as last put in the box (not overwritten while typing)

// A line chart on a canvas: axes with min/max ticks, one series, no library (CSP allows none).
function barChart(canvas, edges, counts, threshold) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, P = 30;
  ctx.clearRect(0, 0, W, H);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#666";
  if (!counts || !counts.length) { ctx.fillText("no pseudo-label round yet", W / 2 - 60, H / 2); return; }
  const max = Math.max(...counts, 1), bw = (W - 2 * P) / counts.length;
  counts.forEach((c, i) => {
    const h = (c / max) * (H - 2 * P);
    ctx.fillStyle = edges[i] >= threshold ? "#16a34a" : "#9ca3af";
    ctx.fillRect(P + i * bw + 1, H - P - h, bw - 2, h);
  });
  ctx.fillStyle = "#666";
  ctx.fillText(String(edges[0]), P, H - P + 14);
  ctx.fillText(String(edges[edges.length - 1]), W - P - 16, H - P + 14);
}

async function refresh() {
  if (selected) {
    const { status, data } = await api("GET", `/api/runs/${encodeURIComponent(selected)}/metrics?after=${lastMetric}`);
    if (status === 200 && data.length) {
      points = points.concat(data);
      lastMetric = data[data.length - 1].id;
    }
    // Returns and success from the deterministic evaluations once there are any (as B-Pref reports them),
    // else from training episodes; feedback rows carry no return and are left out of those plots.
    const evals = points.filter((p) => p.kind === "eval");
    const curve = evals.length ? evals : points.filter((p) => p.kind !== "eval" && p.episode_return !== null);
    const of = (rows, k) => rows.map((p) => p[k]);
    const what = evals.length ? "Evaluation return (mean action)" : "Training-episode return";
    $("cap-return-steps").textContent = `${what} vs env steps`;
    $("cap-return-labels").textContent = `${what} vs labels`;
    $("cap-success").textContent = `${evals.length ? "Evaluation" : "Training-episode"} success rate vs env steps`;
    const ret = evals.length ? "eval return (true reward)" : "episode return (true reward)";
    lineChart($("plot-return-steps"), of(curve, "env_step"), of(curve, "episode_return"), { x: "env steps", y: ret });
    lineChart($("plot-return-labels"), of(curve, "labels_used"), of(curve, "episode_return"), { x: "labels", y: ret });
    lineChart($("plot-success"), of(curve, "env_step"), of(curve, "success"), { x: "env steps", y: "success rate" }, [0, 1]);
    const fits = points.filter((p) => p.kind !== "eval");
    lineChart($("plot-accuracy"), of(fits, "labels_used"), of(fits, "reward_accuracy"),
      { x: "labels", y: "held-out accuracy" }, [0, 1]);
    const pseudo = await api("GET", `/api/runs/${encodeURIComponent(selected)}/pseudo`);
    const round = pseudo.status === 200 && pseudo.data.length ? pseudo.data[pseudo.data.length - 1] : null;
    barChart($("plot-pseudo"), round ? round.histogram.edges : [], round ? round.histogram.counts : [], round ? round.threshold : 1);
    const right = round && round.accuracy !== null ? `, ${(100 * round.accuracy).toFixed(1)} % of them right` : "";
    $("pseudo-caption").textContent = round
      ? `Round ${round.round} (${round.labels_used} labels): ${round.n_passed} of ${round.n_candidates} unlabeled pairs kept at confidence ≥ ${round.threshold}${right}`
      : "Teacher confidence (no round yet)";
    showPseudoRounds(pseudo.status === 200 ? pseudo.data : []);
  }
  if (selected) showCampaign(api, selected, selectedIsCampaign);
  const agr = await api("GET", "/api/agreement" + (selected ? `?run=${encodeURIComponent(selected)}` : ""));
  if (agr.status === 200) showAgreement(agr.data);
}

const pct = (x) => (x === null ? "—" : `${Math.round(x * 100)} %`);

function showPseudoRounds(rounds) {
  $("pseudo-rounds").tBodies[0].replaceChildren(...rounds.slice().reverse().map((r) => {
    const tr = document.createElement("tr");
    tr.append(cell(r.round), cell(r.env_step === null ? "—" : r.env_step), cell(r.labels_used === null ? "—" : r.labels_used),
      cell(r.n_candidates), cell(r.n_passed), cell(pct(r.accuracy)));
    return tr;
  }));
}

function showAgreement(a) {
  $("agreement-summary").textContent = `${a.pairs_with_several_labels} pairs labeled by several people; ` +
    `pairwise agreement ${pct(a.pairwise_agreement)}, κ ${a.kappa === null ? "—" : a.kappa.toFixed(2)}.`;
  $("agreement").tBodies[0].replaceChildren(...a.annotators.map((r) => {
    const tr = document.createElement("tr");
    tr.append(cell(r.annotator), cell(r.labels), cell(pct(r.peer_agreement)),
      cell(`${pct(r.oracle_agreement)} (${r.oracle_checked})`),
      cell(r.median_response_ms === null ? "—" : `${(r.median_response_ms / 1000).toFixed(1)} s`),
      cell(pct(r.skip_rate)), cell(pct(r.left_rate)),
      cell(r.gold_answered ? `${pct(r.gold_accuracy)} (${r.gold_right}/${r.gold_answered})` : "—"),
      cell(r.excluded ? "excluded" : (r.qualification || "—")));
    const td = document.createElement("td");
    if (r.qualification === "failed" && selected) {
      td.append(button("Let in", async () => {
        const res = await api("POST", `/api/runs/${encodeURIComponent(selected)}/let-in/${encodeURIComponent(r.annotator)}`);
        $("run-status").textContent = res.status === 200
          ? `${r.annotator} may label this run; their later answers count.` : (res.data && res.data.error) || "Could not let them in.";
        refresh();
      }));
    }
    if ((r.qualification === "failed" || r.qualification === "passed") && selected) {
      td.append(button("Re-test", async () => {
        const res = await api("POST", `/api/runs/${encodeURIComponent(selected)}/retest/${encodeURIComponent(r.annotator)}`);
        $("run-status").textContent = res.status === 200
          ? `${r.annotator} gets ${res.data.fresh_checks} fresh check pairs; only those decide now.`
          : (res.data && res.data.error) || "Could not re-test them.";
        refresh();
      }));
    }
    if (r.excluded !== undefined) {
      const action = r.excluded ? "include" : "exclude";
      td.append(button(r.excluded ? "Let in again" : "Exclude", async () => {
        if (action === "exclude" && !confirm(`Exclude ${r.annotator}? Their labels stop reaching the learner.`)) return;
        const res = await api("POST", `/api/annotators/${encodeURIComponent(r.annotator)}/${action}`);
        $("run-status").textContent = res.status === 200
          ? (res.data.excluded ? `${r.annotator} excluded: ${res.data.labels_flagged} labels flagged, ${res.data.pairs_reopened} pairs back in the queue.` : `${r.annotator} may label again.`)
          : res.data.error;
        refresh();
      }));
    }
    tr.append(td);
    return tr;
  }));
}

$("instruction-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const { status, data } = await api("PUT", `/api/runs/${encodeURIComponent(selected)}/labeling`,
    { instruction: $("instruction").value, watch_first: $("watch-first").checked,
      gold_first: Number($("gold-first").value), gold_pass: Number($("gold-pass").value),
      gold_rate: Number($("gold-rate").value) / 100, gold_margin: Number($("gold-margin").value) / 100 });
  // A refusal is said next to the form, on the field it names (the server's message says how to fix it).
  const fields = { gold_first: "gold-first", gold_pass: "gold-pass", gold_rate: "gold-rate", gold_margin: "gold-margin",
    instruction: "instruction" };
  for (const id of Object.values(fields)) $(id).removeAttribute("aria-invalid");
  $("labeling-error").hidden = status < 300;
  if (status >= 300) {
    const msg = (data && data.error) || "Could not save these settings.";
    $("labeling-error").textContent = msg;
    const named = Object.keys(fields).find((k) => msg.startsWith(k)) || Object.keys(fields).find((k) => msg.includes(k));
    if (named) { $(fields[named]).setAttribute("aria-invalid", "true"); $(fields[named]).focus(); }
    return;
  }
  $("run-status").textContent = `Run ${data.run_id}: annotators now read "${data.instruction}".`;
  instructionShown = null;
  loadRuns();
});

$("new-run").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const { status, data } = await api("POST", "/api/runs", { env: f.get("env"), method: f.get("method"), teacher: f.get("teacher"), budget: Number(f.get("budget")) });
  // The new run is what the settings, plots and export now show: selected once it is started, so the
  // runs table is drawn once, from the started state (two loads in flight could land out of order).
  if (status === 201 && e.submitter && e.submitter.value === "start") {
    await api("POST", `/api/runs/${data.run_id}/start`).then(({ status: s, data: d }) => {
      $("run-status").textContent = s < 300 ? `Run ${d.run_id}: ${d.status}, teacher ${d.teacher}.` : d.error;
    }); // "Create and start": the run needs nothing more
    selectRun(data.run_id); // loads the runs table, now with the run started
  } else if (status === 201) {
    $("run-status").textContent = `Run ${data.run_id} created; press Start when ready.`;
    selectRun(data.run_id);
  } else {
    $("run-status").textContent = status === 201 ? `Run ${data.run_id} created; press Start when ready.` : data.error;
    loadRuns();
  }
});

$("import").addEventListener("submit", async (e) => {
  e.preventDefault();
  const file = new FormData(e.target).get("file");
  const { status, data } = await api("POST", "/import", await file.arrayBuffer(), true);
  $("data-status").textContent = status === 201
    ? `Imported ${data.pairs_added} pairs and ${data.labels_added} labels from ${data.lines} lines.`
    : [data ? data.error : `HTTP ${status}`, ...((data && data.errors) || []).map((x) => `line ${x.line}: ${x.message}`)].join("\n");
  loadRuns();
});

$("new-user").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const { status, data } = await api("POST", "/api/users", { name: f.get("name"), role: f.get("role") });
  $("data-status").textContent = status === 201 ? `Account ${data.name} (${data.role}) — password: ${data.password}` : data.error;
});

wireUpload(api, (runId) => selectRun(runId));

loadRuns();
refresh();
setInterval(() => { loadRuns(); refresh(); }, POLL_MS);
