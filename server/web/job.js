// One job: status and progress live over SSE, its error, cancel / dismiss, and once successful
// its seabed profile, its grid map and the exports.
import { api, followEvents, isTerminal, download } from './api.js';
import { el, badge, when, duration, errorBox, announce, num, seconds } from './format.js';
import { drawProfile } from './profile.js';
import { drawMap } from './map.js';

/** The grid as an image (`GET /jobs/{id}/results/grid.png`): not an OGC output (the description
 * lists the JSON members), but an export of every job with a grid. */
const GRID_PNG = { output: 'grid.png', label: 'Grid image (grid.png)' };

/**
 * The job's outputs (`GET /jobs/{id}/results/{output}`), from its process description's
 * `outputs` (OGC), and the grid image.
 */
async function outputsOf(processId) {
  try {
    const d = await api(`/processes/${encodeURIComponent(processId)}`);
    if (d.outputs && typeof d.outputs === 'object' && !Array.isArray(d.outputs)) {
      const listed = Object.entries(d.outputs).map(([id, o]) => ({ output: id, label: `${(o && o.title) || id} (${id})` }));
      return listed.some((x) => x.output === GRID_PNG.output) ? listed : [GRID_PNG, ...listed];
    }
  } catch { /* fall through */ }
  return [GRID_PNG];
}
/** Whether a result document has what an output is made from (no request for what cannot exist). */
function hasOutput(doc, id) {
  if (/^(grid|soundings)/.test(id)) return !!doc.grid;
  if (id === 'profile') return !!doc.profile;
  return true;
}

export function jobView(root, id) {
  let disposed = false;
  let job = null;
  let stream = null;
  let refreshTimer = null;
  let resultsShown = false;
  const events = [];

  const title = el('h1', {}, 'Job ', el('span.mono', { text: id }));
  const head = el('div.job-head');
  const facts = el('dl.facts');
  const errors = el('div');
  const cancelBtn = el('button.danger', { type: 'button', id: 'cancel-job', text: 'Cancel job', on: { click: cancel } });
  const dismissBtn = el('button', { type: 'button', id: 'dismiss-job', text: 'Dismiss job', on: { click: dismiss } });
  const streamState = el('span.stream-state', { id: 'stream-state' });
  const lastProgress = el('div.hint', { id: 'last-progress' });
  const results = el('section', { id: 'results', 'aria-labelledby': 'results-title' });
  const eventLog = el('pre', { id: 'event-log' });
  root.append(el('p', {}, el('a', { href: '#/jobs', text: '← All jobs' })), title, head, lastProgress, facts, errors,
    el('div.buttons', {}, cancelBtn, dismissBtn), results,
    el('details.events', {}, el('summary', {}, 'Event stream ', streamState), eventLog));

  function show() {
    if (!job) return;
    head.replaceChildren(badge(job.status),
      el('progress', { id: 'job-progress', max: 100, value: job.progress, 'aria-label': 'Job progress' }),
      el('span', { id: 'job-progress-text', text: `${job.progress}%` }),
      el('span', { id: 'job-message', text: job.message }));
    head.dataset.status = job.status;
    const row = (k, v) => [el('dt', { text: k }), el('dd', {}, v)];
    facts.replaceChildren(
      ...row('Process', job.processID),
      ...row('Run', job.runs.length ? job.runs.map((r, i) => [i ? ', ' : '', el('a.mono', { href: `#/jobs?run=${encodeURIComponent(r)}`, text: r })]) : 'inline problem'),
      ...row('Created', when(job.created)), ...row('Started', when(job.started)), ...row('Finished', when(job.finished)),
      ...row('Duration', duration(job)), ...row('Attempts', String(job.attempts)));
    errors.replaceChildren();
    if (job.error) {
      errors.append(el('div.error-box', { role: 'alert', id: 'job-error' },
        el('strong', { text: `${job.status === 'failed' ? 'Failed' : 'Stopped'}: ${job.error.code}` }), el('span', { text: job.error.message }),
        job.error.link ? el('div', {}, el('a', { href: job.error.link, text: 'more' })) : null));
    }
    cancelBtn.hidden = isTerminal(job.status);
    dismissBtn.textContent = isTerminal(job.status) ? 'Dismiss job' : 'Dismiss (cancel and remove)';
    if (job.status === 'successful' && !resultsShown) { resultsShown = true; loadResults(); }
  }

  async function refresh() {
    refreshTimer = null;
    try {
      const before = job && job.status;
      job = await api(`/jobs/${encodeURIComponent(id)}`);
      if (disposed) return;
      show();
      if (before && before !== job.status) announce(`Job ${job.status}`);
    } catch (e) {
      if (disposed) return;
      if (e.status === 404) gone(); else errors.replaceChildren(errorBox(e, 'Could not read the job'));
    }
  }
  // Events arrive fast while solving: refresh the job document at most every 300 ms.
  function refreshSoon() { if (!refreshTimer) refreshTimer = setTimeout(refresh, 300); }

  function gone() {
    head.replaceChildren(el('p.notice', { text: 'This job no longer exists (dismissed).' }));
    cancelBtn.hidden = true; dismissBtn.hidden = true;
  }

  function onEvent(ev) {
    events.push(ev);
    if (events.length > 200) events.shift();
    eventLog.textContent = events.map((e) => `${e.sequence} ${e.type} ${JSON.stringify(e.data).slice(0, 200)}`).join('\n');
    if (ev.type === 'progress' && ev.data) {
      const d = ev.data;
      lastProgress.textContent = `solver: ${d.stage || ''}${d.row !== null && d.row !== undefined ? ` row ${d.row}` : ''} iteration ${d.iteration ?? ''}${d.cost !== null && d.cost !== undefined ? ` · cost ${num(d.cost, 4)}` : ''}`;
    }
    if (job && ev.type === 'status' && ev.data && ev.data.status) {
      // Show the new status at once; the refresh fills in the rest.
      job = { ...job, status: ev.data.status, progress: ev.data.progress ?? job.progress, message: ev.data.message ?? job.message };
      show();
    }
    refreshSoon();
  }

  async function cancel() {
    cancelBtn.disabled = true;
    try { job = await api(`/jobs/${encodeURIComponent(id)}/cancel`, { method: 'POST' }); show(); announce('Cancel requested'); }
    catch (e) { errors.replaceChildren(errorBox(e, 'Could not cancel')); }
    finally { cancelBtn.disabled = false; }
  }
  async function dismiss() {
    if (!confirm('Dismiss this job? Its record, events and results are removed.')) return;
    try { await api(`/jobs/${encodeURIComponent(id)}`, { method: 'DELETE' }); announce('Job dismissed'); location.hash = '#/jobs'; }
    catch (e) { errors.replaceChildren(errorBox(e, 'Could not dismiss')); }
  }

  async function loadResults() {
    results.replaceChildren(el('h2', { id: 'results-title', text: 'Results' }), el('p', { text: 'Loading results…' }));
    let doc;
    try { doc = await api(`/jobs/${encodeURIComponent(id)}/results`); }
    catch (e) { results.replaceChildren(errorBox(e, 'Could not load the results')); return; }
    if (disposed) return;
    const summary = el('dl.facts', {},
      el('dt', { text: 'Method' }), el('dd', { text: doc.method || job.processID }),
      el('dt', { text: 'Cost J' }), el('dd', { text: num(doc.cost, 4) }),
      el('dt', { text: 'Stop reason' }), el('dd', { text: typeof doc.stop_reason === 'string' ? doc.stop_reason.replaceAll('_', ' ') : doc.stop_reason ? JSON.stringify(doc.stop_reason) : '—' }),
      el('dt', { text: 'Compared with' }), el('dd', { text: Object.keys(doc.compare || {}).join(', ') || '—' }),
      el('dt', { text: 'Solve time' }), el('dd', { text: doc.timings_s ? seconds(doc.timings_s.total ?? Object.values(doc.timings_s).reduce((a, b) => a + (b || 0), 0)) : '—' }));
    const profileBox = el('div', { id: 'profile' });
    const mapBox = el('div', { id: 'map' });
    const downloads = el('div.downloads', { id: 'downloads' });
    results.replaceChildren(el('h2', { id: 'results-title', text: 'Results' }), summary,
      el('h2', { text: 'Seabed profile along the track' }), profileBox,
      el('h2', { text: 'Seabed grid' }), mapBox,
      el('h2', { text: 'Exports' }), downloads);
    const series = drawProfile(profileBox, doc);
    drawMap(mapBox, doc, series ? { x: series.x, y: series.y } : null);
    downloads.append(el('button', { type: 'button', text: 'Result document (JSON)', on: { click: () => save('', `${id}.json`) } }));
    for (const x of await outputsOf(job.processID)) {
      if (disposed || !hasOutput(doc, x.output)) continue;
      const name = x.output.includes('.') ? `${id}-${x.output}` : `${id}-${x.output}.json`;
      downloads.append(el('button', { type: 'button', 'data-output': x.output, text: x.label, on: { click: () => save(`/${x.output}`, name) } }));
    }
  }
  async function save(suffix, name) {
    try { await download(`/jobs/${encodeURIComponent(id)}/results${suffix}`, name); }
    catch (e) { results.append(errorBox(e, 'Download failed')); }
  }

  refresh().then(() => {
    if (disposed || !job) return;
    stream = followEvents(id, {
      onEvent,
      onState: (s) => {
        streamState.textContent = { open: '(live)', reconnecting: '(reconnecting…)', done: '(ended)', gone: '(closed)' }[s] || '';
        streamState.dataset.state = s;
        if (s === 'done' || s === 'gone') refresh();
      },
    });
  });
  return { dispose() { disposed = true; if (stream) stream.close(); clearTimeout(refreshTimer); } };
}
