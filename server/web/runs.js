// Runs: the list, uploading a recording (ROS bag, MCAP or a run JSON) with progress, and
// submitting a job on a run with the common options.
import { api, upload } from './api.js';
import { el, when, errorBox, announce, bytes } from './format.js';
import { processIds } from './jobs.js';

export function runsView(root, params) {
  let disposed = false;
  const cursors = [];
  let cursor = null;
  let runs = [];

  const tbody = el('tbody');
  const listErrors = el('div');
  const prev = el('button', { type: 'button', text: '← Newer', on: { click: () => { cursor = cursors.pop() ?? null; load(); } } });
  const next = el('button', { type: 'button', text: 'Older →' });

  // --- upload ------------------------------------------------------------------------------
  const file = el('input', { type: 'file', id: 'upload-file', accept: '.bag,.mcap,.json,application/json', required: true });
  const name = el('input', { id: 'upload-name', placeholder: 'default: the file name', size: 24 });
  const progress = el('progress', { id: 'upload-progress', max: 100, value: 0, 'aria-label': 'Upload progress', hidden: true });
  const progressText = el('span.hint', { id: 'upload-progress-text', 'aria-live': 'polite' });
  const uploadMsg = el('div', { id: 'upload-result' });
  const uploadBtn = el('button.primary', { type: 'submit', id: 'upload-submit', text: 'Upload' });
  const uploadForm = el('form.upload', { 'aria-labelledby': 'upload-title', on: { submit: onUpload } },
    el('div.form-grid', {},
      el('div', {}, el('label', { for: 'upload-file', text: 'Recording' }), file, el('span.hint', { text: 'ROS 1 bag, MCAP, or a run as JSON' })),
      el('div', {}, el('label', { for: 'upload-name', text: 'Name' }), name),
      el('div', {}, uploadBtn)),
    progress, ' ', progressText, uploadMsg);

  // --- submit ------------------------------------------------------------------------------
  const runSel = el('select', { id: 'submit-run', required: true });
  const mapRunSel = el('select', { id: 'submit-map-run' }, el('option', { value: '', text: 'none' }));
  const procSel = el('select', { id: 'submit-process' });
  const compareBox = el('fieldset', { id: 'submit-compare' }, el('legend', { text: 'Compare with' }));
  const cell = el('input', { id: 'submit-cell', type: 'number', min: '0.01', step: 'any', value: '0.5', size: 6 });
  const gridOn = el('input', { id: 'submit-grid', type: 'checkbox', checked: true });
  const maxSteps = el('input', { id: 'submit-max-steps', type: 'number', min: '1', step: '1', placeholder: 'whole run', size: 8 });
  const variant = el('select', { id: 'submit-variant' }, el('option', { value: '', text: 'default' }), el('option', { value: 'direct', text: 'direct' }), el('option', { value: 'two_stage', text: 'two-stage' }));
  const submitMsg = el('div', { id: 'submit-result' });
  const submitForm = el('form', { 'aria-labelledby': 'submit-title', on: { submit: onSubmit } },
    el('div.form-grid', {},
      el('div', {}, el('label', { for: 'submit-run', text: 'Run' }), runSel),
      el('div', {}, el('label', { for: 'submit-process', text: 'Process' }), procSel),
      el('div', {}, el('label', { for: 'submit-map-run', text: 'Map run (sonar-SLAM)' }), mapRunSel),
      el('div', {}, el('label', { for: 'submit-variant', text: 'Variant' }), variant),
      el('div', {}, el('label', { for: 'submit-max-steps', text: 'Horizon (steps)' }), maxSteps),
      el('div', {}, el('label', { for: 'submit-grid' }, gridOn, ' Grid, cell size (m)'), cell)),
    compareBox,
    el('div.buttons', {}, el('button.primary', { type: 'submit', id: 'submit-job', text: 'Submit job' })), submitMsg);
  gridOn.addEventListener('change', () => { cell.disabled = !gridOn.checked; });

  root.append(el('h1', { text: 'Runs' }),
    el('h2', { id: 'upload-title', text: 'Upload a recording' }), uploadForm,
    el('h2', { id: 'submit-title', text: 'Submit a job' }), submitForm,
    el('h2', { text: 'Stored runs' }), listErrors,
    el('div.table-wrap', {}, el('table', {},
      el('thead', {}, el('tr', {}, ['Name', 'Run id', 'Status', 'Samples', 'Streams', 'Created', ''].map((h) => el('th', { scope: 'col', text: h })))),
      tbody)),
    el('div.pager', {}, prev, next));

  processIds().then((ids) => {
    procSel.replaceChildren(...ids.map((id) => el('option', { value: id, text: id })));
    procSel.value = ids.includes('sdpgd') ? 'sdpgd' : ids[0];
    const drawCompare = () => {
      compareBox.replaceChildren(el('legend', { text: 'Compare with' }),
        ...ids.filter((id) => id !== procSel.value).map((id) => el('label', {}, el('input', { type: 'checkbox', name: 'compare', value: id }), ` ${id}`)));
    };
    procSel.addEventListener('change', drawCompare);
    drawCompare();
  }).catch((e) => submitMsg.replaceChildren(errorBox(e, 'Could not list the processes')));

  async function load() {
    try {
      const q = new URLSearchParams({ limit: '50' });
      if (cursor) q.set('cursor', cursor);
      const page = await api(`/runs?${q}`);
      if (disposed) return;
      runs = page.runs;
      listErrors.replaceChildren();
      next.disabled = !page.next_cursor;
      next.onclick = () => { cursors.push(cursor); cursor = page.next_cursor; load(); };
      prev.disabled = cursors.length === 0;
      tbody.replaceChildren(...runs.map((r) => el('tr', { 'data-run': r.id },
        el('td', { text: r.name }), el('td.mono', { text: r.id }), el('td', { text: r.status }),
        el('td.num', { text: String(r.samples) }), el('td.hide-narrow', { text: r.streams.join(', ') }), el('td', { text: when(r.created) }),
        el('td', {}, el('button', { type: 'button', text: 'Use', 'aria-label': `Submit a job on ${r.name}`, on: { click: () => { runSel.value = r.id; procSel.focus(); } } }), ' ',
          el('a', { href: `#/jobs?run=${encodeURIComponent(r.id)}`, text: 'jobs' })))));
      if (!runs.length) tbody.append(el('tr', {}, el('td', { colspan: 7, text: 'No runs yet: upload one above.' })));
      const keep = runSel.value || params.get('run') || '';
      const opts = runs.map((r) => el('option', { value: r.id, text: `${r.name} (${r.id.slice(-8)})` }));
      runSel.replaceChildren(...opts);
      mapRunSel.replaceChildren(el('option', { value: '', text: 'none' }), ...runs.map((r) => el('option', { value: r.id, text: `${r.name} (${r.id.slice(-8)})` })));
      if (keep && runs.some((r) => r.id === keep)) runSel.value = keep;
    } catch (e) {
      if (!disposed) listErrors.replaceChildren(errorBox(e, 'Could not list runs'));
    }
  }

  async function onUpload(ev) {
    ev.preventDefault();
    const f = file.files[0];
    if (!f) return;
    uploadMsg.replaceChildren();
    uploadBtn.disabled = true;
    progress.hidden = false; progress.value = 0;
    const onProgress = (done, total) => {
      progress.value = Math.round((100 * done) / total);
      progressText.textContent = `${bytes(done)} of ${bytes(total)}${done === total ? ' — importing…' : ''}`;
    };
    const runName = name.value.trim() || f.name.replace(/\.(bag|mcap|json)$/i, '');
    try {
      let summary;
      if (/\.json$/i.test(f.name) || f.type === 'application/json') {
        // A run document (POST /runs); the name field, when given, replaces the file's.
        let body = f;
        if (name.value.trim()) {
          const doc = JSON.parse(await f.text());
          doc.name = name.value.trim();
          body = JSON.stringify(doc);
        }
        summary = await upload('/runs', body, 'application/json', onProgress);
      } else {
        const q = new URLSearchParams({ name: runName });
        summary = await upload(`/runs/import?${q}`, f, 'application/octet-stream', onProgress);
      }
      progress.value = 100;
      progressText.textContent = 'done';
      uploadMsg.replaceChildren(el('p.notice', { role: 'status' }, 'Stored run ', el('strong', { text: summary.name }), ' ', el('span.mono', { text: summary.id }), ` (${summary.samples} samples).`));
      announce(`Uploaded run ${summary.name}`);
      uploadForm.reset();
      await load();
      runSel.value = summary.id;
    } catch (e) {
      progressText.textContent = '';
      progress.hidden = true;
      uploadMsg.replaceChildren(errorBox(e instanceof SyntaxError ? { message: `the JSON file does not parse: ${e.message}` } : e, 'Upload failed'));
    } finally {
      uploadBtn.disabled = false;
    }
  }

  async function onSubmit(ev) {
    ev.preventDefault();
    submitMsg.replaceChildren();
    const inputs = { run: runSel.value };
    if (mapRunSel.value) inputs.map_run = mapRunSel.value;
    if (variant.value) inputs.problem = { variant: variant.value };
    const body = { inputs };
    const compare = [...compareBox.querySelectorAll('input[name=compare]:checked')].map((c) => c.value);
    if (compare.length) body.compare = compare;
    if (gridOn.checked && procSel.value === 'sdpgd') body.grid = { cell_size: Number(cell.value) };
    if (maxSteps.value) body.horizon = { mode: 'truncate', max_steps: Number(maxSteps.value) };
    try {
      const job = await api(`/processes/${encodeURIComponent(procSel.value)}/execution`, { method: 'POST', json: body });
      announce(`Job ${job.jobID} accepted`);
      location.hash = `#/jobs/${encodeURIComponent(job.jobID)}`;
    } catch (e) {
      submitMsg.replaceChildren(errorBox(e, 'The server refused the job'));
    }
  }

  load();
  return { dispose() { disposed = true; } };
}
