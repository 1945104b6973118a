// Step 2: the image with every particle's outline (drawn from its radius function around its
// centroid), accepted green and rejected red; click or Enter/Space toggles a particle and
// the choice is saved with PATCH /api/v1/segmentations/{id} {include, exclude}.

import { api, blobUrl, el } from './api.js';

const NS = 'http://www.w3.org/2000/svg';

export const REASONS = {
  border: 'touches the image border',
  too_small: 'smaller than the minimum area',
  agglomerate: 'an agglomerate (touching or overlapping particles)',
  not_star_shaped: 'not star-shaped (its outline is no radius function)',
  excluded_by_user: 'excluded by hand',
};

export function reasonText(reason) {
  return REASONS[reason] || reason || 'rejected';
}

let current = null; // {seg, image}

function outlinePoints(p, pixelSizeNm) {
  const [r0, c0] = p.centroid_px;
  let radii = p.radius_function_nm;
  if (!radii || !radii.length) radii = new Array(32).fill(Math.sqrt(p.area_nm2 / Math.PI)); // same-area disc
  const k = radii.length;
  const pts = [];
  // phi_i = 2 pi i / kappa from +col towards +row (docs/design.md): (d_row, d_col) = (sin, cos)
  for (let i = 0; i < k; i++) {
    const phi = (2 * Math.PI * i) / k;
    const r = radii[i] / pixelSizeNm;
    pts.push(`${(c0 + r * Math.cos(phi)).toFixed(2)},${(r0 + r * Math.sin(phi)).toFixed(2)}`);
  }
  return pts.join(' ');
}

/** Whether a person's choice differs from the segmenter's (the API keeps both). */
export function changedByHand(p) {
  return p.accepted !== p.auto_accepted;
}

/**
 * The thickness edge of a particle in words: its outward offset from the Otsu edge with the
 * standard error, in px ("edge offset +0.42 ± 0.10 px"); '' when the segmenter recorded none.
 */
export function edgeText(p) {
  const off = p.edge_offset_px;
  if (off === null || off === undefined || !Number.isFinite(off)) return '';
  const unc = p.edge_uncertainty_px;
  const sign = off > 0 ? '+' : off < 0 ? '−' : '';
  const pm = Number.isFinite(unc) ? ` ± ${unc.toFixed(2)}` : '';
  return `edge offset ${sign}${Math.abs(off).toFixed(2)}${pm} px`;
}

/** What hover and focus say about a particle: decision, reason, area, edge offset. */
export function describe(p) {
  const edge = edgeText(p);
  const area = `${p.area_nm2.toFixed(1)} nm²${edge ? `, ${edge}` : ''}`;
  if (p.accepted) {
    const why = changedByHand(p) ? ` (included by hand; the segmenter rejected it: ${reasonText(p.reason)})` : '';
    return `Particle ${p.id}: accepted${why}, ${area}`;
  }
  // `reason` is the segmenter's; a particle it accepted was excluded by a person
  return `Particle ${p.id}: rejected, ${p.auto_accepted ? reasonText('excluded_by_user') : reasonText(p.reason)}, ${area}`;
}

function counts(seg) {
  const ps = seg.particles || [];
  const accepted = ps.filter((p) => p.accepted).length;
  const byHand = ps.filter(changedByHand).length;
  return { accepted, total: ps.length, byHand };
}

function showCounts(seg) {
  const c = counts(seg);
  const out = document.getElementById('review-counts');
  out.dataset.accepted = String(c.accepted);
  out.dataset.total = String(c.total);
  out.textContent = `${c.accepted} of ${c.total} particles accepted` + (c.byHand ? ` (${c.byHand} changed by hand)` : '');
}

async function background(seg, image) {
  const overlay = document.getElementById('review-overlay').checked;
  return blobUrl(overlay ? seg.overlay_url : image.thumbnail_url);
}

function tooltip(text, ev, target) {
  const tip = document.getElementById('review-tooltip');
  if (!text) { tip.hidden = true; return; }
  tip.textContent = text;
  tip.hidden = false;
  const wrap = tip.parentElement.getBoundingClientRect();
  let x; let y;
  if (ev && ev.clientX !== undefined && ev.type.startsWith('mouse')) { x = ev.clientX; y = ev.clientY; } else {
    const r = target.getBoundingClientRect(); x = r.right; y = r.top;
  }
  tip.style.left = `${Math.max(0, x - wrap.left + 12)}px`;
  tip.style.top = `${Math.max(0, y - wrap.top + 12)}px`;
}

function render(seg, image, bgUrl) {
  const fig = document.getElementById('review-figure');
  const W = image.width; const H = image.height;
  const root = document.createElementNS(NS, 'svg');
  root.setAttribute('viewBox', `-0.5 -0.5 ${W} ${H}`);
  root.setAttribute('class', 'review-svg');
  root.setAttribute('role', 'group');
  root.setAttribute('aria-label', `Particles of ${image.display_name}`);
  root.dataset.segmentationId = seg.id;
  const img = document.createElementNS(NS, 'image');
  img.setAttribute('href', bgUrl);
  img.setAttribute('x', '-0.5'); img.setAttribute('y', '-0.5');
  img.setAttribute('width', String(W)); img.setAttribute('height', String(H));
  img.setAttribute('preserveAspectRatio', 'none');
  root.append(img);
  for (const p of seg.particles || []) {
    const poly = document.createElementNS(NS, 'polygon');
    poly.setAttribute('points', outlinePoints(p, image.pixel_size_nm));
    poly.setAttribute('class', `particle ${p.accepted ? 'accepted' : 'rejected'}${changedByHand(p) ? ' overridden' : ''}`);
    poly.setAttribute('tabindex', '0');
    poly.setAttribute('role', 'checkbox');
    poly.setAttribute('aria-checked', String(p.accepted));
    const label = describe(p);
    poly.setAttribute('aria-label', `${label}. Press Enter to ${p.accepted ? 'exclude' : 'include'} it.`);
    poly.dataset.particleId = String(p.id);
    poly.dataset.accepted = String(p.accepted);
    const title = document.createElementNS(NS, 'title');
    title.textContent = label;
    poly.append(title);
    poly.addEventListener('mouseenter', (ev) => tooltip(label, ev, poly));
    poly.addEventListener('mousemove', (ev) => tooltip(label, ev, poly));
    poly.addEventListener('mouseleave', () => tooltip(null));
    poly.addEventListener('focus', (ev) => tooltip(label, ev, poly));
    poly.addEventListener('blur', () => tooltip(null));
    poly.addEventListener('click', () => toggle(p));
    poly.addEventListener('keydown', (ev) => {
      if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); toggle(p); }
    });
    root.append(poly);
  }
  fig.replaceChildren(root);
}

async function toggle(p) {
  if (!current) return;
  const { seg, image } = current;
  const status = document.getElementById('review-status');
  const body = p.accepted ? { exclude: [p.id] } : { include: [p.id] };
  status.textContent = `Saving particle ${p.id}…`;
  try {
    const updated = await api(`/api/v1/segmentations/${seg.id}`, { method: 'PATCH', json: body });
    const focusId = document.activeElement?.dataset?.particleId;
    current = { seg: updated, image };
    render(updated, image, await background(updated, image));
    showCounts(updated);
    const q = updated.particles.find((x) => x.id === p.id);
    status.textContent = `Saved: particle ${p.id} is now ${q.accepted ? 'included' : 'excluded'}.`;
    status.dataset.saved = String(p.id);
    if (focusId) document.querySelector(`#review-figure [data-particle-id="${focusId}"]`)?.focus();
    if (current.onChange) current.onChange(updated);
  } catch (e) {
    status.textContent = `Not saved: ${e.message}`;
  }
}

/** Show segmentation `segId` for review. */
export async function showSegmentation(segId, { onChange } = {}) {
  const status = document.getElementById('review-status');
  const fig = document.getElementById('review-figure');
  if (!segId) { fig.replaceChildren(); status.textContent = ''; current = null; return; }
  status.textContent = 'Loading…';
  try {
    const seg = await api(`/api/v1/segmentations/${segId}`);
    if (seg.status !== 'succeeded') {
      status.textContent = `This segmentation is ${seg.status}${seg.job.error ? `: ${seg.job.error}` : ''}.`;
      fig.replaceChildren();
      return;
    }
    const image = await api(`/api/v1/images/${seg.image_id}`);
    current = { seg, image, onChange };
    render(seg, image, await background(seg, image));
    showCounts(seg);
    const extra = seg.kind === 'highres' && seg.r_sphere_nm
      ? ` Sphere radius from the outline: ${seg.r_sphere_nm.toFixed(2)} nm; roughness ${seg.roughness?.toFixed(3)}.` : '';
    status.textContent = `${image.display_name} (${image.pixel_size_nm} nm/px).${extra}`;
  } catch (e) {
    status.textContent = `Could not load the segmentation: ${e.message}`;
  }
}

export function initReview() {
  document.getElementById('review-overlay').addEventListener('change', async () => {
    if (current) render(current.seg, current.image, await background(current.seg, current.image));
  });
}

