// The job list: filtered and paged like GET /jobs, refreshed every 2 s while the tab is visible.
import { api } from './api.js';
import { el, badge, when, duration, errorBox } from './format.js';

const STATUSES = ['accepted', 'running', 'successful', 'failed', 'dismissed'];
const REFRESH_MS = 2000;

let processCache = null;
export async function processIds() {
  if (!processCache) processCache = api('/processes').then((d) => d.processes.map((p) => p.id)).catch((e) => { processCache = null; throw e; });
  return processCache;
}

/** datetime-local value → RFC 3339 (UTC), or '' */
function toRfc3339(local) {
  if (!local) return '';
  const d = new Date(local);
  return Number.isNaN(d.getTime()) ? '' : d.toISOString();
}

/** RFC 3339 → datetime-local value (local time), or '' */
function toLocal(s) {
  const d = new Date(s);
  if (!s || Number.isNaN(d.getTime())) return '';
  const p = (n) => String(n).padStart(2, '0');
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())}T${p(d.getHours())}:${p(d.getMinutes())}`;
}

export function jobsView(root, params) {
  const filters = {
    status: params.get('status') || '',
    processID: params.get('processID') || '',
    run: params.get('run') || '',
    createdAfter: params.get('createdAfter') || '',
    createdBefore: params.get('createdBefore') || '',
    limit: params.get('limit') || '20',
  };
  const cursors = []; // cursors of the pages before this one
  let cursor = null;
  let timer = null;
  let disposed = false;
  let jobs = [];

  const field = (id, label, input) => el('div', {}, el('label', { for: id, text: label }), input);
  const status = el('select', { id: 'f-status', name: 'status' },
    el('option', { value: '', text: 'any' }), STATUSES.map((s) => el('option', { value: s, text: s })));
  const process = el('select', { id: 'f-process', name: 'processID' }, el('option', { value: '', text: 'any' }));
  const run = el('input', { id: 'f-run', name: 'run', placeholder: 'run id', size: 14, spellcheck: 'false' });
  const after = el('input', { id: 'f-after', name: 'createdAfter', type: 'datetime-local' });
  const before = el('input', { id: 'f-before', name: 'createdBefore', type: 'datetime-local' });
  const limit = el('select', { id: 'f-limit', name: 'limit' }, ['10', '20', '50', '100'].map((n) => el('option', { value: n, text: n })));
  if (![...limit.options].some((o) => o.value === filters.limit)) limit.append(el('option', { value: filters.limit, text: filters.limit }));
  status.value = filters.status; run.value = filters.run; limit.value = filters.limit;
  after.value = toLocal(filters.createdAfter); before.value = toLocal(filters.createdBefore);
  processIds().then((ids) => {
    for (const id of ids) process.append(el('option', { value: id, text: id }));
    process.value = filters.processID;
  }).catch(() => {});

  const form = el('form.filters', { role: 'search', 'aria-label': 'Filter jobs', on: { submit: (e) => { e.preventDefault(); apply(); } } },
    field('f-status', 'Status', status), field('f-process', 'Process', process), field('f-run', 'Run', run),
    field('f-after', 'Created after', after), field('f-before', 'Created before', before), field('f-limit', 'Per page', limit),
    el('div', {}, el('button.primary', { type: 'submit', text: 'Apply' })));
  for (const c of [status, process, limit]) c.addEventListener('change', apply);

  const tbody = el('tbody');
  const table = el('div.table-wrap', {}, el('table', { 'aria-describedby': 'jobs-caption' },
    el('caption.visually-hidden', { id: 'jobs-caption', text: 'Jobs, newest first; updates every 2 seconds' }),
    el('thead', {}, el('tr', {}, ['Status', 'Process', 'Run', 'Created', 'Duration', 'Progress', 'Job'].map((h) => el('th', { scope: 'col', text: h })))),
    tbody));
  const prev = el('button', { type: 'button', text: '← Newer', on: { click: () => { cursor = cursors.pop() ?? null; load(); } } });
  const next = el('button', { type: 'button', text: 'Older →' });
  const pageInfo = el('span.hint', { 'aria-live': 'polite' });
  const errors = el('div');
  root.append(el('h1', { text: 'Jobs' }), form, errors, table, el('div.pager', {}, prev, next, pageInfo));

  function apply() {
    filters.status = status.value; filters.processID = process.value; filters.run = run.value.trim();
    filters.createdAfter = toRfc3339(after.value); filters.createdBefore = toRfc3339(before.value); filters.limit = limit.value;
    cursors.length = 0; cursor = null;
    const q = new URLSearchParams(Object.entries(filters).filter(([, v]) => v));
    history.replaceState(null, '', `#/jobs${q.toString() ? `?${q}` : ''}`);
    load();
  }

  function query() {
    const q = new URLSearchParams(Object.entries(filters).filter(([, v]) => v));
    if (cursor) q.set('cursor', cursor);
    return q.toString();
  }

  async function load() {
    clearTimeout(timer);
    try {
      const page = await api(`/jobs?${query()}`);
      if (disposed) return;
      errors.replaceChildren();
      jobs = page.jobs;
      draw();
      next.disabled = !page.next_cursor;
      next.onclick = () => { cursors.push(cursor); cursor = page.next_cursor; load(); };
      prev.disabled = cursors.length === 0;
      pageInfo.textContent = `page ${cursors.length + 1}${jobs.length ? '' : ' (no jobs)'}`;
    } catch (e) {
      if (disposed) return;
      errors.replaceChildren(errorBox(e, 'Could not list jobs'));
    }
    if (!disposed) timer = setTimeout(tick, REFRESH_MS);
  }
  function tick() { if (document.hidden) timer = setTimeout(tick, REFRESH_MS); else load(); }

  function draw() {
    const now = Date.now();
    tbody.replaceChildren(...jobs.map((j) => el('tr', { 'data-job': j.jobID, 'data-status': j.status },
      el('td', {}, badge(j.status)),
      el('td', { text: j.processID }),
      el('td.mono', {}, j.runs.length ? j.runs.map((r, i) => [i ? ', ' : '', el('a', { href: `#/jobs?run=${encodeURIComponent(r)}`, text: r, title: `jobs on run ${r}` })]) : 'inline'),
      el('td', { text: when(j.created) }),
      el('td.num', { text: duration(j, now) }),
      el('td', {}, el('progress', { max: 100, value: j.progress, 'aria-label': `progress ${j.progress}%` }), ` ${j.progress}%`),
      el('td.mono', {}, el('a', { href: `#/jobs/${encodeURIComponent(j.jobID)}`, text: `…${j.jobID.slice(-8)}`, 'aria-label': `job ${j.jobID}` })))));
    if (!jobs.length) tbody.append(el('tr', {}, el('td', { colspan: 7, text: 'No jobs match.' })));
  }

  load();
  return { dispose() { disposed = true; clearTimeout(timer); } };
}
