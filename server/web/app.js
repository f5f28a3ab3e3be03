// The page's router: #/jobs, #/jobs/{id}, #/runs (hash routes, so the server serves one page).
import { askToken, token } from './api.js';
import { jobsView } from './jobs.js';
import { jobView } from './job.js';
import { runsView } from './runs.js';
import { el } from './format.js';

const view = document.getElementById('view');
let current = null; // { dispose() } of the shown view

function route() {
  const hash = location.hash || '#/jobs';
  const [path, qs] = hash.slice(1).split('?');
  const parts = path.split('/').filter(Boolean).map(decodeURIComponent);
  const params = new URLSearchParams(qs || '');
  if (current && current.dispose) current.dispose();
  view.replaceChildren();
  let section = parts[0] || 'jobs';
  if (section === 'jobs' && parts[1]) current = jobView(view, parts[1]);
  else if (section === 'jobs') current = jobsView(view, params);
  else if (section === 'runs') current = runsView(view, params);
  else {
    section = '';
    current = null;
    view.append(el('h1', { text: 'Not found' }), el('p', {}, 'No page here. ', el('a', { href: '#/jobs', text: 'Jobs' })));
  }
  for (const a of document.querySelectorAll('[data-nav]')) {
    if (a.dataset.nav === section) a.setAttribute('aria-current', 'page'); else a.removeAttribute('aria-current');
  }
}

function focusView() {
  // Move focus to the new content so keyboard and screen-reader users land on it.
  view.focus({ preventScroll: true });
}

window.addEventListener('hashchange', () => { route(); focusView(); });
document.getElementById('token-button').addEventListener('click', async () => {
  await askToken(token() ? 'Change or forget the token for this tab.' : 'Enter the bearer token, if this server requires one.');
  route();
});
route();
