// The jobs list: state, progress, message, attempts; cancel (queued or running) and retry
// (failed or cancelled). Refreshed every 2 s while the box is ticked and the tab is visible.

import { api, el } from './api.js';

const ACTIVE = new Set(['queued', 'running']);
let timer = null;
let busy = false;

export async function refreshJobs() {
  if (busy) return;
  busy = true;
  const error = document.getElementById('jobs-error');
  try {
    const page = await api('/api/v1/jobs?limit=100');
    const tbody = document.querySelector('#jobs-table tbody');
    const focused = document.activeElement?.dataset?.action ? `${document.activeElement.dataset.jobId}:${document.activeElement.dataset.action}` : null;
    tbody.replaceChildren(...page.data.map(row));
    if (focused) {
      const [id, action] = focused.split(':');
      tbody.querySelector(`button[data-job-id="${id}"][data-action="${action}"]`)?.focus();
    }
    error.textContent = '';
  } catch (e) {
    error.textContent = `Could not list the jobs: ${e.message}`;
  } finally {
    busy = false;
  }
}

function row(job) {
  const pct = Math.round(100 * (job.progress || 0));
  const bar = el('progress', { max: '1', value: String(job.progress || 0), 'aria-label': `progress of job ${job.id}` });
  const actions = el('td', { class: 'actions' });
  if (ACTIVE.has(job.state) && !job.cancel_requested) {
    actions.append(el('button', {
      type: 'button', class: 'secondary', text: 'Cancel', dataset: { jobId: job.id, action: 'cancel' },
      'aria-label': `Cancel job ${job.id}`, onclick: () => act(job.id, 'cancel'),
    }));
  }
  if (job.state === 'failed' || job.state === 'cancelled') {
    actions.append(el('button', {
      type: 'button', class: 'secondary', text: 'Retry', dataset: { jobId: job.id, action: 'retry' },
      'aria-label': `Retry job ${job.id}`, onclick: () => act(job.id, 'retry'),
    }));
  }
  const what = job.resource_id ? `${job.resource_type} ${job.resource_id}` : '';
  return el('tr', { dataset: { jobId: job.id, state: job.state } },
    el('td', {}, el('code', { text: job.id }), what ? el('div', { class: 'hint', text: what }) : null),
    el('td', { text: job.kind }),
    el('td', { class: `state state-${job.state}`, text: job.cancel_requested && ACTIVE.has(job.state) ? `${job.state} (cancelling)` : job.state }),
    el('td', { class: 'progress-cell' }, bar, el('span', { text: ` ${pct} %` })),
    el('td', { class: 'message', text: job.error ? `${job.message || ''} ${job.error}`.trim() : (job.message || '') }),
    el('td', { text: `${job.attempts} / ${job.max_attempts}` }),
    actions);
}

async function act(id, action) {
  const error = document.getElementById('jobs-error');
  try {
    await api(`/api/v1/jobs/${id}/${action}`, { method: 'POST' });
    error.textContent = '';
  } catch (e) {
    error.textContent = `${action === 'cancel' ? 'Cancel' : 'Retry'} of job ${id} failed: ${e.message}`;
  }
  await refreshJobs();
}

function schedule() {
  clearInterval(timer);
  timer = null;
  if (document.getElementById('jobs-auto').checked) {
    timer = setInterval(() => { if (document.visibilityState === 'visible') refreshJobs(); }, 2000);
  }
}

export function initJobs() {
  document.getElementById('jobs-refresh').addEventListener('click', refreshJobs);
  document.getElementById('jobs-auto').addEventListener('change', schedule);
  schedule();
  return refreshJobs();
}
