// dmp-coach dashboard: robots and sessions, the Meshcat view, live plots, coaching by pointer,
// controls, and the connection state. Talks to the API of docs/architecture.md only.

import './style.css';
import { api, ApiError } from './api.js';
import { Charts, couplingNorm } from './charts.js';
import { PathView, PLANES } from './pathview.js';
import { SessionSocket } from './socket.js';
import * as store from './store.js';

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

const POLL_ROBOTS_MS = 2000;
const POLL_SESSIONS_MS = 2000;
const POLL_SESSION_MS = 1000; // only while the WebSocket does not push the session state
const STATE_STALE_MS = 5000; // the WebSocket pushes it once a second; poll only if it stays silent
const POLL_PATH_MS = 1000;
const POLL_BEHAVIOURS_MS = 5000;
const TELEMETRY_STALE_MS = 2000;
const REST_GESTURE_MS = 100; // gestures over REST (no stream) at 10 Hz

// The API's objects are read exactly as docs/architecture.md and server/api/schemas.py define
// them: robots {robot_id, model, paper_coupling, session_id, ...}, sessions (SessionState)
// {session_id, robot_id, parameters.coupling, ...}, behaviours {id, name, robot_model, ...}.

/** r_m of the open session's coaching field (the radius drawn around the gesture). */
const sessionRadius = (session) => (session ? session.parameters.coupling.r_m : 0);

// --- state -----------------------------------------------------------------------------------

const view = store.getView();
if (!view.planes) view.planes = {};

const state = {
  apiOk: null,
  robots: [],
  robotsLoaded: false,
  sessions: [],
  behaviours: [],
  sid: null,
  session: null,
  socket: null,
  ws: { state: 'idle', attempt: 0 },
  telemetry: null,
  telemetryAt: 0,
  telemetryCount: 0,
  gesturesSent: 0,
  gestureErrors: 0,
  lastVersion: null,
  paths: null,
  stateAt: -Infinity, // when the WebSocket last pushed the session state
  socketEverOpen: false, // per session: the next open is a reconnection
  tokenRejected: false, // per session: reported once
  wsRole: null,
};

const token = () => store.getToken(state.sid);

// --- feedback --------------------------------------------------------------------------------

let toastTimer = 0;
let lastToast = { text: '', at: 0 };
let feedbackCount = 0; // activity lines ever written (each line's data-seq)

function feedback(text, kind = 'ok') {
  const now = performance.now();
  if (text === lastToast.text && now - lastToast.at < 2000) return; // no storm of equal messages
  lastToast = { text, at: now };
  const toast = $('#toast');
  toast.textContent = text;
  toast.className = `show ${kind}`;
  toast.dataset.kind = kind;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (toast.className = ''), kind === 'error' ? 6000 : 3000);
  const li = document.createElement('li');
  li.className = kind;
  li.dataset.kind = kind;
  li.dataset.seq = String(++feedbackCount);
  const time = new Date().toLocaleTimeString();
  li.innerHTML = `<time>${time}</time> `;
  li.appendChild(document.createTextNode(text));
  const log = $('#activity');
  log.prepend(li);
  while (log.children.length > 60) log.lastChild.remove();
}

function errorText(err) {
  if (err instanceof ApiError) return err.status ? `${err.detail} (HTTP ${err.status})` : err.detail;
  return String(err && err.message ? err.message : err);
}

/** Run one user action with a busy button, then report success or the API's refusal. */
async function act(label, button, fn, { ok } = {}) {
  if (button) {
    button.classList.add('busy');
    button.disabled = true;
  }
  try {
    const result = await fn();
    feedback(typeof ok === 'function' ? ok(result) : ok || `${label}: done`, 'ok');
    return result;
  } catch (err) {
    feedback(`${label} refused: ${errorText(err)}`, 'error');
    return undefined;
  } finally {
    if (button) {
      button.classList.remove('busy');
      button.disabled = false;
    }
  }
}

// --- indicators ------------------------------------------------------------------------------

function setIndicator(id, st, text, title = '') {
  const el = $(id);
  el.dataset.state = st;
  $('b', el).textContent = text;
  el.title = title;
}

function renderApiIndicator() {
  if (state.apiOk === null) setIndicator('#ind-api', 'unknown', '…');
  else if (state.apiOk) setIndicator('#ind-api', 'ok', 'ok');
  else setIndicator('#ind-api', 'down', 'unreachable', 'the API does not answer; retrying');
}

function renderWsIndicator() {
  const ws = state.ws;
  if (!state.sid) return setIndicator('#ind-ws', 'idle', 'no session');
  if (ws.state === 'open') {
    const stale = performance.now() - state.telemetryAt > TELEMETRY_STALE_MS;
    if (state.telemetryCount && stale) return setIndicator('#ind-ws', 'warn', 'stalled', 'connected, but no telemetry lately');
    if (!state.telemetryCount && stale) return setIndicator('#ind-ws', 'warn', 'waiting', 'connected, waiting for telemetry');
    return setIndicator('#ind-ws', 'ok', 'live', 'telemetry streaming');
  }
  if (ws.state === 'connecting' || ws.state === 'reconnecting') return setIndicator('#ind-ws', 'warn', 'connecting…');
  const secs = ws.retryInMs ? ` in ${(ws.retryInMs / 1000).toFixed(1)} s` : '';
  setIndicator('#ind-ws', 'down', `disconnected · retry${secs}`, `attempt ${ws.attempt}; exponential backoff`);
}

/** The latest telemetry while it is fresh (robot there, stream flowing), else null. */
function freshTelemetry() {
  return state.telemetry && performance.now() - state.telemetryAt < TELEMETRY_STALE_MS ? state.telemetry : null;
}

function robotStatus() {
  const s = state.session;
  if (!s) return null;
  const t = freshTelemetry();
  if (!t && state.apiOk === false) return 'unknown'; // nobody to ask
  let st = t ? t.robot : s.robot;
  if (state.robotsLoaded && state.apiOk && !state.robots.some((r) => r.robot_id === s.robot_id && r.alive)) st = 'gone';
  return st;
}

function renderRobotIndicator() {
  const s = state.session;
  if (!s) return setIndicator('#ind-robot', 'unknown', '—');
  const st = robotStatus();
  if (st === 'alive') setIndicator('#ind-robot', 'ok', `${s.robot_id} live`);
  else if (st === 'unknown') setIndicator('#ind-robot', 'unknown', `${s.robot_id} ?`, 'the API is unreachable: robot state unknown');
  else if (st === 'gone') setIndicator('#ind-robot', 'down', `${s.robot_id} disconnected`, 'the robot left the fabric (liveliness lost)');
  else setIndicator('#ind-robot', 'warn', `waiting for ${s.robot_id}`);
  $('#ind-robot').dataset.robot = st;
  document.body.classList.toggle('robot-gone', st === 'gone');
}

function renderRole() {
  const el = $('#role');
  if (!state.sid) {
    el.dataset.role = 'none';
    el.textContent = 'no session';
  } else if (token()) {
    el.dataset.role = 'coach';
    el.textContent = 'Coach';
    el.title = 'you hold this session\'s coach token';
  } else {
    el.dataset.role = 'watcher';
    el.textContent = 'Watching (read-only)';
    el.title = 'without the coach token the service refuses changes';
  }
  $('#claim-form').hidden = !(state.sid && !token());
  document.body.classList.toggle('watcher', !!state.sid && !token());
}

// --- robots, behaviours, sessions lists -------------------------------------------------------

function esc(s) {
  return String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]);
}

function renderRobots() {
  const ul = $('#robot-list');
  if (!state.robots.length) {
    ul.innerHTML = `<li class="empty">${state.apiOk === false ? 'API unreachable.' : 'No live robot. Start one with <code>dmp-coach sim</code>.'}</li>`;
  } else {
    ul.innerHTML = state.robots
      .map((r) => {
        const rid = r.robot_id;
        const sess = r.session_id || state.sessions.find((s) => s.robot_id === rid);
        const about = r.model ? `${esc(r.model)} · ${esc(r.n_joints)} joints` : 'model unknown (no answer yet)';
        return `<li class="robot" data-robot="${esc(rid)}" data-testid="robot-${esc(rid)}">
          <i class="dot ${r.alive ? 'ok' : 'down'}"></i><b>${esc(rid)}</b> <span class="muted">${about}</span>
          ${sess ? `<span class="tag">in session</span>` : ''}</li>`;
      })
      .join('');
  }
  // The form's robot choice, keeping the current selection.
  const sel = $('#f-robot');
  const prev = sel.value;
  const ids = state.robots.map((r) => r.robot_id);
  const same = ids.length === sel.options.length && ids.every((id, i) => sel.options[i].value === id);
  if (!same) {
    sel.innerHTML = state.robots
      .map((r) => `<option value="${esc(r.robot_id)}">${esc(r.robot_id)} (${esc(r.model)})</option>`)
      .join('');
    if (ids.includes(prev)) sel.value = prev;
    else if (ids.length) onRobotChosen();
  }
  $('#f-submit').disabled = !ids.length;
}

/** The robot chosen in the start form (undefined when none is listed). */
function chosenRobot() {
  return state.robots.find((r) => r.robot_id === $('#f-robot').value);
}

function onRobotChosen() {
  fillCouplingDefaults(chosenRobot());
  renderBehaviourChoice();
}

function fillCouplingDefaults(robot) {
  const c = robot && robot.paper_coupling; // null while the robot's model is unknown
  if (!c) return;
  const round = (v) => (Number.isFinite(v) ? Number(v.toPrecision(6)) : '');
  $('#f-gamma').value = round(c.gamma);
  $('#f-eta').value = round(c.eta);
  $('#f-rm').value = round(c.r_m);
  $('#f-beta').value = round(c.beta);
}

function renderBehaviourChoice() {
  const robot = chosenRobot();
  const sel = $('#f-behaviour');
  const prev = sel.value;
  const fits = state.behaviours.filter((b) => !robot || b.robot_model === robot.model);
  sel.innerHTML =
    '<option value="">its demonstration (learned)</option>' +
    fits.map((b) => `<option value="${esc(b.id)}">saved: ${esc(b.name)}</option>`).join('');
  if (fits.some((b) => b.id === prev)) sel.value = prev;
}

function renderBehaviours() {
  const ul = $('#behaviour-list');
  if (!state.behaviours.length) {
    ul.innerHTML = '<li class="empty">None saved yet.</li>';
  } else {
    const model = state.session && state.session.model;
    ul.innerHTML = state.behaviours
      .map((b) => {
        const fits = !model || b.robot_model === model;
        return `<li class="behaviour" data-bid="${esc(b.id)}" data-name="${esc(b.name)}">
          <div><b>${esc(b.name)}</b> <span class="muted">${esc(b.robot_model)} · ${esc(b.steps)} step${b.steps === 1 ? '' : 's'} · ${
            new Date(b.created_at * 1000).toLocaleString()}</span></div>
          <div class="row">
            <button data-bact="load" ${fits && state.sid ? '' : 'disabled'} title="Load these weights into the open session">Load</button>
            <button data-bact="export" title="Download as JSON">Export</button>
          </div></li>`;
      })
      .join('');
  }
  renderBehaviourChoice();
}

let sessionsHtml = null; // what the session list shows now

/** Re-render the session list only when its content changed (it keeps keyboard focus). */
function renderSessions() {
  const html = !state.sessions.length ? '<li class="empty">No sessions yet.</li>' : state.sessions
    .map((s) => {
      const sid = s.session_id;
      const mine = !!store.getToken(sid);
      return `<li class="session ${sid === state.sid ? 'selected' : ''}" data-sid="${esc(sid)}" tabindex="0">
        <div><b>${esc(s.robot_id)}</b> <span class="muted">${esc(s.model)}</span>
        <span class="tag ${mine ? 'coach' : 'watch'}">${mine ? 'coach' : 'watch'}</span></div>
        <div class="chips small">
          <span class="chip coaching-${esc(s.coaching)}">coaching ${esc(s.coaching)}</span>
          <span class="chip">${esc(s.pattern)}</span>
          <span class="chip robot-${esc(s.robot)}">robot ${esc(s.robot)}</span>
        </div></li>`;
    })
    .join('');
  if (html === sessionsHtml) return;
  sessionsHtml = html;
  $('#session-list').innerHTML = html;
}

// --- the selected session --------------------------------------------------------------------

function renderSession() {
  const s = state.session;
  $('#session-title').textContent = s ? `${s.robot_id} · ${s.model}` : state.sid ? 'Session…' : 'No session selected';
  const chips = $('#session-chips');
  if (!s) {
    chips.innerHTML = '';
  } else {
    // The telemetry is newer than the session state, but only while it flows: stale (robot
    // gone, stream stalled) it would hide what a control just changed.
    const { coaching, pattern, behaviour_version: version } = freshTelemetry() || s;
    chips.innerHTML = `
      <span class="chip coaching-${esc(coaching)}" data-testid="chip-coaching" data-value="${esc(coaching)}">coaching ${esc(coaching)}</span>
      <span class="chip" data-testid="chip-pattern" data-value="${esc(pattern)}">pattern: ${esc(pattern)}</span>
      <span class="chip" data-testid="chip-version">version ${esc(version)}</span>
      <span class="chip" data-testid="chip-steps">${esc(s.steps)} step${s.steps === 1 ? '' : 's'} to undo</span>
      ${s.behaviour_id ? `<span class="chip" data-testid="chip-behaviour">from “${esc(behaviourName(s.behaviour_id))}”</span>` : ''}`;
    for (const b of $$('#controls [data-action]')) {
      const a = b.dataset.action;
      b.classList.toggle('active', (a === 'start' && coaching === 'on') || (a === 'pause' && coaching === 'paused') ||
        (a === 'original' && pattern === 'original') || (a === 'coached' && pattern === 'coached'));
    }
  }
  $('#session-bar').classList.toggle('empty', !state.sid);
  renderMeshcat();
  renderRole();
  renderRobotIndicator();
  renderWsIndicator();
}

function behaviourName(bid) {
  const b = state.behaviours.find((x) => x.id === bid);
  return b ? b.name : bid;
}

function renderMeshcat() {
  const url = state.session && state.session.meshcat_url;
  const frame = $('#meshcat');
  const link = $('#meshcat-link');
  if (url) {
    if (frame.getAttribute('src') !== url) frame.setAttribute('src', url);
    frame.hidden = false;
    link.href = url;
    link.hidden = false;
    $('#meshcat-placeholder').hidden = true;
  } else {
    if (frame.getAttribute('src')) frame.removeAttribute('src');
    frame.hidden = true;
    link.hidden = true;
    $('#meshcat-placeholder').hidden = false;
    $('#meshcat-placeholder').textContent = state.sid
      ? 'This session has no Meshcat viewer (the service runs without one).'
      : "The session's Meshcat viewer appears here.";
  }
}

/** A behaviour version seen (session state or telemetry): on a change the paths are re-fetched. */
function noteVersion(version) {
  if (state.lastVersion !== null && version !== state.lastVersion) refreshPath();
  state.lastVersion = version;
}

function applySession(s) {
  if (s.session_id !== state.sid) return;
  const first = !state.session;
  state.session = s;
  if (first) {
    charts.setJoints(s.joint_names);
    if (!view.planes[state.sid]) setPlane(s.task_dim === 2 ? 'xy' : null, false);
  }
  noteVersion(s.behaviour_version);
  // Keep the session list's entry in step with what the session just told us.
  const i = state.sessions.findIndex((x) => x.session_id === state.sid);
  if (i >= 0) {
    state.sessions[i] = s;
    renderSessions();
  }
  renderSession();
}

function selectSession(sid) {
  if (sid === state.sid) return;
  if (state.socket) state.socket.close();
  state.socket = null;
  state.sid = sid;
  state.session = null;
  state.telemetry = null;
  state.telemetryCount = 0;
  state.telemetryAt = 0;
  state.lastVersion = null;
  state.paths = null;
  state.ws = { state: 'idle', attempt: 0 };
  state.stateAt = -Infinity;
  state.socketEverOpen = false;
  state.tokenRejected = false;
  state.wsRole = null;
  cancelRestGesture();
  charts.clear();
  pathView.reset();
  store.updateView({ sessionId: sid });
  const plane = sid && view.planes[sid];
  if (plane) setPlane(plane, false);
  renderSessions();
  renderSession();
  renderBehaviours();
  if (!sid) return;
  state.socket = new SessionSocket(sid, { token, onMessage: onSocketMessage, onStatus: onSocketStatus });
  refreshSession();
  refreshPath();
}

function onSocketStatus(st) {
  const was = state.ws.state;
  state.ws = st;
  if (st.state === 'open' && was !== 'open' && state.socketEverOpen) {
    feedback('Stream reconnected', 'ok');
    refreshPath(); // the session state is the socket's first message
  }
  if (st.state === 'open') state.socketEverOpen = true;
  if (st.state === 'closed' && was === 'open') feedback('Stream lost; reconnecting…', 'warn');
  renderWsIndicator();
}

function onSocketMessage(msg) {
  if (msg.type === 'telemetry') {
    state.telemetry = msg;
    state.telemetryAt = performance.now();
    state.telemetryCount++;
    charts.push(msg);
    pathView.setEndEffector(msg.x);
    noteVersion(msg.behaviour_version);
    if (state.telemetryCount % 10 === 1) {
      renderReadout();
      renderSession();
    }
  } else if (msg.type === 'state') {
    if (msg.role === 'watcher' && token() && !state.tokenRejected) {
      state.tokenRejected = true;
      feedback('The service does not accept this browser\'s coach token: watching only', 'warn');
    } else if (msg.role === 'coach') state.tokenRejected = false;
    state.wsRole = msg.role;
    state.stateAt = performance.now();
    applySession(msg.session);
  } else if (msg.type === 'error') {
    state.gestureErrors++;
    feedback(`Stream refused: ${msg.detail}`, 'error');
  }
}

function renderReadout() {
  const t = state.telemetry;
  if (!t) return;
  const c = couplingNorm(t.c_y);
  const hz = t.omega / (2 * Math.PI);
  $('#readout').textContent = `t ${t.t.toFixed(1)} s · Ω ${t.omega.toFixed(3)} rad/s (${hz.toFixed(3)} Hz) · |C| ${c.toFixed(2)} · s ${t.s.toFixed(2)}`;
}

// --- polling ---------------------------------------------------------------------------------

function poller(fn, ms) {
  let busy = false;
  const run = async () => {
    if (busy) return;
    busy = true;
    try {
      await fn();
    } finally {
      busy = false;
    }
  };
  run();
  setInterval(run, ms);
  return run;
}

async function refreshRobots() {
  try {
    state.robots = await api.robots();
    state.robotsLoaded = true;
    state.apiOk = true;
  } catch (err) {
    state.apiOk = err instanceof ApiError && err.status > 0; // HTTP error: API is up
    if (!state.apiOk) state.robotsLoaded = false;
  }
  renderApiIndicator();
  renderRobots();
  renderRobotIndicator();
}

// Bumped by every local create / delete: a poll that started before it carries a stale list
// (it would forget a session just created, and its token with it).
let sessionsEpoch = 0;

async function refreshSessions() {
  const epoch = sessionsEpoch;
  let list;
  try {
    list = await api.sessions();
  } catch {
    return;
  }
  if (epoch !== sessionsEpoch) return;
  state.sessions = list;
  const ids = list.map((s) => s.session_id);
  store.pruneTokens(ids);
  renderSessions();
  renderRobots();
  if (state.sid && !ids.includes(state.sid)) {
    feedback('The session ended', 'warn');
    selectSession(null);
  } else if (!state.sid && view.sessionId && ids.includes(view.sessionId)) {
    selectSession(view.sessionId); // restore the tab's view after a reload
  } else if (state.sid) {
    const s = list.find((x) => x.session_id === state.sid);
    if (s && !state.session) applySession(s);
  }
}

async function refreshSession() {
  const sid = state.sid;
  if (!sid) return;
  try {
    const s = await api.session(sid);
    if (sid === state.sid) applySession(s);
  } catch {
    /* the sessions poll reports a session that ended */
  }
}

let pathBusy = false;
let pathAgain = false;
async function refreshPath() {
  const sid = state.sid;
  if (!sid) return;
  if (pathBusy) {
    pathAgain = true;
    return;
  }
  pathBusy = true;
  try {
    const p = await api.path(sid);
    if (sid === state.sid) {
      state.paths = p;
      if (!view.planes[sid] && p.original.length) setPlane(bestPlane(p.original), false);
      pathView.setPaths(p.original, p.current);
    }
  } catch {
    /* robot not there yet: the indicators say so */
  } finally {
    pathBusy = false;
    if (pathAgain) {
      pathAgain = false;
      refreshPath();
    }
  }
}

async function refreshBehaviours() {
  try {
    state.behaviours = await api.behaviours();
  } catch {
    return;
  }
  renderBehaviours();
}

/** The plane in which the path spreads most (the demonstration's plane). */
function bestPlane(points) {
  const spread = [0, 1, 2].map((k) => {
    const v = points.map((p) => p[k] ?? 0);
    return Math.max(...v) - Math.min(...v);
  });
  let best = 'xy', score = -1;
  for (const [name, { axes }] of Object.entries(PLANES)) {
    const sc = spread[axes[0]] * spread[axes[1]] + 1e-9 * (spread[axes[0]] + spread[axes[1]]);
    if (sc > score) {
      score = sc;
      best = name;
    }
  }
  return best;
}

// --- coaching by pointer ---------------------------------------------------------------------

let restQueue = null; // {sid, g}: the newest gesture waiting for the next REST send
let restTimer = 0;

function cancelRestGesture() {
  clearTimeout(restTimer);
  restTimer = 0;
  restQueue = null;
}

function postGesture(sid, g) {
  const what = g.kind === 'release' ? 'Release' : 'Gesture';
  api.gestures(sid, [g], token()).catch((err) => feedback(`${what} refused: ${errorText(err)}`, 'error'));
}

/** One gesture to the service: over the WebSocket when it is open, else over REST (a point
 * gesture at most at 10 Hz, the newest one winning; a release at once). */
function deliverGesture(g) {
  const sid = state.sid;
  if (!sid) return;
  if (g.kind === 'release') cancelRestGesture();
  if (state.socket && state.socket.send({ type: 'gesture', gesture: g })) return;
  if (g.kind === 'release') return postGesture(sid, g);
  restQueue = { sid, g };
  if (!restTimer) {
    restTimer = setTimeout(() => {
      const q = restQueue;
      cancelRestGesture();
      if (q) postGesture(q.sid, q.g);
    }, REST_GESTURE_MS);
  }
}

function sendGesture(g) {
  if (!state.sid) return;
  state.gesturesSent++;
  deliverGesture(g);
}

function releaseGesture() {
  $('#gesture-status').textContent = `Released after ${pathView.sent} gesture messages. The field is off.`;
  deliverGesture({ kind: 'release' });
}

const pathView = new PathView($('#pathview'), {
  onGesture: (g) => {
    sendGesture(g);
    if (pathView.sent % 10 === 1) {
      const f = (v) => v.map((x) => x.toFixed(2)).join(', ');
      $('#gesture-status').textContent = `Streaming: o (${f(g.o)}), d (${f(g.d)}) · ${pathView.sent} sent`;
    }
  },
  onRelease: releaseGesture,
  mode: () => view.mode,
  radius: () => sessionRadius(state.session),
});

function setPlane(plane, remember = true) {
  if (!plane || !PLANES[plane]) return;
  pathView.setPlane(plane);
  if (state.paths) pathView.setPaths(state.paths.original, state.paths.current);
  if (remember && state.sid) {
    view.planes[state.sid] = plane;
    store.updateView({ planes: view.planes });
  }
  for (const b of $$('#plane-seg button')) b.classList.toggle('active', b.dataset.plane === plane);
}

function setMode(mode) {
  store.updateView({ mode });
  for (const b of $$('#mode-seg button')) b.classList.toggle('active', b.dataset.mode === mode);
}

// --- charts ----------------------------------------------------------------------------------

const charts = new Charts({ joints: $('#chart-joints'), coupling: $('#chart-coupling'), omega: $('#chart-omega') });

// --- wiring ----------------------------------------------------------------------------------

$('#f-robot').addEventListener('change', onRobotChosen);
$('#f-defaults').addEventListener('click', () => {
  fillCouplingDefaults(chosenRobot());
  feedback("Coaching field reset to the paper's values", 'ok');
});

$('#session-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const f = e.currentTarget;
  const body = {
    robot_id: f.robot_id.value,
    learner: f.learner.value,
    coupling: {
      gamma: Number(f.gamma.value),
      eta: Number(f.eta.value),
      r_m: Number(f.r_m.value),
      beta: Number(f.beta.value),
    },
  };
  if (f.behaviour_id.value) body.behaviour_id = f.behaviour_id.value;
  const res = await act('Start session', $('#f-submit'), () => api.createSession(body), {
    ok: (r) => `Session started on ${r.session.robot_id}; you are its coach`,
  });
  if (!res) return;
  const sid = res.session.session_id;
  sessionsEpoch++;
  store.setToken(sid, res.coach_token);
  state.sessions = [...state.sessions.filter((s) => s.session_id !== sid), res.session];
  selectSession(sid);
  applySession(res.session);
  refreshSessions();
});

$('#session-list').addEventListener('click', (e) => {
  const li = e.target.closest('li[data-sid]');
  if (li) selectSession(li.dataset.sid);
});
$('#session-list').addEventListener('keydown', (e) => {
  const li = e.target.closest('li[data-sid]');
  if (li && (e.key === 'Enter' || e.key === ' ')) selectSession(li.dataset.sid);
});
$('#robot-list').addEventListener('click', (e) => {
  const li = e.target.closest('li[data-robot]');
  if (!li) return;
  const sess = state.sessions.find((s) => s.robot_id === li.dataset.robot);
  if (sess) selectSession(sess.session_id);
  else {
    $('#f-robot').value = li.dataset.robot;
    onRobotChosen();
  }
});

// Each control, and the session state in its reply: coaching {step, session}, undo
// {undone, session}, pattern the session state itself; delete {deleted}.
const inReply = (r) => r.session;
const isReply = (r) => r;
const ACTIONS = {
  start: { label: 'Start coaching', run: (sid, tk) => api.coaching(sid, 'start', tk), session: inReply, ok: 'Coaching on: your gestures are being learned' },
  pause: { label: 'Pause coaching', run: (sid, tk) => api.coaching(sid, 'pause', tk), session: inReply, ok: 'Coaching paused' },
  stop: { label: 'Stop coaching', run: (sid, tk) => api.coaching(sid, 'stop', tk), session: inReply, ok: 'Coaching stopped: step kept (undo to revert)' },
  undo: { label: 'Undo', run: (sid, tk) => api.undo(sid, tk), session: inReply, ok: 'Last coaching step undone' },
  original: { label: 'Switch to original', run: (sid, tk) => api.pattern(sid, 'original', tk), session: isReply, ok: 'Showing the original pattern' },
  coached: { label: 'Switch to coached', run: (sid, tk) => api.pattern(sid, 'coached', tk), session: isReply, ok: 'Back to the coached pattern' },
  delete: { label: 'End session', run: (sid, tk) => api.deleteSession(sid, tk), session: null, ok: 'Session ended' },
};

$('#controls').addEventListener('click', async (e) => {
  const b = e.target.closest('button[data-action]');
  if (!b) return;
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const a = ACTIONS[b.dataset.action];
  if (b.dataset.action === 'delete' && !confirm('End this session? Unsaved coaching is lost.')) return;
  const res = await act(a.label, b, () => a.run(sid, token()), { ok: a.ok });
  if (res === undefined) return;
  if (b.dataset.action === 'delete') {
    sessionsEpoch++;
    store.setToken(sid, null);
    selectSession(null);
    refreshSessions();
    return;
  }
  applySession(a.session(res));
  refreshPath();
});

$('#save-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const name = $('#save-name').value.trim();
  if (!name) return;
  const res = await act('Save behaviour', $('#save-form button'), () => api.saveBehaviour(sid, name, token()), {
    ok: (r) => `Saved “${r.name}”`,
  });
  if (res !== undefined) {
    $('#save-name').value = '';
    refreshBehaviours();
  }
});

$('#behaviour-list').addEventListener('click', async (e) => {
  const b = e.target.closest('button[data-bact]');
  if (!b) return;
  const li = b.closest('li[data-bid]');
  const bid = li.dataset.bid;
  const name = li.dataset.name;
  if (b.dataset.bact === 'load') {
    const sid = state.sid;
    if (!sid) return feedback('Select or start a session first', 'warn');
    const res = await act(`Load “${name}”`, b, () => api.loadBehaviour(sid, bid, token()), { ok: `Loaded “${name}”` });
    if (res !== undefined) {
      applySession(res.session); // {step, session}
      refreshPath();
    }
  } else {
    const data = await act(`Export “${name}”`, b, () => api.exportBehaviour(bid), { ok: `Exported “${name}”` });
    if (data === undefined) return;
    const blob = new Blob([JSON.stringify(data, null, 2)], { type: 'application/json' });
    const a = document.createElement('a');
    a.href = URL.createObjectURL(blob);
    a.download = `behaviour-${name.replace(/[^A-Za-z0-9_-]+/g, '_')}-${bid}.json`;
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  }
});

$('#claim-form').addEventListener('submit', (e) => {
  e.preventDefault();
  const tk = $('#claim-token').value.trim();
  if (!tk || !state.sid) return;
  store.setToken(state.sid, tk);
  $('#claim-token').value = '';
  if (state.socket) state.socket.restart();
  feedback('Token stored: your changes now carry it', 'ok');
  renderRole();
  renderSessions();
});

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

setMode(view.mode === 'pull' ? 'pull' : 'push');
setPlane('xy', false);

poller(refreshRobots, POLL_ROBOTS_MS);
poller(refreshSessions, POLL_SESSIONS_MS);
poller(refreshBehaviours, POLL_BEHAVIOURS_MS);
// The WebSocket pushes the session state once a second: poll it only while that does not come
// (socket down, or open but silent).
setInterval(() => {
  if (state.ws.state !== 'open' || performance.now() - state.stateAt > STATE_STALE_MS) refreshSession();
}, POLL_SESSION_MS);
setInterval(refreshPath, POLL_PATH_MS);
setInterval(() => {
  renderWsIndicator();
  renderRobotIndicator();
}, 500);

// For tests and the curious: what the page holds.
window.dmpCoach = {
  chartsHub: charts,
  get charts() {
    return { joints: charts.joints, coupling: charts.coupling, omega: charts.omega };
  },
  pathView,
  state,
  store,
  /** Hand one message to the page as if the session's WebSocket had delivered it. */
  receive: (msg) => onSocketMessage(msg),
  get stats() {
    return {
      telemetry: state.telemetryCount,
      gesturesSent: state.gesturesSent,
      gestureErrors: state.gestureErrors,
      ws: state.ws.state,
      role: state.wsRole,
      feedback: feedbackCount,
    };
  },
};
