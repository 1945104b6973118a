// Parameter forms built from the API's own OpenAPI schema, so the defaults shown are the
// server's (the paper's, section 2.3.4) and never a second copy kept in the page.

import { el } from './api.js';

const LABELS = {
  steps: 'Generator steps',
  batch_size: 'Batch size',
  lr_generator: 'Learning rate of the generator',
  lr_discriminator: 'Learning rate of the discriminator',
  kappa: 'Angles per radius function (kappa)',
  use_discriminator: 'Use the discriminator (GAN loss)',
  seed: 'Random seed',
  n_calibration_hulls: 'Hulls for the packing calibration',
  voxel_size_nm: 'Voxel size (nm)',
  checkpoint_every: 'Checkpoint every n steps',
  count: 'Number of twins',
  n_scale: 'Scenario: factor on the number of spheres',
  r_sphere_nm: 'Scenario: sphere radius (nm)',
  delta_nm: 'Scenario: closing magnitude delta (nm)',
  name: 'Scenario name',
};

function plain(prop) {
  // {anyOf: [{type: number, ...}, {type: null}]} -> the number branch, nullable
  if (prop.anyOf) {
    const branch = prop.anyOf.find((b) => b.type && b.type !== 'null');
    return { ...branch, nullable: true, description: prop.description, default: prop.default, title: prop.title };
  }
  return prop;
}

/**
 * Inputs for the properties of `schemaObj` into `container` (ids `${prefix}-${name}`);
 * returns a function that reads the values (empty nullable fields are left out).
 */
export function buildParams(container, schemaObj, prefix, { skip = [] } = {}) {
  const fields = [];
  for (const [name, raw] of Object.entries(schemaObj.properties)) {
    if (skip.includes(name)) continue;
    const prop = plain(raw);
    if (!['integer', 'number', 'boolean', 'string'].includes(prop.type)) continue;
    const id = `${prefix}-${name}`;
    const label = LABELS[name] || prop.title || name;
    let input;
    if (prop.type === 'boolean') {
      input = el('input', { type: 'checkbox', id, name });
      input.checked = Boolean(prop.default);
    } else if (prop.type === 'string') {
      input = el('input', { type: 'text', id, name, maxlength: prop.maxLength });
      input.value = prop.default ?? '';
    } else {
      input = el('input', {
        type: 'number', id, name, step: prop.type === 'integer' ? '1' : 'any',
        min: prop.minimum ?? prop.exclusiveMinimum, max: prop.maximum,
        placeholder: prop.nullable && prop.default == null ? 'default' : undefined,
      });
      input.value = prop.default ?? '';
    }
    const same = (prop.description || '').replace(/\.$/, '').toLowerCase() === label.toLowerCase();
    const hint = prop.description && !same ? el('span', { class: 'hint', id: `${id}-hint`, text: prop.description }) : null;
    if (hint) input.setAttribute('aria-describedby', hint.id);
    container.append(el('div', { class: 'param' }, el('label', { for: id, text: label }), input, hint));
    fields.push({ name, prop, input });
  }
  return function read() {
    const out = {};
    const problems = [];
    for (const { name, prop, input } of fields) {
      if (prop.type === 'boolean') { out[name] = input.checked; continue; }
      const v = input.value.trim();
      if (v === '') {
        if (!prop.nullable) problems.push(`${LABELS[name] || name} is empty`);
        continue;
      }
      if (prop.type === 'string') { out[name] = v; continue; }
      const x = Number(v);
      if (!Number.isFinite(x) || (prop.type === 'integer' && !Number.isInteger(x))) {
        problems.push(`${LABELS[name] || name} must be ${prop.type === 'integer' ? 'a whole number' : 'a number'}`);
        continue;
      }
      out[name] = x;
    }
    if (problems.length) throw new Error(problems.join('; '));
    return out;
  };
}
