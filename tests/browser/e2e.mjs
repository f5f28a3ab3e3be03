// End-to-end tests of sdpgd's browser view in Debian's headless Chromium (playwright-core
// drives /usr/bin/chromium; no browser is downloaded). Run by tests/browser/run.sh, which starts
// the servers and passes:
//   SDPGD_HTTP        the main server (one worker, so jobs queue behind each other)
//   SDPGD_TOKEN_HTTP  a server that requires the bearer token $SDPGD_TOKEN
//   SDPGD_SERVER_BIN, SDPGD_SERVER_PID, SDPGD_DATA  to restart the main server mid-job
//   RUN_JSON, SLOW_RUN_JSON, RECORDING (optional: a bag or MCAP file), SDPGD_ARTIFACTS
import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import { mkdtempSync, openSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { basename, join } from 'node:path';
import assert from 'node:assert/strict';

const env = process.env;
const ART = env.SDPGD_ARTIFACTS;
let HTTP = env.SDPGD_HTTP;
const FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
  '--disable-sync', '--disable-quic', '--no-first-run'];

const children = [];
const problems = []; // console errors and page errors, checked at the end
let step = 'start';
const log = (m) => console.log(`  [browser] ${m}`);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function apiJson(path, { method = 'GET', body, token, base = HTTP } = {}) {
  const headers = { Accept: 'application/json' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  if (token) headers.Authorization = `Bearer ${token}`;
  const r = await fetch(base + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await r.text();
  let doc = null;
  try { doc = JSON.parse(text); } catch { doc = text; }
  return { status: r.status, doc };
}

async function createRun(file, base = HTTP, token) {
  const r = await apiJson('/runs', { method: 'POST', body: JSON.parse(readFileSync(file, 'utf8')), base, token });
  assert.equal(r.status, 201, JSON.stringify(r.doc));
  return r.doc.id;
}

async function submit(body, process = 'sdpgd', base = HTTP, token) {
  const r = await apiJson(`/processes/${process}/execution`, { method: 'POST', body, base, token });
  assert.ok(r.status === 201, `submit: ${r.status} ${JSON.stringify(r.doc)}`);
  return r.doc.jobID;
}

async function waitStatus(id, want, timeoutMs = 120000, base = HTTP, token) {
  const end = Date.now() + timeoutMs;
  for (;;) {
    const r = await apiJson(`/jobs/${id}`, { base, token });
    if (r.status === 200 && want.includes(r.doc.status)) return r.doc;
    if (Date.now() > end) throw new Error(`job ${id} not ${want} in ${timeoutMs} ms: ${JSON.stringify(r.doc)}`);
    await sleep(200);
  }
}

/** Non-blank check of a PNG, decoded by the browser itself on a blank page. */
async function imageStats(context, png) {
  const p = await context.newPage();
  try {
    return await p.evaluate(async (b64) => {
      const blob = await (await fetch(`data:image/png;base64,${b64}`)).blob();
      const bmp = await createImageBitmap(blob);
      const c = new OffscreenCanvas(bmp.width, bmp.height);
      const ctx = c.getContext('2d');
      ctx.drawImage(bmp, 0, 0);
      const d = ctx.getImageData(0, 0, bmp.width, bmp.height).data;
      const counts = new Map();
      for (let i = 0; i < d.length; i += 4) {
        const k = ((d[i] >> 4) << 8) | ((d[i + 1] >> 4) << 4) | (d[i + 2] >> 4);
        counts.set(k, (counts.get(k) || 0) + 1);
      }
      const n = d.length / 4;
      return { width: bmp.width, height: bmp.height, colours: counts.size, dominant: Math.max(...counts.values()) / n };
    }, png.toString('base64'));
  } finally { await p.close(); }
}

async function screenshot(context, target, name) {
  const png = await target.screenshot(target.url ? { fullPage: true } : {});
  const path = join(ART, name);
  writeFileSync(path, png);
  const s = await imageStats(context, png);
  log(`screenshot ${path}: ${s.width}×${s.height}, ${s.colours} colours, dominant ${(100 * s.dominant).toFixed(1)} %`);
  assert.ok(s.width > 100 && s.height > 100, `${name} is tiny`);
  assert.ok(s.colours >= 12, `${name} looks blank: ${s.colours} colours`);
  assert.ok(s.dominant < 0.97, `${name} looks blank: ${(100 * s.dominant).toFixed(1)} % one colour`);
  return s;
}

/** Canvas pixels: how many are opaque, and a cheap checksum to tell layers apart. */
const canvasStats = (page, sel) => page.$eval(sel, (c) => {
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let opaque = 0, sum = 0;
  for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) { opaque++; sum = (sum + d[i] * 3 + d[i + 1] * 5 + d[i + 2] * 7) % 1000000007; }
  return { opaque, sum, width: c.width, height: c.height };
});

// Console errors a step causes on purpose: the refused connections while the server restarts,
// the 401s before the right token is given.
const EXPECTED = { restart: /ERR_CONNECTION_REFUSED|ERR_EMPTY_RESPONSE|ERR_CONNECTION_RESET|ERR_INCOMPLETE_CHUNKED_ENCODING|Failed to load resource/, token: /status of 401/ };
function watchPage(page, label) {
  page.on('console', (m) => {
    if (m.type() !== 'error' || (EXPECTED[step] && EXPECTED[step].test(m.text()))) return;
    problems.push(`${label} console (${step}): ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`${label} page error (${step}): ${e.message}`));
}

/** Record every status the job page shows, in order, inside the page (survives nothing but a reload). */
async function recordStatuses(page) {
  await page.evaluate(() => {
    window.__statuses = [];
    window.__loadMarker = Math.random();
    const seen = () => {
      const s = document.querySelector('.job-head')?.dataset.status;
      if (s && window.__statuses[window.__statuses.length - 1] !== s) window.__statuses.push(s);
    };
    new MutationObserver(seen).observe(document.getElementById('view'), { subtree: true, childList: true, attributes: true });
    seen();
  });
  return page.evaluate(() => window.__loadMarker);
}

async function startServer(port) {
  const child = spawn(env.SDPGD_SERVER_BIN, ['serve'], {
    env: { ...env, SDPGD_DATA_DIR: env.SDPGD_DATA, SDPGD_HTTP_ADDR: `127.0.0.1:${port}`, SDPGD_GRPC_ADDR: '127.0.0.1:0', SDPGD_WORKERS: '1', SDPGD_SHUTDOWN_GRACE_S: '1' },
    stdio: ['ignore', 'ignore', openSync(join(ART, 'browser-server-restarted.log'), 'a')],
  });
  children.push(child);
  for (let i = 0; i < 300; i++) {
    try { if ((await fetch(`http://127.0.0.1:${port}/readyz`)).ok) return child; } catch { /* not yet */ }
    await sleep(100);
  }
  throw new Error('restarted server not ready in 30 s');
}

function processGone(pid) {
  try { process.kill(pid, 0); return false; } catch { return true; }
}

async function main() {
  const userData = mkdtempSync(join(tmpdir(), 'sdpgd-chromium-'));
  const context = await chromium.launchPersistentContext(userData, {
    executablePath: '/usr/bin/chromium', headless: true, args: FLAGS, viewport: { width: 1280, height: 900 },
  });
  try {
    const page = context.pages()[0] || await context.newPage();
    watchPage(page, 'main');
    const eventRequests = [];
    page.on('request', (r) => { if (/\/jobs\/[^/]+\/events/.test(r.url())) eventRequests.push({ url: r.url(), lastEventId: r.headers()['last-event-id'] || null }); });

    // 1. The page at / (content negotiation), the job list, keyboard navigation.
    step = 'load';
    const resp = await page.goto(`${HTTP}/`);
    assert.match(resp.headers()['content-type'], /^text\/html/);
    await page.waitForSelector('h1:text("Jobs")');
    await page.waitForSelector('table tbody tr');
    const unlabelled = await page.$$eval('input, select', (els) => els.filter((e) => !(e.labels && e.labels.length) && !e.getAttribute('aria-label')).map((e) => e.id || e.name));
    assert.deepEqual(unlabelled, [], 'form controls without a label');
    await page.focus('[data-nav="runs"]');
    await page.keyboard.press('Enter');
    await page.waitForSelector('h1:text("Runs")');
    log('page served at / and navigable by keyboard');

    // 2. Upload a run (JSON) with progress; it shows in the list and in the submit form.
    step = 'upload';
    await page.setInputFiles('#upload-file', env.RUN_JSON);
    await page.fill('#upload-name', 'browser straight');
    await page.click('#upload-submit');
    await page.waitForSelector('#upload-result:has-text("Stored run")', { timeout: 60000 });
    assert.equal(await page.$eval('#upload-progress', (p) => p.value), 100);
    const runId = await page.$eval('#upload-result .mono', (e) => e.textContent);
    await page.waitForSelector(`tr[data-run="${runId}"]`);
    assert.equal(await page.$eval('#submit-run', (s) => s.value), runId, 'the uploaded run is selected for submission');
    log(`uploaded run ${runId} (JSON)`);
    if (env.RECORDING) {
      await page.setInputFiles('#upload-file', env.RECORDING);
      await page.fill('#upload-name', '');
      await page.click('#upload-submit');
      await page.waitForSelector('#upload-result:has-text("Stored run"), #upload-result .error-box', { timeout: 120000 });
      const text = await page.$eval('#upload-result', (e) => e.textContent);
      assert.match(text, /Stored run/, `recording upload: ${text}`);
      log(`uploaded ${basename(env.RECORDING)}: ${text.trim()}`);
      await page.selectOption('#submit-run', runId);
    }

    // 3. A slow job occupies the single worker, so the next one waits in `accepted`.
    step = 'slow job';
    const slowRun = await createRun(env.SLOW_RUN_JSON);
    const slowBody = JSON.parse(env.SLOW_JOB_BODY.replace('RUN', slowRun));
    const slow = await submit(slowBody);
    await waitStatus(slow, ['running']);
    log(`slow job ${slow} running`);

    // 4. Submit a job from the form (compare with the smoother, a grid) and watch it live.
    step = 'submit';
    await page.selectOption('#submit-process', 'sdpgd');
    await page.check('#submit-compare input[value="smoother"]');
    await page.check('#submit-grid');
    await page.fill('#submit-cell', '0.5');
    await page.click('#submit-job');
    await page.waitForURL(/#\/jobs\/[0-9a-f-]+$/);
    const jobId = decodeURIComponent(page.url().split('#/jobs/')[1]);
    await page.waitForSelector('.job-head[data-status]');
    const marker = await recordStatuses(page);
    assert.equal(await page.$eval('.job-head', (e) => e.dataset.status), 'accepted');
    log(`submitted ${jobId}: accepted behind the slow job`);

    // 5. A second tab cancels the running slow job from its page (and watches it end).
    step = 'cancel';
    const other = await context.newPage();
    watchPage(other, 'other');
    await other.goto(`${HTTP}/#/jobs/${slow}`);
    await other.waitForSelector('.job-head[data-status="running"]');
    await other.waitForSelector('#stream-state[data-state="open"]');
    await other.click('#cancel-job');
    await other.waitForSelector('.job-head[data-status="dismissed"]', { timeout: 60000 });
    const err = await other.$eval('#job-error', (e) => e.textContent);
    assert.match(err, /cancel/i, `cancelled job's error: ${err}`);
    assert.ok(await other.$eval('#cancel-job', (b) => b.hidden), 'no cancel button on a finished job');
    log(`cancelled ${slow} from its page: ${err.trim()}`);

    // 6. The first tab saw its job go accepted → running → successful with no reload.
    step = 'watch';
    await page.waitForSelector('.job-head[data-status="successful"]', { timeout: 180000 });
    const statuses = await page.evaluate(() => window.__statuses);
    assert.equal(await page.evaluate(() => window.__loadMarker), marker, 'the page was reloaded');
    assert.equal(statuses[0], 'accepted');
    assert.equal(statuses[statuses.length - 1], 'successful');
    assert.equal(await page.$eval('#job-progress', (p) => p.value), 100);
    log(`job page followed ${statuses.join(' → ')} live`);

    // 7. Profile and map: series, layers, cursor, keyboard, exports.
    step = 'results';
    await page.waitForSelector('#profile-chart path[data-series="sdpgd"]');
    const series = await page.$$eval('#profile-chart [data-series]', (e) => e.map((x) => x.dataset.series));
    for (const s of ['sdpgd', 'sdpgd-band', 'measured', 'smoother', 'truth']) assert.ok(series.includes(s), `profile lacks ${s}: ${series}`);
    const band = await page.$eval('#profile-chart path[data-series="sdpgd-band"]', (p) => p.getAttribute('d').length);
    assert.ok(band > 100, 'empty ±2σ band');
    await page.uncheck('#series-smoother');
    assert.equal(await page.$$eval('#profile-chart [data-series="smoother"]', (e) => e.length), 0, 'hiding a series');
    await page.check('#series-smoother');
    await page.hover('#profile-chart');
    assert.match(await page.$eval('#profile-readout', (e) => e.textContent), /m along/);

    await page.waitForSelector('#map-canvas');
    const elev = await canvasStats(page, '#map-canvas');
    assert.ok(elev.opaque > 50, `map almost empty: ${JSON.stringify(elev)}`);
    await page.check('input[name="map-layer"][value="uncertainty"]');
    assert.equal(await page.$eval('#map-canvas', (c) => c.dataset.layer), 'uncertainty');
    const unc = await canvasStats(page, '#map-canvas');
    assert.notEqual(unc.sum, elev.sum, 'the uncertainty layer looks like the elevation layer');
    await page.check('input[name="map-layer"][value="hits"]');
    const hits = await canvasStats(page, '#map-canvas');
    assert.notEqual(hits.sum, unc.sum, 'the hit-count layer looks like the uncertainty layer');
    assert.match(await page.$eval('#colourbar-title', (e) => e.textContent), /Hit count/);
    await page.check('input[name="map-layer"][value="elevation"]');
    await page.$eval('#map-canvas', (e) => e.scrollIntoView({ block: 'center' }));
    const mb = await page.$eval('#map-canvas', (e) => { const r = e.getBoundingClientRect(); return { x: r.x, y: r.y, w: r.width, h: r.height }; });
    // Hover along the middle until a filled cell is under the pointer (the track crosses it).
    let readout = '';
    for (const f of [0.5, 0.45, 0.55, 0.4, 0.6, 0.35, 0.65]) {
      await page.mouse.move(mb.x + mb.w * 0.5, mb.y + mb.h * f);
      readout = await page.$eval('#map-readout', (e) => e.textContent);
      if (/elevation/.test(readout)) break;
    }
    assert.match(readout, /elevation -?\d+\.\d+ m · σ \d/, `cell under the cursor: ${readout}`);
    await page.focus('#map-canvas');
    await page.keyboard.press('ArrowRight');
    await page.keyboard.press('ArrowRight');
    assert.match(await page.$eval('#map-readout', (e) => e.textContent), /^cell \(\d+, \d+\)/);
    await page.waitForSelector('#downloads button[data-output="grid.png"]');
    const [dl] = await Promise.all([page.waitForEvent('download'), page.click('#downloads button[data-output="grid.png"]')]);
    const dlPath = join(ART, 'browser-download-grid.png');
    await dl.saveAs(dlPath);
    assert.deepEqual([...readFileSync(dlPath).subarray(1, 4)].map((c) => String.fromCharCode(c)).join(''), 'PNG');
    const outputs = await page.$$eval('#downloads button[data-output]', (b) => b.map((x) => x.dataset.output));
    log(`profile series ${series.join(', ')}; layers elevation/uncertainty/hits differ; exports offered: ${outputs.join(', ')}`);
    await screenshot(context, page, 'browser-job.png');
    await screenshot(context, await page.$('#map'), 'browser-map.png');

    // 8. The job list: filters and paging, as GET /jobs.
    step = 'list';
    await page.goto(`${HTTP}/#/jobs?limit=1`);
    await page.waitForSelector('tbody tr[data-job]');
    const first = await page.$eval('tbody tr[data-job]', (r) => r.dataset.job);
    await page.click('button:text("Older →")');
    await page.waitForFunction((f) => { const r = document.querySelector('tbody tr[data-job]'); return r && r.dataset.job !== f; }, first);
    await page.click('button:text("← Newer")');
    await page.waitForFunction((f) => document.querySelector('tbody tr[data-job]')?.dataset.job === f, first);
    await page.goto(`${HTTP}/#/jobs`);
    await page.selectOption('#f-status', 'dismissed');
    await page.waitForFunction(() => [...document.querySelectorAll('tbody tr[data-job]')].length > 0
      && [...document.querySelectorAll('tbody tr[data-job]')].every((r) => r.dataset.status === 'dismissed'));
    assert.ok(await page.$(`tr[data-job="${slow}"]`), 'the cancelled job under status=dismissed');
    await page.selectOption('#f-status', '');
    await page.fill('#f-run', runId);
    await page.click('form.filters button[type=submit]');
    await page.waitForFunction((j) => { const rows = [...document.querySelectorAll('tbody tr[data-job]')]; return rows.length === 1 && rows[0].dataset.job === j; }, jobId);
    log('job list: paged with limit=1, filtered by status and run');

    // 9. Live list + SSE resume across a server restart: a job runs, the server stops and comes
    //    back on the same port; the page reconnects with Last-Event-ID and sees it through.
    step = 'restart';
    const slow2 = await submit(slowBody);
    await page.goto(`${HTTP}/#/jobs`);
    await page.fill('#f-run', '');
    await page.click('form.filters button[type=submit]');
    await page.waitForSelector(`tr[data-job="${slow2}"]`);
    await page.waitForSelector(`tr[data-job="${slow2}"][data-status="running"]`, { timeout: 60000 });
    log('job list showed the new job running without a reload');
    await page.goto(`${HTTP}/#/jobs/${slow2}`);
    await page.waitForSelector('#stream-state[data-state="open"]');
    await page.waitForFunction(() => document.getElementById('event-log').textContent.split('\n').length >= 3);
    const port = new URL(HTTP).port;
    const before = eventRequests.length;
    process.kill(Number(env.SDPGD_SERVER_PID), 'SIGTERM');
    for (let i = 0; i < 200 && !processGone(Number(env.SDPGD_SERVER_PID)); i++) await sleep(100);
    assert.ok(processGone(Number(env.SDPGD_SERVER_PID)), 'the server did not stop');
    await page.waitForSelector('#stream-state[data-state="reconnecting"]', { timeout: 30000 });
    const seenBefore = await page.$eval('#event-log', (e) => e.textContent.trim().split('\n').map((l) => Number(l.split(' ')[0])));
    await startServer(port);
    await page.waitForSelector('#stream-state[data-state="open"]', { timeout: 60000 });
    await page.waitForSelector('.job-head[data-status="running"]', { timeout: 60000 });
    const resumed = eventRequests.slice(before).filter((r) => r.lastEventId !== null);
    assert.ok(resumed.length > 0, `no reconnect sent Last-Event-ID: ${JSON.stringify(eventRequests.slice(before))}`);
    const lastSeen = Math.max(...seenBefore);
    assert.ok(resumed.every((r) => Number(r.lastEventId) >= lastSeen), `Last-Event-ID ${resumed.map((r) => r.lastEventId)} < ${lastSeen}`);
    await page.click('#cancel-job');
    await page.waitForSelector('.job-head[data-status="dismissed"]', { timeout: 60000 });
    const seqs = await page.$eval('#event-log', (e) => e.textContent.trim().split('\n').map((l) => Number(l.split(' ')[0])));
    const { doc: all } = await apiJson(`/jobs/${slow2}`);
    assert.equal(all.status, 'dismissed');
    for (let i = 1; i < seqs.length; i++) assert.equal(seqs[i], seqs[i - 1] + 1, `events not contiguous after the reconnect: ${seqs.join(',')}`);
    log(`SSE resumed after a restart with Last-Event-ID ${resumed[0].lastEventId} (events ${seqs[0]}…${seqs[seqs.length - 1]} contiguous); cancelled after the restart`);

    // 10. Dismiss from the job page: the job is gone.
    step = 'dismiss';
    page.once('dialog', (d) => d.accept());
    await page.click('#dismiss-job');
    await page.waitForURL(/#\/jobs$/);
    assert.equal((await apiJson(`/jobs/${slow2}`)).status, 404);
    log(`dismissed ${slow2}`);

    // 11. A tablet-sized window: nothing overflows sideways.
    step = 'tablet';
    await page.setViewportSize({ width: 768, height: 1024 });
    await page.goto(`${HTTP}/#/jobs/${jobId}`);
    await page.waitForSelector('#map-canvas');
    const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
    assert.ok(overflow <= 0, `the job page overflows a 768 px window by ${overflow} px`);
    await screenshot(context, page, 'browser-job-tablet.png');
    await page.setViewportSize({ width: 1280, height: 900 });
    await other.close();

    // 12. A server that requires a token: asked once, kept for the tab, used for SSE too.
    step = 'token';
    const T = env.SDPGD_TOKEN_HTTP;
    const tjob = await submit({ inputs: { run: await createRun(env.RUN_JSON, T, env.SDPGD_TOKEN) }, settings: { posterior: false } }, 'sdpgd', T, env.SDPGD_TOKEN);
    const tp = await context.newPage();
    watchPage(tp, 'token');
    await tp.goto(`${T}/`);
    await tp.waitForSelector('#token-dialog[open]');
    await tp.fill('#token-input', 'wrong');
    await tp.click('#token-dialog button[value="ok"]');
    await tp.waitForSelector('#token-reason:has-text("refused")');
    await tp.fill('#token-input', env.SDPGD_TOKEN);
    await tp.click('#token-dialog button[value="ok"]');
    await tp.waitForSelector(`tr[data-job="${tjob}"]`);
    await tp.reload();
    await tp.waitForSelector(`tr[data-job="${tjob}"]`);
    assert.equal(await tp.$('#token-dialog[open]'), null, 'asked for the token again after a reload');
    await tp.goto(`${T}/#/jobs/${tjob}`);
    await tp.waitForSelector('.job-head[data-status="successful"]', { timeout: 120000 });
    await tp.waitForSelector('#stream-state[data-state="done"]');
    log('token asked once, kept across a reload, sent on the event stream');
    await tp.close();

    step = 'end';
    assert.deepEqual(problems, [], 'console or page errors');
  } finally {
    await context.close();
    rmSync(userData, { recursive: true, force: true });
  }
}

try {
  await main();
  console.log('  [browser] all checks passed');
} catch (e) {
  console.error(`  [browser] FAILED at step "${step}": ${e && e.stack ? e.stack : e}`);
  if (problems.length) console.error(`  [browser] console/page errors:\n    ${problems.join('\n    ')}`);
  process.exitCode = 1;
} finally {
  for (const c of children) { c.kill('SIGTERM'); }
  await Promise.all(children.map((c) => new Promise((r) => (c.exitCode !== null ? r() : c.on('exit', r)))));
}
