// Coaching by pointer and by typed o and d: the path view's gestures go to the gesture stream
// (gesturestream.js: a Worker renewing the held gesture at 50 Hz over its own WebSocket), the
// received rate the session reports is shown while coaching, with a warning below what
// coaching needs.

import { feedback } from './feedback.js';
import { GestureStream } from './gesturestream.js';
import { READ_ONLY } from './lists.js';
import { PathView, PLANES } from './pathview.js';
import * as store from './store.js';
import { $, isCoach, state, token, view } from './state.js';

// Below 20 Hz the field lags the pointer by more than a telemetry period (and a held gesture
// lives on its 500 ms lease, gesture-worker.js): coaching needs at least this rate.
export const MIN_GESTURE_HZ = 20;
const RATE_GRACE_MS = 1500; // the rate is measured over the last second: judge it after this

/** r_m of the open session's coaching field (the radius drawn around the gesture). */
const sessionRadius = (session) => (session ? session.parameters.coupling.r_m : 0);

const f2 = (v) => v.map((x) => x.toFixed(2)).join(', ');

export const stream = new GestureStream({
  onStatus: () => renderStreamStatus(),
  onCounts: () => renderStreamStatus(),
  onRefused: (r) => {
    state.gestureErrors++;
    feedback(`Gesture refused: ${r.detail}${r.status ? ` (HTTP ${r.status})` : ''}`, 'error');
  },
});

export const pathView = new PathView($('#pathview'), {
  onGesture: (g) => {
    if (state.heldSince === null) state.heldSince = performance.now();
    stream.hold(g);
    renderStreamStatus(g);
  },
  onRelease: () => release(),
  mode: () => view.mode,
  radius: () => sessionRadius(state.session),
  canGesture: () => isCoach(),
  onRefused: () => {
    $('#gesture-status').textContent = state.sid ? 'Watching: drags do not coach (no coach token).' : 'Open a session first.';
  },
});

/** Open the stream of the selected session (again after the token changed). */
export function openStream() {
  if (state.sid && token()) stream.open(state.sid, token());
  else stream.close();
  renderStreamStatus();
}

let lastStatus = 0;
let lastGesture = null;
function renderStreamStatus(g) {
  const c = stream.counts;
  const now = performance.now();
  if (g) lastGesture = g;
  if (g && now - lastStatus < 200) return;
  lastStatus = now;
  const el = $('#gesture-status');
  if (stream.held) {
    const h = lastGesture;
    const what = h ? `o (${f2(h.o)}), d (${f2(h.d)}) · ` : '';
    el.textContent = `Streaming: ${what}${c.sent} sent${stream.ws === 'open' ? '' : ' (over REST: the stream socket is down)'}`;
  }
  renderRate();
}

/** Release whatever gesture is held (pointer or typed): the field switches off. */
export function release(force = false) {
  const was = stream.held;
  state.heldSince = null;
  if (state.typed) {
    state.typed = null;
    pathView.showGesture(null);
  }
  lastGesture = null;
  if (was || force) {
    stream.release(force);
    $('#gesture-status').textContent = `Released after ${stream.counts.sent} gesture messages. The field is off.`;
  }
  renderRate();
}

/** The received gesture rate (session state, measured by the service over the last second)
 * while coaching or while a gesture is held; a warning while held below MIN_GESTURE_HZ. */
export function renderRate() {
  const el = $('#gesture-rate');
  const s = state.session;
  const rate = s && Number.isFinite(s.gesture_rate_hz) ? s.gesture_rate_hz : null;
  const heldFor = state.heldSince === null ? 0 : performance.now() - state.heldSince;
  const show = !!s && (s.coaching !== 'off' || stream.held);
  el.hidden = !show;
  if (!show) return;
  const low = stream.held && heldFor > RATE_GRACE_MS && rate !== null && rate < MIN_GESTURE_HZ;
  el.dataset.state = low ? 'low' : 'ok';
  el.dataset.rate = rate === null ? '' : String(rate);
  const r = rate === null ? '?' : rate.toFixed(0);
  el.textContent = low
    ? `⚠ The service receives only ${r} gestures/s: coaching needs ${MIN_GESTURE_HZ}/s to follow the pointer. ` +
      'Close other tabs, hide the 3-D view, or use the typed gesture.'
    : `Gestures received: ${r}/s (coaching needs ${MIN_GESTURE_HZ}/s)`;
}

// --- typed o and d ---------------------------------------------------------------------------

function typedVector(prefix, dim) {
  const v = [];
  for (const k of ['x', 'y', 'z'].slice(0, dim)) {
    const raw = $(`#${prefix}-${k}`).value.trim();
    const x = Number(raw);
    if (raw === '' || !Number.isFinite(x)) throw new Error(`${prefix} ${k} must be a number (got “${raw}”)`);
    v.push(x);
  }
  return v;
}

function applyTyped(e) {
  e.preventDefault();
  if (!state.session) return feedback('Select or start a session first', 'warn');
  if (!isCoach()) return feedback(`Apply refused: ${READ_ONLY}`, 'error');
  const dim = state.session.task_dim;
  let o, d;
  try {
    o = typedVector('o', dim);
    d = typedVector('d', dim);
  } catch (err) {
    return feedback(`Apply refused: ${err.message}`, 'error');
  }
  const n = Math.hypot(...d);
  if (!(n > 1e-9)) return feedback('Apply refused: d must not be zero', 'error');
  const g = { kind: 'point', o, d: d.map((x) => x / n) };
  state.typed = g;
  state.heldSince = performance.now();
  const pad = (v) => [...v, 0, 0].slice(0, 3);
  pathView.showGesture({ o: pad(g.o), d: pad(g.d), mode: 'push' });
  lastGesture = g;
  stream.hold(g);
  $('#gesture-status').textContent = `Applying o (${f2(o)}), d (${f2(g.d)}) until Release (Esc).`;
  feedback('Typed gesture applied: renewed at 50 Hz until Release', 'ok');
}

/** Show the typed gesture's z inputs only for a 3-D task. */
export function setTypedDims(dim) {
  for (const id of ['#o-z', '#d-z']) $(id).closest('label').hidden = dim < 3;
}

$('#typed-form').addEventListener('submit', applyTyped);
$('#typed-release').addEventListener('click', () => release(true));

/** Remember the plane per session and show which is active. */
export function setPlane(plane, remember = true) {
  if (!plane || !PLANES[plane]) return;
  pathView.setPlane(plane);
  if (state.paths) pathView.setPaths(state.paths.original, state.paths.current);
  if (remember && state.sid) {
    view.planes[state.sid] = plane;
    store.updateView({ planes: view.planes });
  }
  for (const b of document.querySelectorAll('#plane-seg button')) b.classList.toggle('active', b.dataset.plane === plane);
}

export function setMode(mode) {
  store.updateView({ mode });
  for (const b of document.querySelectorAll('#mode-seg button')) b.classList.toggle('active', b.dataset.mode === mode);
}

/** The coaching view's tools: the plane, Push / Pull, Fit. */
export function initCoachView() {
  $('#plane-seg').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-plane]');
    if (b) setPlane(b.dataset.plane);
  });
  $('#mode-seg').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-mode]');
    if (b) setMode(b.dataset.mode);
  });
  $('#fit').addEventListener('click', () => {
    pathView.fit(true);
    pathView.render();
  });
}
