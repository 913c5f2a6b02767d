// Dashboard: the selected campaign's panel (progress, pace, ETA, agreement, annotators) and the pairs-file upload.
const $ = (id) => document.getElementById(id);
const pct = (x) => (x === null || x === undefined ? "—" : `${Math.round(x * 100)} %`);

function duration(s) {
  if (s === null) return "— (no labels in the last hour)";
  if (s === 0) return "done";
  if (s < 60) return "< 1 min";
  const h = Math.floor(s / 3600), m = Math.round((s % 3600) / 60);
  return h ? `${h} h ${m} min` : `${m} min`;
}

function stat(label, value, title) {
  const div = document.createElement("div");
  const dt = document.createElement("dt"), dd = document.createElement("dd");
  dt.textContent = label;
  dd.textContent = value;
  if (title) div.title = title;
  div.append(dt, dd);
  return div;
}

function cell(text) { const td = document.createElement("td"); td.textContent = text; return td; }

// Draws the panel of campaign ``runId`` (or hides it for a run that is not a campaign).
export async function showCampaign(api, runId, isCampaign) {
  const panel = $("campaign-panel");
  panel.hidden = !isCampaign;
  if (!isCampaign) return;
  const { status, data: c } = await api("GET", `/api/runs/${encodeURIComponent(runId)}/campaign`);
  if (status !== 200) return;
  $("campaign-run").textContent = `${c.run_id}${c.importing ? " (importing…)" : ""}`;
  $("campaign-stats").replaceChildren(
    stat("Pairs", c.pairs.toLocaleString()),
    stat("With a label", c.labeled.toLocaleString()),
    stat(`With k = ${c.k} labels`, c.with_k.toLocaleString(), "Done: as many labels as the campaign asks"),
    stat("Left", c.left.toLocaleString(), `${c.labels_left} labels still wanted; ${c.ready} pairs rendered and waiting`),
    stat("Labels / hour", c.labels_per_hour === null ? "—" : c.labels_per_hour, `${c.labels_last_hour} in the last hour`),
    stat("ETA", duration(c.eta_s), "Labels still wanted at the last hour's pace"),
    stat("Per-pair agreement", pct(c.mean_agreement),
      `Mean share of a pair's votes that chose its majority, over ${c.pairs_with_2_votes} pairs with 2+ votes; ${c.unanimous} unanimous`),
    stat("κ", c.kappa === null ? "—" : c.kappa.toFixed(2), `Chance-corrected; pairwise agreement ${pct(c.pairwise_agreement)}`),
  );
  $("campaign-annotators").tBodies[0].replaceChildren(...c.annotators.map((a) => {
    const tr = document.createElement("tr");
    tr.append(cell(a.annotator + (a.excluded ? " (excluded)" : "")), cell(a.labels),
      cell(a.gold_answered ? `${pct(a.gold_accuracy)} (${a.gold_right}/${a.gold_answered})` : "—"),
      cell(pct(a.left_rate)), cell(a.qualification || "—"));
    return tr;
  }));
}

// The upload form: a pairs file becomes a campaign, or its first bad line is shown.
export function wireUpload(api, done) {
  $("campaign-upload").addEventListener("submit", async (e) => {
    e.preventDefault();
    $("campaign-upload-status").textContent = "Checking every line and importing…";
    const { status, data } = await api("POST", "/api/campaigns", new FormData(e.target), true);
    $("campaign-upload-status").textContent = status === 201
      ? `Campaign ${data.run_id}: ${data.pairs_added} pairs added (${data.pairs_present} there already) from ${data.lines} lines.`
      : (data ? data.error : `HTTP ${status}`);
    if (status === 201) done(data.run_id);
  });
}
