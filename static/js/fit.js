// Step 3: fit a hull + packing model on the chosen segmentations, with live progress (ETA)
// and the training curve as it comes (the total loss the worker reports with each progress
// event), then the full curves of the fitted model.

import { api, el, schema } from './api.js';
import { buildParams } from './params.js';
import { fmt, linePlot } from './plots.js';
import { trackJob } from './progress.js';

let readParams = null;
let live = { steps: [], loss: [] };
let model = null;

/** Fill the two checklists with the segmentations that have succeeded. */
export function updateChoices(segmentations) {
  for (const kind of ['lowres', 'highres']) {
    const box = document.getElementById(`fit-${kind}`);
    const checked = new Set([...box.querySelectorAll('input:checked')].map((i) => i.value));
    const fresh = box.dataset.filled !== '1';
    const items = segmentations.filter((s) => s.kind === kind && s.status === 'succeeded');
    if (!items.length) continue;
    box.replaceChildren();
    for (const s of items) {
      const id = `fit-choice-${s.id}`;
      const input = el('input', { type: 'checkbox', id, value: s.id });
      input.checked = fresh || checked.has(s.id) || !box.dataset.known?.includes(s.id);
      const n = s.accepted_ids ? ` · ${s.accepted_ids.length} accepted` : '';
      box.append(el('div', { class: 'choice' }, input, el('label', { for: id, text: `${s.display_name || s.image_id} (${s.id}${n})` })));
    }
    box.dataset.filled = '1';
    box.dataset.known = items.map((s) => s.id).join(' ');
  }
}

function showCurve() {
  const plot = document.getElementById('curve-plot');
  const which = document.getElementById('curve-select').value || 'total';
  if (model && model.curves && model.curves[which]) {
    const c = model.curves[which];
    const xs = which === 'critic' && model.curves.critic_step ? c.index.map((i) => model.curves.critic_step.values[i] ?? i) : c.index;
    linePlot(plot, xs, c.values, { yLabel: which });
    plot.dataset.source = 'model';
  } else {
    linePlot(plot, live.steps, live.loss, { yLabel: 'total loss' });
    plot.dataset.source = 'live';
  }
}

function onProgress(p) {
  // "fit step 10/60, loss 0.1234" (worker/handlers/fit.py)
  const m = /step (\d+)\/(\d+)(?:, loss ([-+0-9.eE]+|nan|inf))?/.exec(p.message || '');
  if (m && m[3] !== undefined) {
    const step = Number(m[1]);
    if (!live.steps.length || step > live.steps[live.steps.length - 1]) {
      live.steps.push(step);
      live.loss.push(Number(m[3]));
      if (!model || !model.curves) showCurve();
    }
  }
}

const WARNING_SOURCES = { calibration: 'Packing calibration', fit: 'Hull fit', segmentation: 'High-resolution segmentation' };

/** Which of r_sphere / delta a warning is about (by its code), to mark the value itself. */
function concerns(w) {
  if (/^r_sphere/.test(w.code)) return 'r_sphere';
  if (/^(delta|gamma)_/.test(w.code)) return 'delta';
  return null;
}

/** The model's warnings in words (ModelPublic.warnings: code, message, source, numbers). */
function warningList(warnings) {
  return el('ul', { class: 'warnings', id: 'model-warnings' }, ...warnings.map((w) => el('li', {
    dataset: { code: w.code, source: w.source || '' },
    style: 'color: var(--warn)',
    text: `${WARNING_SOURCES[w.source] || 'Note'}: ${w.message}`,
  })));
}

function showSummary(m) {
  const dl = document.getElementById('model-summary');
  dl.replaceChildren();
  const warnings = m.warnings || [];
  const flagged = (what) => (warnings.some((w) => concerns(w) === what) ? ' (see the warning below)' : '');
  const rows = [
    ['Model', m.id],
    ['State', m.status],
    ['Sphere radius r_sphere', m.r_sphere_nm != null ? `${fmt(m.r_sphere_nm)} nm${flagged('r_sphere')}` : '–'],
    ['Closing magnitude delta', m.delta_nm != null ? `${fmt(m.delta_nm)} nm${flagged('delta')}` : '–'],
    ['Steps × batch', `${m.parameters.steps} × ${m.parameters.batch_size}`],
  ];
  for (const [k, v] of rows) dl.append(el('dt', { text: k }), el('dd', { text: v }));
  dl.dataset.warnings = String(warnings.length);
  if (warnings.length) {
    dl.append(el('dt', { text: warnings.length === 1 ? 'Warning' : `Warnings (${warnings.length})` }),
      el('dd', {}, warningList(warnings)));
  }
}

/** Follow model `m` (a ModelPublic) until its fit ends. */
export async function followModel(m, ctx) {
  model = null;
  live = { steps: [], loss: [] };
  const box = document.getElementById('fit-progress');
  box.hidden = false;
  box.dataset.modelId = m.id;
  document.getElementById('fit-model-h').textContent = `Model ${m.id}`;
  showSummary(m);
  showCurve();
  const job = await trackJob(m.job, {
    bar: document.getElementById('fit-bar'),
    text: document.getElementById('fit-text'),
    message: document.getElementById('fit-message'),
    onProgress,
  });
  ctx.jobsChanged();
  const done = await api(`/api/v1/models/${m.id}`);
  model = done;
  showSummary(done);
  const select = document.getElementById('curve-select');
  if (done.curves) {
    const names = Object.keys(done.curves).filter((k) => k !== 'critic_step');
    select.replaceChildren(...names.map((n) => el('option', { value: n, text: n === 'total' ? 'total loss' : n })));
    select.value = names.includes('total') ? 'total' : names[0];
  }
  showCurve();
  if (job.state === 'succeeded') ctx.modelReady(done);
  return done;
}

export async function initFit(ctx) {
  const props = await schema('ModelParameters');
  readParams = buildParams(document.getElementById('fit-params'), props, 'fit-param');
  document.getElementById('curve-select').addEventListener('change', showCurve);
  document.getElementById('fit-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const error = document.getElementById('fit-error');
    error.textContent = '';
    const ids = (kind) => [...document.querySelectorAll(`#fit-${kind} input:checked`)].map((i) => i.value);
    const body = { lowres_segmentation_ids: ids('lowres'), highres_segmentation_ids: ids('highres') };
    if (!body.lowres_segmentation_ids.length || !body.highres_segmentation_ids.length) {
      error.textContent = 'Choose at least one low-resolution and one high-resolution segmentation.';
      return;
    }
    try {
      body.parameters = readParams();
    } catch (e) {
      error.textContent = e.message;
      document.getElementById('fit-advanced').open = true;
      return;
    }
    const button = document.getElementById('fit-start');
    button.disabled = true;
    try {
      const m = await api('/api/v1/models', { method: 'POST', json: body });
      ctx.jobsChanged();
      followModel(m, ctx).finally(() => { button.disabled = false; });
    } catch (e) {
      error.textContent = e.message;
      button.disabled = false;
    }
  });
}
