// HTTP helpers: the optional bearer token, problem+json errors, blobs for <img> and downloads.
//
// The token is asked for once, when a request is answered 401, and kept in sessionStorage
// (this tab only). Every request of the page goes through api()/apiRaw(), so images and
// downloads work with a token too (they are fetched with the header and shown as blob: URLs).

const TOKEN_KEY = 'stereotwin.token';

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || null;
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
  showAuthState();
}

export function authHeaders() {
  const t = getToken();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

export function showAuthState() {
  const el = document.getElementById('auth-state');
  if (el) el.textContent = getToken() ? 'Access token set for this tab.' : 'No access token in use.';
}

/** An HTTP error with the API's problem+json fields (detail is the text a person reads). */
export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

async function problemOf(response) {
  const type = response.headers.get('content-type') || '';
  try {
    if (type.includes('json')) {
      const body = await response.json();
      if (typeof body.detail === 'string') return body;
      // FastAPI's own 422s (should not happen: the API sends problem+json) keep detail as a list
      return { title: response.statusText, detail: JSON.stringify(body.detail ?? body) };
    }
    const text = await response.text();
    return { title: response.statusText, detail: text.slice(0, 300) || `HTTP ${response.status}` };
  } catch (e) {
    return { title: response.statusText, detail: `HTTP ${response.status} ${response.statusText}` };
  }
}

let tokenRequest = null;

/** Ask for the token in the dialog (one dialog at a time); resolves true if one was given. */
export function askToken(reason) {
  if (tokenRequest) return tokenRequest;
  const dialog = document.getElementById('token-dialog');
  const input = document.getElementById('token-input');
  document.getElementById('token-reason').textContent = reason || 'This service needs an access token.';
  input.value = '';
  tokenRequest = new Promise((resolve) => {
    dialog.addEventListener('close', () => {
      tokenRequest = null;
      if (dialog.returnValue === 'ok' && input.value.trim()) {
        setToken(input.value.trim());
        resolve(true);
      } else {
        resolve(false);
      }
    }, { once: true });
  });
  dialog.returnValue = '';
  dialog.showModal();
  input.focus();
  return tokenRequest;
}

/** fetch() with the token; on 401 asks for a token and repeats; throws ApiError otherwise. */
export async function apiRaw(path, { method = 'GET', json, form, headers = {}, signal } = {}) {
  for (;;) {
    const h = { ...headers, ...authHeaders() };
    let body;
    if (json !== undefined) {
      h['Content-Type'] = 'application/json';
      body = JSON.stringify(json);
    } else if (form !== undefined) {
      body = form;
    }
    const response = await fetch(path, { method, headers: h, body, signal });
    if (response.status === 401) {
      const problem = await problemOf(response);
      const given = await askToken(problem.detail);
      if (given) continue;
      throw new ApiError(401, problem);
    }
    if (!response.ok) throw new ApiError(response.status, await problemOf(response));
    return response;
  }
}

export async function api(path, options) {
  const response = await apiRaw(path, options);
  if (response.status === 204) return null;
  return response.json();
}

const blobCache = new Map();

/** A blob: URL for an API file (thumbnails, overlays, figures), fetched with the token. */
export async function blobUrl(path, { cache = true } = {}) {
  if (cache && blobCache.has(path)) return blobCache.get(path);
  const response = await apiRaw(path);
  const url = URL.createObjectURL(await response.blob());
  if (cache) blobCache.set(path, url);
  return url;
}

/**
 * An <a> that downloads an API file. Without a token it is a plain link (the browser
 * downloads it); with one, the click fetches the file with the header and saves the blob.
 */
export function downloadLink(path, text, filename) {
  const a = document.createElement('a');
  a.href = path;
  a.textContent = text;
  a.setAttribute('download', filename || '');
  a.addEventListener('click', (ev) => saveWithToken(ev, a));
  return a;
}

export async function saveWithToken(ev, a) {
  if (!getToken() || a.dataset.blob) return;
  ev.preventDefault();
  try {
    const response = await apiRaw(a.getAttribute('href'));
    const url = URL.createObjectURL(await response.blob());
    const tmp = document.createElement('a');
    tmp.href = url;
    tmp.download = a.getAttribute('download') || a.getAttribute('href').split('/').pop();
    tmp.dataset.blob = '1';
    document.body.append(tmp);
    tmp.click();
    tmp.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (e) {
    alert(`Download failed: ${e.message}`);
  }
}

/** The OpenAPI schema (public, no token): defaults and bounds of the parameters. */
let openapi = null;
export async function schema(name) {
  if (!openapi) {
    const r = await fetch('/openapi.json');
    openapi = await r.json();
  }
  return openapi.components.schemas[name];
}

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') e.className = v;
    else if (k === 'text') e.textContent = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else if (k === 'dataset') Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}
