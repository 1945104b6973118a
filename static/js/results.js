// Step 4: draw a twin set from a fitted model, then its histograms (with their data), the
// comparison figures, downloads (GLB, CSV, JSON) and the 3D viewer with a twin picker.

import { api, blobUrl, downloadLink, el, saveWithToken, schema } from './api.js';
import { buildParams } from './params.js';
import { fmt, histogramFigure } from './plots.js';
import { trackJob } from './progress.js';

let readParams = null;
let readScenario = null;
let twinset = null;
let descriptors = [];
let viewer = null; // the viewer module's handle, loaded on first use

const GROUP_TITLES = {
  projections: 'Projected outlines: measured vs hull model vs packing model',
  descriptors_3d: '3D descriptors of the twins',
};

export function updateModels(models, selectId) {
  const select = document.getElementById('twins-model');
  const keep = selectId || select.value;
  const ok = models.filter((m) => m.status === 'succeeded');
  if (!ok.length) return;
  select.replaceChildren(...ok.map((m) => el('option', {
    value: m.id,
    text: `${m.id} (${m.parameters.steps} steps, r_sphere ${fmt(m.r_sphere_nm)} nm, delta ${fmt(m.delta_nm)} nm`
      + `${(m.warnings || []).length ? `, ${m.warnings.length} warning${m.warnings.length > 1 ? 's' : ''}` : ''})`,
  })));
  if (ok.some((m) => m.id === keep)) select.value = keep;
  listTwinsets(select.value);
}

/** The finished twin sets of a model, to show their results again. */
async function listTwinsets(modelId) {
  const row = document.getElementById('twinsets-row');
  if (!modelId) { row.hidden = true; return; }
  try {
    const page = await api(`/api/v1/models/${modelId}/twinsets?limit=1000`);
    const done = page.data.filter((t) => t.status === 'succeeded');
    const select = document.getElementById('twinset-select');
    select.replaceChildren(...done.map((t) => el('option', {
      value: t.id, text: `${t.id} (${t.count} twins, seed ${t.seed}${t.scenario ? `, ${t.scenario.name}` : ''})`,
    })));
    row.hidden = done.length === 0;
  } catch (e) {
    row.hidden = true;
  }
}

/** Where the intervals come from, in words, and the statistics' own warnings (few samples, ...). */
function renderStatisticsNote(stats) {
  const box = document.getElementById('histograms-note');
  box.replaceChildren();
  if (!stats) {
    box.append(el('p', { class: 'hint', text: 'This twin set has no bootstrap statistics (drawn before they were recorded).' }));
    return;
  }
  const pct = `${Number((100 * (stats.level ?? 0.95)).toPrecision(3))} %`;
  box.append(el('p', {
    class: 'hint',
    text: `Intervals are ${pct} bootstrap intervals (B = ${stats.resamples}, seed ${stats.seed}): the 3D descriptors `
      + `resample the ${stats.n_twins} twins; the KS distances resample the ${stats.n_measured ?? 0} measured particles `
      + 'and the model projections. KS is the two-sample Kolmogorov-Smirnov distance of a model to the measured particles.',
  }));
  const warnings = stats.warnings || [];
  if (warnings.length) {
    box.append(el('details', { class: 'stat-warnings', dataset: { count: String(warnings.length) } },
      el('summary', { text: `${warnings.length} note${warnings.length > 1 ? 's' : ''} on these statistics` }),
      el('ul', {}, ...warnings.map((w) => el('li', { dataset: { code: w.code }, text: w.message })))));
  }
}

function renderHistograms(hist, stats) {
  const box = document.getElementById('histograms');
  box.replaceChildren();
  renderStatisticsNote(stats);
  const level = stats?.level ?? 0.95;
  // {projections: {key: hist}, descriptors_3d: {key: hist}}, or a flat {key: hist}
  const groups = Object.values(hist).every((v) => v && v.edges) ? { histograms: hist } : hist;
  for (const [group, hists] of Object.entries(groups)) {
    if (!hists || typeof hists !== 'object') continue;
    const section = el('section', { class: 'hist-group', dataset: { group } },
      el('h4', { text: GROUP_TITLES[group] || group }));
    const grid = el('div', { class: 'hist-grid' });
    for (const [key, h] of Object.entries(hists)) {
      if (!h || !h.edges) continue;
      const st = stats?.[group]?.[key] || null;
      let shown = h;
      // the 3D locations: from the histogram (newer sets) or from the summary's statistics
      if (group === 'descriptors_3d' && !h.location && st && st.mean) shown = { ...h, location: { 'packing model': st } };
      grid.append(histogramFigure(key, shown, { stats: st, level }));
    }
    section.append(grid);
    box.append(section);
  }
}

async function renderFigures(ts) {
  const box = document.getElementById('figures');
  box.replaceChildren();
  for (const name of ts.figures || []) {
    const path = `/api/v1/twinsets/${ts.id}/figures/${name}.png`;
    const img = el('img', { alt: `figure ${name}`, class: 'figure', dataset: { name } });
    const fig = el('figure', {}, img, el('figcaption', {}, `${name} `, downloadLink(path, '(PNG)', `${ts.id}-${name}.png`)));
    box.append(fig);
    blobUrl(path).then((u) => { img.src = u; }).catch((e) => { fig.append(el('p', { class: 'error', text: e.message })); });
  }
  if (!(ts.figures || []).length) box.append(el('p', { class: 'hint', text: 'This twin set has no figures.' }));
}

function renderDownloads(ts) {
  const base = `/api/v1/twinsets/${ts.id}`;
  const p = document.getElementById('downloads');
  p.replaceChildren('Download: ',
    downloadLink(`${base}/descriptors.csv`, 'descriptors (CSV)', `${ts.id}-descriptors.csv`), ' · ',
    downloadLink(`${base}/descriptors.json`, 'descriptors (JSON)', `${ts.id}-descriptors.json`), ' · ',
    downloadLink(`${base}/histograms.json`, 'histograms (JSON)', `${ts.id}-histograms.json`));
}

function showDescriptors(index) {
  const dl = document.getElementById('twin-descriptors');
  dl.replaceChildren();
  const rec = descriptors.find((d) => d.index === index);
  if (!rec) return;
  const labels = {
    volume_nm3: ['volume', 'nm³'], surface_area_nm2: ['surface area', 'nm²'], specific_surface_per_nm: ['specific surface', '1/nm'],
    sphericity: ['sphericity', ''], area_nm2: ['projected area', 'nm²'], circumference_nm: ['circumference', 'nm'],
    d_min_nm: ['minimum diameter', 'nm'], d_max_nm: ['maximum diameter', 'nm'], elongation: ['elongation', ''], seed: ['seed', ''],
  };
  for (const [k, [label, unit]] of Object.entries(labels)) {
    if (rec[k] === undefined) continue;
    dl.append(el('dt', { text: label }), el('dd', { text: `${k === 'seed' ? rec[k] : fmt(rec[k])}${unit ? ` ${unit}` : ''}` }));
  }
}

async function showTwin(index) {
  const status = document.getElementById('viewer-status');
  const picker = document.getElementById('twin-picker');
  picker.value = String(index);
  const path = `/api/v1/twinsets/${twinset.id}/twins/${index}.glb`;
  const glb = document.getElementById('twin-glb');
  glb.href = path;
  glb.setAttribute('download', `${twinset.id}-twin-${index}.glb`);
  showDescriptors(index);
  status.textContent = `Loading twin ${index}…`;
  try {
    if (!viewer) {
      const mod = await import('./viewer.js'); // three.js only loads when a twin is shown
      viewer = mod.createViewer(document.getElementById('viewer'));
    }
    const info = await viewer.show(path);
    const pos = descriptors.findIndex((d) => d.index === index) + 1;
    status.textContent = `Twin ${index} (${pos} of ${descriptors.length}): ${info.triangles} triangles, ${fmt(info.sizeNm)} nm across. Drag to rotate, scroll to zoom.`;
    status.dataset.shown = String(index);
  } catch (e) {
    status.textContent = `The 3D viewer could not show twin ${index}: ${e.message}`;
    status.dataset.error = e.message;
  }
}

/** The warnings of the twin set's model (r_sphere, delta, fit), in words, under the title. */
async function showModelWarnings(modelId, after) {
  document.getElementById('results-model-warnings')?.remove();
  let model;
  try {
    model = await api(`/api/v1/models/${modelId}`);
  } catch (e) {
    return;
  }
  const warnings = model.warnings || [];
  if (!warnings.length) return;
  const box = el('div', { id: 'results-model-warnings', class: 'warnings', dataset: { count: String(warnings.length) } },
    el('p', { text: `Model ${modelId}: r_sphere ${fmt(model.r_sphere_nm)} nm, delta ${fmt(model.delta_nm)} nm, with `
      + `${warnings.length === 1 ? 'a warning' : `${warnings.length} warnings`}:` }),
    el('ul', {}, ...warnings.map((w) => el('li', { dataset: { code: w.code }, style: 'color: var(--warn)', text: w.message }))));
  document.getElementById('results-model-warnings')?.remove(); // a later call may have come first
  after.after(box);
}

export async function showTwinset(id) {
  const ts = await api(`/api/v1/twinsets/${id}`);
  twinset = ts;
  const body = document.getElementById('results-body');
  body.hidden = false;
  body.dataset.twinsetId = ts.id;
  const title = document.getElementById('results-title');
  title.textContent = `Twin set ${ts.id} (${ts.count} twins from model ${ts.model_id})`;
  showModelWarnings(ts.model_id, title);
  renderDownloads(ts);
  const [hist, desc] = await Promise.all([
    api(`/api/v1/twinsets/${ts.id}/histograms.json`),
    api(`/api/v1/twinsets/${ts.id}/descriptors.json`),
  ]);
  descriptors = desc.data;
  renderHistograms(hist, ts.summary?.statistics || null);
  renderFigures(ts);
  const picker = document.getElementById('twin-picker');
  picker.replaceChildren(...descriptors.map((d) => el('option', { value: String(d.index), text: `twin ${d.index}` })));
  if (descriptors.length) await showTwin(descriptors[0].index);
}

export async function initResults(ctx) {
  const create = await schema('TwinSetCreate');
  const scenario = await schema('Scenario');
  const box = document.getElementById('twins-params');
  readParams = buildParams(box, create, 'twins-param', { skip: ['scenario'] });
  const sc = el('details', { class: 'scenario' }, el('summary', { text: 'What-if scenario (leave empty for the calibrated packing)' }));
  box.append(sc);
  readScenario = buildParams(sc, scenario, 'twins-scenario', { skip: ['name'] });

  const step = (d) => {
    if (!twinset || !descriptors.length) return;
    const picker = document.getElementById('twin-picker');
    const i = descriptors.findIndex((r) => String(r.index) === picker.value);
    const next = descriptors[(i + d + descriptors.length) % descriptors.length];
    showTwin(next.index);
  };
  document.getElementById('twin-prev').addEventListener('click', () => step(-1));
  document.getElementById('twin-next').addEventListener('click', () => step(1));
  document.getElementById('twin-picker').addEventListener('change', (ev) => showTwin(Number(ev.target.value)));
  document.getElementById('twin-glb').addEventListener('click', (ev) => saveWithToken(ev, ev.currentTarget));
  document.getElementById('twins-model').addEventListener('change', (ev) => listTwinsets(ev.target.value));
  document.getElementById('twinset-show').addEventListener('click', () => {
    const id = document.getElementById('twinset-select').value;
    if (id) showTwinset(id).catch((e) => { document.getElementById('twins-error').textContent = e.message; });
  });

  document.getElementById('twins-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const error = document.getElementById('twins-error');
    error.textContent = '';
    const modelId = document.getElementById('twins-model').value;
    if (!modelId) { error.textContent = 'Fit a model first (step 3).'; return; }
    let body;
    try {
      body = readParams();
      const s = readScenario();
      if (Object.keys(s).length) body.scenario = { name: 'scenario', ...s };
    } catch (e) {
      error.textContent = e.message;
      document.getElementById('twins-advanced').open = true;
      return;
    }
    const button = document.getElementById('twins-start');
    button.disabled = true;
    try {
      const ts = await api(`/api/v1/models/${modelId}/twinsets`, { method: 'POST', json: body });
      ctx.jobsChanged();
      await followTwinset(ts, ctx);
    } catch (e) {
      error.textContent = e.message;
    } finally {
      button.disabled = false;
    }
  });
}

export async function followTwinset(ts, ctx) {
  const box = document.getElementById('twins-progress');
  box.hidden = false;
  box.dataset.twinsetId = ts.id;
  const job = await trackJob(ts.job, {
    bar: document.getElementById('twins-bar'),
    text: document.getElementById('twins-text'),
    message: document.getElementById('twins-message'),
  });
  ctx.jobsChanged();
  listTwinsets(ts.model_id);
  if (job.state === 'succeeded') await showTwinset(ts.id);
  else document.getElementById('twins-error').textContent = `The twin set ${job.state}: ${job.error || ''}`;
}
