// The seabed grid as a map (canvas): elevation, uncertainty and hit-count layers, a colour bar,
// the track drawn over it, the cell under the cursor (or under the keyboard's cell cursor).
// Grid convention (estimator::grid): cell (i, j) has centre (x_min + (i+½)·cell, y_min + (j+½)·cell)
// and index j·nx + i; x, y are the run's NED north and east.
import { el, num, ticks, decimalsFor } from './format.js';

const RAMPS = {
  // viridis (as grid.png): shallow dark → deep yellow
  viridis: [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
  // inferno-like: certain dark → uncertain bright
  inferno: [[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]],
  // light → dark blue for counts
  blues: [[239, 243, 255], [189, 215, 231], [107, 174, 214], [33, 113, 181], [8, 48, 107]],
};
export const LAYERS = {
  elevation: { label: 'Elevation (seabed z, m, down)', field: 'elevation', ramp: 'viridis', unit: 'm' },
  uncertainty: { label: 'Uncertainty (σ, m)', field: 'uncertainty', ramp: 'inferno', unit: 'm' },
  hits: { label: 'Hit count (soundings per cell)', field: 'hits', ramp: 'blues', unit: '' },
};

function colour(ramp, t) {
  const s = RAMPS[ramp];
  const u = Math.min(1, Math.max(0, t)) * (s.length - 1);
  const i = Math.min(Math.floor(u), s.length - 2), f = u - i;
  return s[i].map((c, ch) => Math.round(c + f * (s[i + 1][ch] - c)));
}

const finite = (v) => typeof v === 'number' && Number.isFinite(v);

/** Draw the map of `doc.grid` into `root`, with `track` ({x, y}) over it. */
export function drawMap(root, doc, track) {
  const g = doc.grid;
  if (!g || !g.nx || !g.ny) {
    root.append(el('p.notice', { text: doc.grid_error ? `No grid: ${doc.grid_error}` : 'This job made no grid (submit it with a grid cell size).' }));
    return null;
  }
  const state = { layer: 'elevation', orient: g.nx >= g.ny ? 'north-right' : 'north-up', cell: null };
  const canvas = el('canvas.map', { id: 'map-canvas', tabindex: 0, role: 'img', 'aria-describedby': 'map-help' });
  const bar = el('canvas', { width: 24, height: 220, 'aria-hidden': 'true' });
  const barLabels = el('div.colourbar-labels');
  const barTitle = el('div', { id: 'colourbar-title' });
  const readout = el('div.readout', { id: 'map-readout', 'aria-live': 'polite' }, 'Point at a cell, or focus the map and use the arrow keys.');
  const radios = el('fieldset.layers', {}, el('legend', { text: 'Layer' }),
    Object.entries(LAYERS).map(([k, L]) => el('label', {},
      el('input', { type: 'radio', name: 'map-layer', value: k, checked: k === state.layer, on: { change: () => { state.layer = k; render(); } } }), ` ${L.label}`)));
  const orient = el('select', { id: 'map-orient', on: { change: () => { state.orient = orient.value; render(); } } },
    el('option', { value: 'north-up', text: 'North (x) up' }), el('option', { value: 'north-right', text: 'North (x) right' }));
  orient.value = state.orient;
  const showTrack = el('input', { type: 'checkbox', id: 'map-track', checked: true, on: { change: () => render() } });
  root.append(
    el('div.layers', {}, radios, el('div', {}, el('label', { for: 'map-orient', text: 'Orientation ' }), orient),
      el('label', { for: 'map-track' }, showTrack, ' Track')),
    el('div.map-wrap', {}, canvas, el('div.colourbar', { role: 'group', 'aria-labelledby': 'colourbar-title' }, barTitle, el('div.map-wrap', {}, bar, barLabels))),
    readout,
    el('p.hint', { id: 'map-help', text: `Grid ${g.nx} × ${g.ny} cells of ${g.cell_size} m from (${num(g.x_min, 1)}, ${num(g.y_min, 1)}); empty cells are transparent. Arrow keys move the cell cursor.` }));

  const values = (layer) => g[LAYERS[layer].field] || [];
  const range = (vals) => {
    let lo = Infinity, hi = -Infinity;
    for (const v of vals) if (finite(v) && !(state.layer === 'hits' && v === 0)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (!finite(lo)) return [0, 1];
    return hi > lo ? [lo, hi] : [lo, lo + 1];
  };
  // Screen geometry: columns × rows of cells and the cell → screen mapping.
  const geom = () => {
    const northUp = state.orient === 'north-up';
    const cols = northUp ? g.ny : g.nx, rows = northUp ? g.nx : g.ny;
    const maxW = Math.max(240, Math.min(900, (root.clientWidth || 900) - 140)), maxH = 640;
    const s = Math.max(1, Math.min(Math.floor(maxW / cols), Math.floor(maxH / rows)) || 1);
    // (i, j) → (column, row); north-right is a rotation of north-up (x right, y down), never a mirror.
    const toScreen = northUp ? (i, j) => [j, g.nx - 1 - i] : (i, j) => [i, j];
    const toCell = northUp ? (c, r) => [g.nx - 1 - r, c] : (c, r) => [c, r];
    const worldToPx = northUp
      ? (x, y) => [((y - g.y_min) / g.cell_size) * s, (g.nx - (x - g.x_min) / g.cell_size) * s]
      : (x, y) => [((x - g.x_min) / g.cell_size) * s, ((y - g.y_min) / g.cell_size) * s];
    return { cols, rows, s, toScreen, toCell, worldToPx };
  };

  function render() {
    const G = geom();
    const vals = values(state.layer);
    const [lo, hi] = range(vals);
    const ramp = LAYERS[state.layer].ramp;
    const img = new ImageData(G.cols, G.rows);
    for (let j = 0; j < g.ny; j++) for (let i = 0; i < g.nx; i++) {
      const v = vals[j * g.nx + i];
      const filled = finite(g.elevation[j * g.nx + i]);
      if (!filled || !finite(v)) continue;
      const [c, r] = G.toScreen(i, j);
      const o = 4 * (r * G.cols + c);
      const rgb = colour(ramp, (v - lo) / (hi - lo));
      img.data[o] = rgb[0]; img.data[o + 1] = rgb[1]; img.data[o + 2] = rgb[2]; img.data[o + 3] = 255;
    }
    const off = document.createElement('canvas');
    off.width = G.cols; off.height = G.rows;
    off.getContext('2d').putImageData(img, 0, 0);
    canvas.width = G.cols * G.s; canvas.height = G.rows * G.s;
    const ctx = canvas.getContext('2d');
    ctx.imageSmoothingEnabled = false;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.drawImage(off, 0, 0, canvas.width, canvas.height);
    if (showTrack.checked && track) {
      ctx.lineWidth = 2; ctx.strokeStyle = '#ffffff';
      strokeTrack(ctx, track, G, 4);
      ctx.lineWidth = 2; ctx.strokeStyle = '#d62728';
      strokeTrack(ctx, track, G, 2);
    }
    if (state.cell) {
      const [c, r] = G.toScreen(state.cell[0], state.cell[1]);
      ctx.lineWidth = 2; ctx.strokeStyle = '#000'; ctx.strokeRect(c * G.s + 1, r * G.s + 1, G.s - 2, G.s - 2);
      ctx.strokeStyle = '#fff'; ctx.lineWidth = 1; ctx.strokeRect(c * G.s + 2.5, r * G.s + 2.5, G.s - 5, G.s - 5);
    }
    canvas.setAttribute('aria-label', `Seabed grid map, ${LAYERS[state.layer].label}, from ${num(lo, 3)} to ${num(hi, 3)}`);
    canvas.dataset.layer = state.layer;
    drawBar(lo, hi, ramp);
  }

  function strokeTrack(ctx, t, G, width) {
    ctx.lineWidth = width;
    ctx.beginPath();
    let pen = false;
    for (let k = 0; k < t.x.length; k++) {
      if (!finite(t.x[k]) || !finite(t.y[k])) { pen = false; continue; }
      const [px, py] = G.worldToPx(t.x[k], t.y[k]);
      if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
      pen = true;
    }
    ctx.stroke();
  }

  function drawBar(lo, hi, ramp) {
    bar.height = Math.max(120, Math.min(220, canvas.height));
    barLabels.style.height = `${bar.height}px`;
    const ctx = bar.getContext('2d');
    for (let y = 0; y < bar.height; y++) {
      const [r, gg, b] = colour(ramp, 1 - y / (bar.height - 1));
      ctx.fillStyle = `rgb(${r},${gg},${b})`;
      ctx.fillRect(0, y, bar.width, 1);
    }
    const L = LAYERS[state.layer];
    barTitle.textContent = L.label;
    const tk = ticks(lo, hi, 5);
    const d = state.layer === 'hits' ? 0 : decimalsFor(tk);
    barLabels.replaceChildren(el('div', { text: `${hi.toFixed(d)} ${L.unit}` }), el('div', { text: '…' }), el('div', { text: `${lo.toFixed(d)} ${L.unit}` }));
  }

  function describe(i, j) {
    const k = j * g.nx + i;
    const x = g.x_min + (i + 0.5) * g.cell_size, y = g.y_min + (j + 0.5) * g.cell_size;
    const e = g.elevation[k];
    readout.textContent = `cell (${i}, ${j}) · x ${num(x, 2)} m, y ${num(y, 2)} m · ` +
      (finite(e) ? `elevation ${num(e, 3)} m · σ ${num(g.uncertainty[k], 3)} m · hits ${g.hits[k]}` : 'empty');
  }

  canvas.addEventListener('pointermove', (ev) => {
    const G = geom();
    const r = canvas.getBoundingClientRect();
    const c = Math.floor(((ev.clientX - r.left) / r.width) * G.cols), row = Math.floor(((ev.clientY - r.top) / r.height) * G.rows);
    if (c < 0 || row < 0 || c >= G.cols || row >= G.rows) return;
    const [i, j] = G.toCell(c, row);
    describe(i, j);
  });
  canvas.addEventListener('keydown', (ev) => {
    const G = geom();
    const moves = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, -1], ArrowDown: [0, 1] };
    const m = moves[ev.key];
    if (!m) return;
    ev.preventDefault();
    let [c, r] = state.cell ? G.toScreen(...state.cell) : [Math.floor(G.cols / 2), Math.floor(G.rows / 2)];
    if (state.cell) { c = Math.min(G.cols - 1, Math.max(0, c + m[0])); r = Math.min(G.rows - 1, Math.max(0, r + m[1])); }
    state.cell = G.toCell(c, r);
    describe(...state.cell);
    render();
  });
  render();
  return { setLayer(k) { state.layer = k; render(); } };
}
