// DOM and formatting helpers (no innerHTML with data: everything goes through textContent).

/** el('tag.class', {attr: v, on: {click}}, ...children) */
export function el(spec, attrs = {}, ...children) {
  const [tag, ...classes] = spec.split('.');
  const e = document.createElement(tag);
  if (classes.length) e.className = classes.join(' ');
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === 'on') for (const [ev, f] of Object.entries(v)) e.addEventListener(ev, f);
    else if (k === 'text') e.textContent = v;
    else if (k in e && typeof v !== 'string') e[k] = v;
    else e.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat(Infinity)) if (c !== null && c !== undefined && c !== false) e.append(c instanceof Node ? c : String(c));
  return e;
}

const SVG = 'http://www.w3.org/2000/svg';
export function svg(tag, attrs = {}, ...children) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) e.setAttribute(k, v);
  for (const c of children.flat(Infinity)) if (c) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

export function badge(status) { return el(`span.badge.${status}`, { text: status }); }

/** Local date and time of an RFC 3339 string. */
export function when(s) {
  if (!s) return '—';
  const d = new Date(s);
  return Number.isNaN(d.getTime()) ? s : d.toLocaleString(undefined, { dateStyle: 'short', timeStyle: 'medium' });
}

/** A job's duration: started → finished (or → now while it runs). */
export function duration(job, now = Date.now()) {
  if (!job.started) return '—';
  const end = job.finished ? Date.parse(job.finished) : now;
  return seconds((end - Date.parse(job.started)) / 1000);
}

export function seconds(s) {
  if (!Number.isFinite(s) || s < 0) return '—';
  if (s < 1) return `${Math.round(s * 1000)} ms`;
  if (s < 60) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m} min ${Math.round(s - 60 * m)} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

/** A number to `digits` significant-ish decimals, or a dash. */
export function num(v, digits = 3) {
  return Number.isFinite(v) ? Number(v).toFixed(digits) : '—';
}

export function bytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / 1024 ** 2).toFixed(1)} MiB`;
}

/** Say something to screen readers (the polite live region). */
export function announce(text) {
  const a = document.getElementById('announce');
  a.textContent = '';
  setTimeout(() => { a.textContent = text; }, 50);
}

/** An error as a visible box (naming the field, as the API does). */
export function errorBox(err, title = 'Error') {
  const p = err && err.problem ? err.problem : {};
  return el('div.error-box', { role: 'alert' },
    el('strong', { text: title }),
    el('span', { text: err && err.message ? err.message : String(err) }),
    p.field ? el('div.hint', { text: `field: ${p.field}` }) : null);
}

/** Nice axis ticks over [lo, hi]. */
export function ticks(lo, hi, n = 6) {
  if (!(hi > lo)) return [lo];
  const step0 = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(step0));
  const step = [1, 2, 2.5, 5, 10].map((f) => f * mag).find((s) => s >= step0);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

export function decimalsFor(values) {
  if (values.length < 2) return 1;
  const step = Math.abs(values[1] - values[0]);
  return Math.max(0, Math.min(4, -Math.floor(Math.log10(step) + 1e-9)));
}
