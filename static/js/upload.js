// Step 1: choose or drop files, probe them (pixel size shown, editable), upload, segment.

import { api, blobUrl, el } from './api.js';
import { trackJob } from './progress.js';

const KIND_LABEL = { lowres: 'low-resolution', highres: 'high-resolution' };

function showError(text) {
  const box = document.getElementById('upload-errors');
  box.append(el('p', { class: 'error', text }));
}

/** Probe a file (nothing stored) and show it for confirmation. */
async function probe(file, kind, ctx) {
  const form = new FormData();
  form.append('file', file, file.name);
  let info;
  try {
    info = await api('/api/v1/images/probe', { method: 'POST', form });
  } catch (e) {
    showError(`${file.name} was not accepted: ${e.message}`);
    return;
  }
  addPending(file, kind, info, ctx);
}

function addPending(file, kind, info, ctx) {
  const list = document.getElementById('pending');
  const n = list.children.length + document.getElementById('images').children.length;
  const id = `pending-${Date.now()}-${n}`;
  const meta = info.metadata_pixel_size_nm;
  const input = el('input', {
    type: 'number', id: `${id}-px`, step: 'any', min: '0', required: true, class: 'pixel-size',
    value: meta ?? '', 'aria-describedby': `${id}-pxhint`,
  });
  const params = el('textarea', { id: `${id}-params`, rows: '2', class: 'seg-params', spellcheck: 'false' });
  params.value = '{}';
  const error = el('p', { class: 'error', role: 'alert' });
  const button = el('button', { type: 'button', class: 'commit', text: 'Upload and segment' });
  const remove = el('button', { type: 'button', class: 'secondary', text: 'Remove' });
  const card = el('li', { class: 'card pending', dataset: { kind, name: file.name } },
    el('h4', { text: file.name }),
    el('p', { text: `${KIND_LABEL[kind]} · ${info.width} × ${info.height} px · ${info.format} · ${info.dtype}` }),
    el('div', { class: 'row' },
      el('label', { for: input.id, text: 'Pixel size (nm/px)' }), input),
    el('p', {
      id: `${id}-pxhint`, class: 'hint pixel-source',
      text: meta != null ? `read from the file: ${meta} nm/px` : 'the file gives no pixel size: enter it',
    }),
    el('details', {},
      el('summary', { text: 'Segmentation parameters (advanced)' }),
      el('label', { for: params.id, text: 'Keyword arguments as JSON' }), params,
      el('p', {
        class: 'hint',
        text: kind === 'highres'
          ? 'e.g. {"edge": "local"} for a local-contrast edge (see stereotwin.segmentation.segment_highres)'
          : 'e.g. {"min_area_nm2": 20} (see stereotwin.segmentation.segment_lowres)',
      })),
    error,
    el('div', { class: 'row' }, button, remove));
  remove.addEventListener('click', () => card.remove());
  button.addEventListener('click', async () => {
    error.textContent = '';
    const value = input.value.trim();
    const pixel = Number(value);
    if (!value || !(pixel > 0)) {
      error.textContent = 'Enter the pixel size in nm per pixel (a positive number).';
      input.focus();
      return;
    }
    let parameters;
    try {
      parameters = JSON.parse(params.value || '{}');
      if (typeof parameters !== 'object' || Array.isArray(parameters) || parameters === null) throw new Error('not an object');
    } catch (e) {
      error.textContent = 'The segmentation parameters must be a JSON object, e.g. {}.';
      params.focus();
      return;
    }
    const form = new FormData();
    form.append('file', file, file.name);
    form.append('kind', kind);
    // Only an edited value is sent: otherwise the server keeps the file's own (source "metadata").
    if (meta == null || Math.abs(pixel - meta) > 1e-12 * Math.max(1, meta)) form.append('pixel_size_nm', String(pixel));
    button.disabled = true;
    button.textContent = 'Uploading…';
    try {
      const image = await api('/api/v1/images', { method: 'POST', form });
      card.remove();
      const seg = await api('/api/v1/segmentations', { method: 'POST', json: { image_id: image.id, parameters } });
      addImageCard(image, seg, ctx);
    } catch (e) {
      error.textContent = e.message;
      button.disabled = false;
      button.textContent = 'Upload and segment';
    }
  });
  list.append(card);
  input.focus();
}

/** An uploaded image with its (latest) segmentation and that job's progress. */
export function addImageCard(image, seg, ctx) {
  const list = document.getElementById('images');
  const thumb = el('img', { alt: `thumbnail of ${image.display_name}`, width: '96', height: '96' });
  blobUrl(image.thumbnail_url).then((u) => { thumb.src = u; }).catch(() => {});
  const bar = el('progress', { max: '1', value: '0', id: `segbar-${seg ? seg.id : image.id}` });
  const text = el('output', { text: '' });
  const message = el('span', { class: 'status' });
  const review = el('button', { type: 'button', class: 'secondary', text: 'Review', disabled: true });
  const card = el('li', { class: 'card image', dataset: { imageId: image.id, kind: image.kind } },
    thumb,
    el('div', {},
      el('h4', { text: image.display_name }),
      el('p', {
        class: 'image-info',
        text: `${KIND_LABEL[image.kind]} · ${image.width} × ${image.height} px · ${image.pixel_size_nm} nm/px (${image.pixel_size_source === 'override' ? 'as entered' : 'from the file'})`,
      }),
      seg ? el('div', { class: 'progress-line' },
        el('label', { for: bar.id, text: 'Segmentation' }), bar, text) : el('p', { text: 'not segmented' }),
      el('p', {}, message),
      el('div', { class: 'row' }, review)));
  list.prepend(card);
  if (seg) {
    card.dataset.segmentationId = seg.id;
    review.addEventListener('click', () => ctx.review(seg.id));
    const done = (job) => {
      review.disabled = job.state !== 'succeeded';
      ctx.segmentationChanged(seg.id);
    };
    if (['succeeded', 'failed', 'cancelled'].includes(seg.job.state)) {
      bar.value = seg.job.progress;
      text.textContent = `${Math.round(100 * seg.job.progress)} %`;
      message.textContent = seg.job.state === 'succeeded' ? 'segmented' : `${seg.job.state}: ${seg.job.error || ''}`;
      done(seg.job);
    } else {
      trackJob(seg.job, { bar, text, message }).then(done);
    }
  }
  return card;
}

export function initUpload(ctx) {
  for (const kind of ['lowres', 'highres']) {
    const zone = document.getElementById(`drop-${kind}`);
    const input = document.getElementById(`file-${kind}`);
    input.addEventListener('change', () => {
      document.getElementById('upload-errors').replaceChildren();
      for (const f of input.files) probe(f, kind, ctx);
      input.value = '';
    });
    zone.addEventListener('dragover', (ev) => { ev.preventDefault(); zone.classList.add('over'); });
    zone.addEventListener('dragleave', () => zone.classList.remove('over'));
    zone.addEventListener('drop', (ev) => {
      ev.preventDefault();
      zone.classList.remove('over');
      document.getElementById('upload-errors').replaceChildren();
      for (const f of ev.dataTransfer.files) probe(f, kind, ctx);
    });
  }
}
