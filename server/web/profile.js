// The seabed profile along the track, as SVG: the measurement, the SDP-GD reconstruction with
// its ±2σ band, the `compare` baselines and the truth when the run carries it. All on one axis,
// seabed z (NED, positive down, so deeper is lower on the chart), over along-track distance.
import { el, svg, ticks, decimalsFor, num } from './format.js';

// Okabe–Ito colours.
const COLOURS = { sdpgd: '#0072B2', measured: '#6b6b6b', truth: '#000000', smoother: '#D55E00', 'sonar-slam': '#CC79A7', 'sonar-slam-prefiltered': '#009E73', other: '#E69F00' };
const finite = (v) => typeof v === 'number' && Number.isFinite(v);
const pick = (a, b) => (finite(a) ? a : b);

/**
 * The series of a result document (null without `profile`). Baselines are put on the same
 * axis with the profile's convention: seabed_z = vehicle_z + range; the smoother's depth row
 * is range − depth_offset, sonar-SLAM's `ranges` are ranges.
 */
export function profileSeries(doc) {
  const p = doc && doc.profile;
  if (!p || !Array.isArray(p.t) || !p.t.length) return null;
  const n = p.t.length;
  const along = new Array(n).fill(0);
  for (let k = 1; k < n; k++) {
    const d = Math.hypot(p.x[k] - p.x[k - 1], p.y[k] - p.y[k - 1]);
    along[k] = along[k - 1] + (Number.isFinite(d) ? d : 0);
  }
  const z = p.t.map((_, k) => pick(p.seabed_z_smoothed[k], p.seabed_z_predicted[k]));
  const sdS = p.seabed_z_smoothed_std, sdP = p.seabed_z_predicted_std;
  const sd = sdS || sdP ? p.t.map((_, k) => (finite(p.seabed_z_smoothed[k]) ? (sdS ? sdS[k] : null) : (sdP ? sdP[k] : null))) : null;
  const lines = [];
  if (Array.isArray(p.seabed_z_measured)) lines.push({ key: 'measured', label: 'measurement', values: p.seabed_z_measured, points: true });
  lines.push({ key: 'sdpgd', label: `${doc.method || 'sdpgd'} reconstruction`, values: z, band: sd });
  const d = Array.isArray(doc.row_names) ? doc.row_names.indexOf('depth') : -1;
  for (const [method, c] of Object.entries(doc.compare || {})) {
    let values = null;
    if (c && Array.isArray(c.ranges)) values = p.t.map((_, k) => (finite(c.ranges[k]) && finite(p.vehicle_z[k]) ? p.vehicle_z[k] + c.ranges[k] : null));
    else if (c && Array.isArray(c.predicted) && d >= 0 && finite(doc.depth_offset)) {
      values = p.t.map((_, k) => {
        const r = c.predicted[k] && c.predicted[k][d];
        return finite(r) && finite(p.vehicle_z[k]) ? p.vehicle_z[k] + r + doc.depth_offset : null;
      });
    }
    if (values) lines.push({ key: method, label: method, values, dashed: true });
  }
  if (Array.isArray(p.seabed_z_truth)) lines.push({ key: 'truth', label: 'truth', values: p.seabed_z_truth });
  return { t: p.t, x: p.x, y: p.y, along, lines };
}

/** Draw the profile into `root`; returns the series (for tests and the map). */
export function drawProfile(root, doc) {
  const s = profileSeries(doc);
  if (!s) {
    root.append(el('p.notice', { text: 'This result has no seabed profile (the problem has no depth row, or the job was not on a run).' }));
    return null;
  }
  const shown = new Set(s.lines.map((l) => l.key));
  const W = 960, H = 400, M = { l: 70, r: 16, t: 14, b: 48 };
  const chart = svg('svg', { class: 'chart', viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-labelledby': 'profile-title profile-desc', id: 'profile-chart' });
  const readout = el('div.readout', { id: 'profile-readout', 'aria-live': 'off' });
  const legend = el('div.legend', { role: 'group', 'aria-label': 'Series shown' });
  for (const l of s.lines) {
    const id = `series-${l.key}`;
    const box = el('input', { type: 'checkbox', id, checked: true, on: { change: () => { if (box.checked) shown.add(l.key); else shown.delete(l.key); render(); } } });
    const sw = el('span.swatch'); sw.style.background = COLOURS[l.key] || COLOURS.other;
    legend.append(el('label', { for: id }, box, sw, l.label + (l.band ? ' (±2σ band)' : '')));
  }
  const summary = stats(s);
  root.append(
    el('figure', {},
      el('h3.visually-hidden', { id: 'profile-title', text: 'Seabed profile along the track' }),
      legend, chart, readout,
      el('figcaption', { id: 'profile-desc' },
        'Seabed depth z (m, NED: positive down, deeper lower) over distance along the track. ',
        summary)));

  function render() {
    const vis = s.lines.filter((l) => shown.has(l.key));
    let lo = Infinity, hi = -Infinity;
    for (const l of vis) for (let k = 0; k < l.values.length; k++) {
      const v = l.values[k];
      if (!finite(v)) continue;
      const w = l.band && finite(l.band[k]) ? 2 * l.band[k] : 0;
      lo = Math.min(lo, v - w); hi = Math.max(hi, v + w);
    }
    if (!(hi > lo)) { lo = (finite(lo) ? lo : 0) - 1; hi = lo + 2; }
    const pad = (hi - lo) * 0.05; lo -= pad; hi += pad;
    const x0 = s.along[0], x1 = Math.max(s.along[s.along.length - 1], x0 + 1e-9);
    const X = (a) => M.l + ((a - x0) / (x1 - x0)) * (W - M.l - M.r);
    const Y = (z) => M.t + ((z - lo) / (hi - lo)) * (H - M.t - M.b); // z down → lower on screen
    chart.replaceChildren();
    const gx = ticks(x0, x1, 10), gy = ticks(lo, hi, 6);
    const dx = decimalsFor(gx), dy = decimalsFor(gy);
    chart.append(svg('g', { class: 'grid' },
      gx.map((v) => svg('line', { x1: X(v), x2: X(v), y1: M.t, y2: H - M.b })),
      gy.map((v) => svg('line', { x1: M.l, x2: W - M.r, y1: Y(v), y2: Y(v) }))));
    chart.append(svg('g', { class: 'axis' },
      svg('line', { x1: M.l, x2: W - M.r, y1: H - M.b, y2: H - M.b }),
      svg('line', { x1: M.l, x2: M.l, y1: M.t, y2: H - M.b }),
      gx.map((v) => svg('text', { x: X(v), y: H - M.b + 18, 'text-anchor': 'middle' }, v.toFixed(dx))),
      gy.map((v) => svg('text', { x: M.l - 6, y: Y(v) + 4, 'text-anchor': 'end' }, v.toFixed(dy))),
      svg('text', { x: (M.l + W - M.r) / 2, y: H - 6, 'text-anchor': 'middle' }, 'distance along track (m)'),
      svg('text', { x: 16, y: (M.t + H - M.b) / 2, transform: `rotate(-90 16 ${(M.t + H - M.b) / 2})`, 'text-anchor': 'middle' }, 'seabed z (m, down)')));
    for (const l of vis) {
      const colour = COLOURS[l.key] || COLOURS.other;
      if (l.band) chart.append(svg('path', { d: bandPath(s.along, l.values, l.band, X, Y), fill: colour, 'fill-opacity': 0.18, stroke: 'none', 'data-series': `${l.key}-band` }));
      if (l.points) {
        const g = svg('g', { fill: colour, 'data-series': l.key });
        const step = Math.max(1, Math.floor(l.values.length / 1500));
        for (let k = 0; k < l.values.length; k += step) if (finite(l.values[k])) g.append(svg('circle', { cx: X(s.along[k]), cy: Y(l.values[k]), r: 1.6 }));
        chart.append(g);
      } else {
        chart.append(svg('path', { d: linePath(s.along, l.values, X, Y), fill: 'none', stroke: colour, 'stroke-width': l.key === 'sdpgd' ? 2.2 : 1.6, 'stroke-dasharray': l.dashed ? '6 4' : null, 'data-series': l.key }));
      }
    }
    const cursor = svg('line', { x1: 0, x2: 0, y1: M.t, y2: H - M.b, stroke: '#1b1f24', 'stroke-width': 1, visibility: 'hidden' });
    chart.append(cursor);
    chart.onpointermove = (e) => {
      const r = chart.getBoundingClientRect();
      const px = ((e.clientX - r.left) / r.width) * W;
      const a = x0 + ((px - M.l) / (W - M.l - M.r)) * (x1 - x0);
      let k = 0;
      while (k < s.along.length - 1 && s.along[k + 1] < a) k++;
      cursor.setAttribute('x1', X(s.along[k])); cursor.setAttribute('x2', X(s.along[k])); cursor.setAttribute('visibility', 'visible');
      readout.textContent = `t ${num(s.t[k], 2)} s · ${num(s.along[k], 1)} m along · ` +
        vis.map((l) => `${l.label} ${num(l.values[k], 3)}${l.band && finite(l.band[k]) ? ` ± ${num(2 * l.band[k], 3)}` : ''}`).join(' · ');
    };
    chart.onpointerleave = () => { cursor.setAttribute('visibility', 'hidden'); };
  }
  render();
  return s;
}

function linePath(xs, ys, X, Y) {
  let d = '', pen = false;
  for (let k = 0; k < ys.length; k++) {
    if (!finite(ys[k])) { pen = false; continue; }
    d += `${pen ? 'L' : 'M'}${X(xs[k]).toFixed(1)},${Y(ys[k]).toFixed(1)}`;
    pen = true;
  }
  return d;
}

function bandPath(xs, ys, sd, X, Y) {
  // One closed polygon per run of finite values.
  let d = '';
  let k = 0;
  while (k < ys.length) {
    while (k < ys.length && !(finite(ys[k]) && finite(sd[k]))) k++;
    const start = k;
    while (k < ys.length && finite(ys[k]) && finite(sd[k])) k++;
    if (k - start < 2) continue;
    let up = '', down = '';
    for (let i = start; i < k; i++) up += `${i === start ? 'M' : 'L'}${X(xs[i]).toFixed(1)},${Y(ys[i] - 2 * sd[i]).toFixed(1)}`;
    for (let i = k - 1; i >= start; i--) down += `L${X(xs[i]).toFixed(1)},${Y(ys[i] + 2 * sd[i]).toFixed(1)}`;
    d += `${up}${down}Z`;
  }
  return d;
}

/** A sentence with the RMS difference of each line from the truth (or the measurement). */
function stats(s) {
  const ref = s.lines.find((l) => l.key === 'truth') || s.lines.find((l) => l.key === 'measured');
  if (!ref) return '';
  const parts = [];
  for (const l of s.lines) {
    if (l === ref || l.key === 'measured') continue;
    let sum = 0, n = 0;
    for (let k = 0; k < l.values.length; k++) {
      const a = l.values[k], b = ref.values[k];
      if (finite(a) && finite(b)) { sum += (a - b) ** 2; n++; }
    }
    if (n) parts.push(`${l.label} ${num(Math.sqrt(sum / n), 3)} m`);
  }
  return parts.length ? `RMS difference from the ${ref.label}: ${parts.join(', ')}.` : '';
}
