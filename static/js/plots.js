// Small SVG plots (no chart library): a line plot for training curves and bar histograms.

const NS = 'http://www.w3.org/2000/svg';

function svg(tag, attrs = {}, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

export function fmt(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return '–';
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return v.toExponential(2);
  return Number(v.toPrecision(4)).toString();
}

function extent(values) {
  let lo = Infinity; let hi = -Infinity;
  for (const v of values) if (Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi <= lo) { const d = Math.abs(lo) || 1; return [lo - 0.5 * d, hi + 0.5 * d]; }
  return [lo, hi];
}

/** A line plot of y against x, replacing the contents of `container`. */
export function linePlot(container, xs, ys, { xLabel = 'step', yLabel = '', width = 480, height = 200 } = {}) {
  const m = { l: 56, r: 12, t: 10, b: 34 };
  const root = svg('svg', { viewBox: `0 0 ${width} ${height}`, class: 'lineplot', 'data-points': String(xs.length) });
  const [x0, x1] = extent(xs);
  const [y0, y1] = extent(ys);
  const px = (x) => m.l + (x - x0) / (x1 - x0) * (width - m.l - m.r);
  const py = (y) => height - m.b - (y - y0) / (y1 - y0) * (height - m.t - m.b);
  root.append(svg('rect', { x: m.l, y: m.t, width: width - m.l - m.r, height: height - m.t - m.b, class: 'frame' }));
  for (const [y, anchor] of [[y0, 'end'], [y1, 'end']]) {
    root.append(svg('text', { x: m.l - 4, y: py(y) + 4, 'text-anchor': anchor, class: 'tick' }, fmt(y)));
  }
  root.append(svg('text', { x: m.l, y: height - m.b + 14, 'text-anchor': 'start', class: 'tick' }, fmt(x0)));
  root.append(svg('text', { x: width - m.r, y: height - m.b + 14, 'text-anchor': 'end', class: 'tick' }, fmt(x1)));
  root.append(svg('text', { x: (width + m.l) / 2, y: height - 4, 'text-anchor': 'middle', class: 'axis' }, xLabel));
  if (yLabel) root.append(svg('text', { x: 12, y: height / 2, transform: `rotate(-90 12 ${height / 2})`, 'text-anchor': 'middle', class: 'axis' }, yLabel));
  const pts = [];
  xs.forEach((x, i) => { if (Number.isFinite(ys[i])) pts.push(`${px(x).toFixed(1)},${py(ys[i]).toFixed(1)}`); });
  if (pts.length) root.append(svg('polyline', { points: pts.join(' '), class: 'line' }));
  if (pts.length === 1) {
    const [cx, cy] = pts[0].split(',');
    root.append(svg('circle', { cx, cy, r: 3, class: 'dot' }));
  }
  container.replaceChildren(root);
  return root;
}

export const SERIES_CLASS = { measured: 's-measured', 'hull model': 's-hull', 'packing model': 's-packing' };

/**
 * One histogram dict of the API ({label, unit, edges, series: {name: counts}, n, mean}) as an
 * SVG figure (densities, so that series of different sizes compare) with a data table.
 */
export function histogramFigure(key, h) {
  const width = 320; const height = 190;
  const m = { l: 10, r: 10, t: 8, b: 38 };
  const fig = document.createElement('figure');
  fig.className = 'histogram';
  fig.dataset.key = key;
  const unit = h.unit ? ` [${h.unit}]` : '';
  const title = `${h.label || key}${unit}`;
  const edges = h.edges;
  const x0 = edges[0]; const x1 = edges[edges.length - 1];
  const names = Object.keys(h.series || {});
  const dens = {};
  let ymax = 0;
  for (const name of names) {
    const c = h.series[name];
    const total = c.reduce((a, b) => a + b, 0);
    dens[name] = c.map((v, i) => (total > 0 ? v / (total * (edges[i + 1] - edges[i])) : 0));
    ymax = Math.max(ymax, ...dens[name]);
  }
  if (ymax <= 0) ymax = 1;
  const px = (x) => m.l + (x - x0) / ((x1 - x0) || 1) * (width - m.l - m.r);
  const py = (y) => height - m.b - y / ymax * (height - m.t - m.b);
  const root = svg('svg', { viewBox: `0 0 ${width} ${height}`, role: 'img', 'aria-label': `Histogram of ${title}` });
  root.append(svg('line', { x1: m.l, x2: width - m.r, y1: height - m.b, y2: height - m.b, class: 'baseline' }));
  for (const name of names) {
    const g = svg('g', { class: `series ${SERIES_CLASS[name] || 's-other'}`, 'data-series': name });
    dens[name].forEach((d, i) => {
      if (d <= 0) return;
      const x = px(edges[i]); const w = Math.max(0.5, px(edges[i + 1]) - x);
      const rect = svg('rect', { x, y: py(d), width: w, height: height - m.b - py(d) });
      rect.append(svg('title', {}, `${name}: ${h.series[name][i]} in [${fmt(edges[i])}, ${fmt(edges[i + 1])})`));
      g.append(rect);
    });
    root.append(g);
  }
  root.append(svg('text', { x: m.l, y: height - m.b + 14, class: 'tick' }, fmt(x0)));
  root.append(svg('text', { x: width - m.r, y: height - m.b + 14, 'text-anchor': 'end', class: 'tick' }, fmt(x1)));
  root.append(svg('text', { x: width / 2, y: height - 6, 'text-anchor': 'middle', class: 'axis' }, title));
  const cap = document.createElement('figcaption');
  const legend = document.createElement('ul');
  legend.className = 'legend';
  for (const name of names) {
    const li = document.createElement('li');
    li.className = SERIES_CLASS[name] || 's-other';
    const n = h.n ? h.n[name] : undefined;
    const mean = h.mean ? h.mean[name] : undefined;
    li.textContent = `${name} (n = ${n ?? '?'}, mean ${fmt(mean)}${h.unit ? ` ${h.unit}` : ''})`;
    legend.append(li);
  }
  cap.append(legend);
  // the numbers behind the bars, folded away
  const details = document.createElement('details');
  const summary = document.createElement('summary');
  summary.textContent = 'Data';
  const table = document.createElement('table');
  table.className = 'histogram-data';
  const head = table.createTHead().insertRow();
  for (const t of ['bin from', 'bin to', ...names]) {
    const th = document.createElement('th'); th.scope = 'col'; th.textContent = t; head.append(th);
  }
  const body = table.createTBody();
  for (let i = 0; i < edges.length - 1; i++) {
    const row = body.insertRow();
    for (const v of [fmt(edges[i]), fmt(edges[i + 1]), ...names.map((n) => String(h.series[n][i]))]) {
      row.insertCell().textContent = v;
    }
  }
  details.append(summary, table);
  fig.append(root, cap, details);
  return fig;
}
