// StereoTwin page: plain ES modules, no build step (docs/page.md).
//
//   js/api.js       fetch with the optional bearer token, problem+json errors, blobs
//   js/progress.js  job progress from server-sent events (EventSource, or fetch() with a token)
//   js/upload.js    1. probe + upload + segment
//   js/review.js    2. particle review (include / exclude)
//   js/fit.js       3. model fit with live progress and training curves
//   js/results.js   4. twin sets: histograms, figures, downloads, 3D viewer (js/viewer.js)
//   js/jobs.js      the jobs list (cancel, retry)

import { api, askToken, el, showAuthState } from './js/api.js';
import { followModel, initFit, updateChoices } from './js/fit.js';
import { initJobs, refreshJobs } from './js/jobs.js';
import { initResults, updateModels } from './js/results.js';
import { initReview, showSegmentation } from './js/review.js';
import { addImageCard, initUpload } from './js/upload.js';

let segmentations = [];

async function loadSegmentations() {
  const [segs, imgs] = await Promise.all([
    api('/api/v1/segmentations?limit=1000'),
    api('/api/v1/images?limit=1000'),
  ]);
  const names = new Map(imgs.data.map((i) => [i.id, i.display_name]));
  segmentations = segs.data.map((s) => ({ ...s, display_name: names.get(s.image_id) }));
  const select = document.getElementById('review-select');
  const keep = select.value;
  const done = segmentations.filter((s) => s.status === 'succeeded');
  if (done.length) {
    select.replaceChildren(el('option', { value: '', text: '(choose a segmentation)' }),
      ...done.map((s) => el('option', { value: s.id, text: `${s.display_name} · ${s.kind} · ${s.id}` })));
    if (done.some((s) => s.id === keep)) select.value = keep;
  }
  updateChoices(segmentations);
  return { segs: segmentations, imgs: imgs.data };
}

async function loadModels(selectId) {
  const models = await api('/api/v1/models?limit=1000');
  updateModels(models.data, selectId);
  return models.data;
}

async function review(segId) {
  const select = document.getElementById('review-select');
  if (![...select.options].some((o) => o.value === segId)) await loadSegmentations();
  select.value = segId;
  await showSegmentation(segId, { onChange: () => loadSegmentations() });
}

const ctx = {
  review: async (segId) => {
    await review(segId);
    document.getElementById('review').scrollIntoView({ behavior: 'smooth' });
  },
  async segmentationChanged(segId) {
    const { segs } = await loadSegmentations();
    refreshJobs();
    // show the first finished low-resolution segmentation at once
    const seg = segs.find((s) => s.id === segId);
    if (seg && seg.status === 'succeeded' && seg.kind === 'lowres' && !document.getElementById('review-select').value) {
      await review(segId);
    }
  },
  jobsChanged: () => refreshJobs(),
  async modelReady(model) {
    await loadModels(model.id);
  },
};

async function main() {
  showAuthState();
  document.getElementById('auth-change').addEventListener('click', () => askToken('Enter the access token of this service.'));
  initUpload(ctx);
  initReview();
  document.getElementById('review-select').addEventListener('change', (ev) => review(ev.target.value));
  await Promise.all([initFit(ctx), initResults(ctx)]);
  await initJobs();
  // what this service already holds: images with their latest segmentation, models
  const { segs, imgs } = await loadSegmentations();
  for (const image of [...imgs].reverse()) {
    const latest = segs.filter((s) => s.image_id === image.id).sort((a, b) => a.created_at.localeCompare(b.created_at)).pop();
    addImageCard(image, latest ? await api(`/api/v1/segmentations/${latest.id}`) : null, ctx);
  }
  const models = await loadModels();
  const running = models.find((m) => m.status === 'queued' || m.status === 'running');
  if (running) followModel(running, ctx);
  document.body.dataset.ready = '1';
}

main().catch((e) => {
  const p = el('p', { class: 'error', role: 'alert', text: `The page could not start: ${e.message}` });
  document.getElementById('main').prepend(p);
  document.body.dataset.ready = 'error';
});
