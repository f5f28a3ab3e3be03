// The service's REST API as the page uses it: the bearer token (asked once, kept in session
// storage), problem-details errors, an SSE reader over fetch (EventSource cannot send the
// Authorization header) that resumes with Last-Event-ID, and uploads with progress.

const TOKEN_KEY = 'sdpgd.token';

export function token() { return sessionStorage.getItem(TOKEN_KEY) || ''; }
export function setToken(t) {
  if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
}

/** An API error: the HTTP status and the RFC 7807 problem document (field, reason). */
export class ApiError extends Error {
  constructor(status, problem) {
    const p = problem || {};
    super(p.detail || p.title || `HTTP ${status}`);
    this.status = status;
    this.problem = p;
    this.field = p.field || null;
  }
}

let asking = null;
/** Ask for the token in the dialog; resolves to the token, or null when cancelled. */
export function askToken(reason) {
  if (asking) return asking;
  const dlg = document.getElementById('token-dialog');
  const input = document.getElementById('token-input');
  document.getElementById('token-reason').textContent = reason || 'This server requires a bearer token.';
  input.value = token();
  asking = new Promise((resolve) => {
    dlg.addEventListener('close', () => {
      asking = null;
      if (dlg.returnValue === 'ok' && input.value.trim()) { setToken(input.value.trim()); resolve(token()); }
      else if (dlg.returnValue === 'forget') { setToken(''); resolve(null); }
      else resolve(null);
    }, { once: true });
  });
  dlg.returnValue = '';
  dlg.showModal();
  input.focus();
  return asking;
}

async function problemOf(r) {
  let p = null;
  try { p = await r.json(); } catch { p = { title: r.statusText }; }
  return new ApiError(r.status, p);
}

function headersFor(extra) {
  const h = new Headers(extra || {});
  if (!h.has('Accept')) h.set('Accept', 'application/json');
  const t = token();
  if (t) h.set('Authorization', `Bearer ${t}`);
  return h;
}

/**
 * Call the API. `json` is sent as a JSON body; `raw` returns the Response (for streams and
 * downloads). A 401 asks for the token and retries with it.
 */
export async function api(path, { method = 'GET', json, body, headers, signal, raw = false } = {}) {
  for (let attempt = 0; ; attempt++) {
    const h = headersFor(headers);
    let b = body;
    if (json !== undefined) { h.set('Content-Type', 'application/json'); b = JSON.stringify(json); }
    const r = await fetch(path, { method, headers: h, body: b, signal, cache: 'no-store' });
    if (r.status === 401 && attempt < 3) {
      const reason = token() ? 'The server refused this token; enter the right one.' : 'This server requires a bearer token.';
      if ((await askToken(reason)) === null) throw await problemOf(r);
      continue;
    }
    if (!r.ok) throw await problemOf(r);
    if (raw) return r;
    if (r.status === 204) return null;
    return r.json();
  }
}

/** Parse a chunk of `text/event-stream` (WHATWG HTML §9.2); returns the unparsed rest. */
export function parseSse(buffer, onFrame) {
  const frames = buffer.split(/\r\n\r\n|\n\n|\r\r/);
  const rest = frames.pop();
  for (const f of frames) {
    const ev = { id: null, type: 'message', data: [], retry: null };
    for (const line of f.split(/\r\n|\n|\r/)) {
      if (!line || line.startsWith(':')) continue;
      const i = line.indexOf(':');
      const field = i < 0 ? line : line.slice(0, i);
      let value = i < 0 ? '' : line.slice(i + 1);
      if (value.startsWith(' ')) value = value.slice(1);
      if (field === 'id') ev.id = value;
      else if (field === 'event') ev.type = value;
      else if (field === 'data') ev.data.push(value);
      else if (field === 'retry' && /^\d+$/.test(value)) ev.retry = Number(value);
    }
    onFrame(ev);
  }
  return rest;
}

const TERMINAL = new Set(['successful', 'failed', 'dismissed']);
export const isTerminal = (s) => TERMINAL.has(s);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/**
 * Follow a job's events (`GET /jobs/{id}/events`) until its terminal status. On a dropped
 * connection it reconnects with `Last-Event-ID` = the last sequence received, so nothing is
 * missed or repeated; backoff 0.5 s doubling to 10 s. `onState` gets 'open', 'reconnecting',
 * 'done' or 'gone' (the job no longer exists). Returns { close() }.
 */
export function followEvents(jobId, { onEvent, onState = () => {} }) {
  let closed = false;
  let ctrl = null;
  let last = 0;
  let delay = 500;
  (async () => {
    while (!closed) {
      let finished = false;
      ctrl = new AbortController();
      try {
        const headers = { Accept: 'text/event-stream' };
        if (last > 0) headers['Last-Event-ID'] = String(last);
        const r = await api(`/jobs/${encodeURIComponent(jobId)}/events`, { headers, signal: ctrl.signal, raw: true });
        onState('open');
        delay = 500;
        // 204: resumed at or after the terminal event (nothing more will come).
        if (r.status === 204 || !r.body) { onState('done'); return; }
        const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
        let buf = '';
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf = parseSse(buf + value, (f) => {
            if (f.retry !== null) delay = f.retry;
            if (!f.data.length) return;
            let data;
            try { data = JSON.parse(f.data.join('\n')); } catch { data = f.data.join('\n'); }
            const seq = Number(f.id);
            if (Number.isFinite(seq) && seq > 0) {
              if (seq <= last) return; // already seen (cannot happen with Last-Event-ID; kept as a guard)
              last = seq;
            }
            if (f.type === 'status' && data && isTerminal(data.status)) finished = true;
            onEvent({ sequence: seq, type: f.type, data });
          });
        }
      } catch (e) {
        if (closed) return;
        if (e instanceof ApiError && (e.status === 404 || e.status === 401 || e.status === 400)) { onState('gone', e); return; }
      }
      if (closed) return;
      if (finished) { onState('done'); return; }
      onState('reconnecting');
      await sleep(delay);
      delay = Math.min(delay * 2, 10000);
    }
  })();
  return { close() { closed = true; if (ctrl) ctrl.abort(); }, get lastEventId() { return last; } };
}

/** Upload `body` with progress (fetch has no upload progress; XMLHttpRequest does). */
export function upload(path, body, contentType, onProgress) {
  return new Promise((resolve, reject) => {
    const send = (retry) => {
      const x = new XMLHttpRequest();
      x.open('POST', path);
      x.setRequestHeader('Content-Type', contentType);
      x.setRequestHeader('Accept', 'application/json');
      const t = token();
      if (t) x.setRequestHeader('Authorization', `Bearer ${t}`);
      x.upload.onprogress = (e) => { if (e.lengthComputable) onProgress(e.loaded, e.total); };
      x.onerror = () => reject(new ApiError(0, { title: 'network error: the upload did not reach the server' }));
      x.onload = async () => {
        let doc = null;
        try { doc = JSON.parse(x.responseText); } catch { doc = { title: x.statusText }; }
        if (x.status === 401 && retry) {
          if ((await askToken('This server requires a bearer token.')) !== null) return send(false);
        }
        if (x.status >= 200 && x.status < 300) resolve(doc); else reject(new ApiError(x.status, doc));
      };
      x.send(body);
    };
    send(true);
  });
}

/** Download an API resource as a file (via fetch, so the token is sent). */
export async function download(path, filename) {
  const r = await api(path, { raw: true, headers: { Accept: '*/*' } });
  const url = URL.createObjectURL(await r.blob());
  const a = document.createElement('a');
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}
