// Line charts for the dashboard, drawn by uPlot (static/vendor/uplot-1.6.32, MIT): axis titles with units,
// a legend that reads the values under the cursor, points so a one-point series shows.
import uPlot from "./vendor/uplot-1.6.32/uPlot.esm.js";

const charts = new Map(); // element -> {plot, key}

// `el` (a div) shows y against x: `axes` = {x: "env steps", y: "return (true reward)"}; `yRange` fixed, or
// null to follow the data. Null / non-finite y values are left out; points are sorted by x.
export function lineChart(el, xs, ys, axes, yRange = null) {
  const pts = xs.map((x, i) => [x, ys[i]]).filter(([x, y]) => Number.isFinite(x) && y !== null && Number.isFinite(y))
    .sort((a, b) => a[0] - b[0]);
  const data = [pts.map((p) => p[0]), pts.map((p) => p[1])];
  const key = `${axes.x}|${axes.y}|${yRange}`;
  const old = charts.get(el);
  if (old && old.key === key) { old.plot.setData(data); setEmpty(el, !pts.length); return; }
  if (old) old.plot.destroy();
  const opts = {
    width: Math.max(280, el.clientWidth || 480), height: 240,
    scales: { x: { time: false }, y: yRange ? { range: yRange } : {} },
    axes: [{ label: axes.x, size: 40 }, { label: axes.y, size: 56 }],
    series: [{ label: axes.x }, { label: axes.y, stroke: "#2563eb", width: 2, points: { show: true, size: 5 } }],
    legend: { live: true },
  };
  charts.set(el, { plot: new uPlot(opts, data, el), key });
  setEmpty(el, !pts.length);
}

function setEmpty(el, empty) { el.dataset.empty = empty ? "yes" : ""; }
