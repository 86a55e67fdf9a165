// dmp-coach dashboard: robots and sessions, the Meshcat view, live plots, coaching by pointer,
// controls, and the connection state. Talks to the API of docs/architecture.md only.

import './style.css';
import { api, ApiError } from './api.js';
import { Charts } from './charts.js';
import { PathView, PLANES } from './pathview.js';
import { SessionSocket } from './socket.js';
import * as store from './store.js';

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

const POLL_ROBOTS_MS = 2000;
const POLL_SESSIONS_MS = 2000;
const POLL_SESSION_MS = 1000;
const POLL_PATH_MS = 1000;
const POLL_BEHAVIOURS_MS = 5000;
const TELEMETRY_STALE_MS = 2000;

// --- tolerant readers of API objects ---------------------------------------------------------

const asList = (data, key) => (Array.isArray(data) ? data : (data && Array.isArray(data[key]) ? data[key] : []));
const robotIdOf = (r) => r.robot_id ?? r.id;
const sessionIdOf = (s) => s.session_id ?? s.id;
const behaviourIdOf = (b) => b.behaviour_id ?? b.id;
const behaviourModelOf = (b) => b.model ?? b.robot_model ?? (b.robot && b.robot.model) ?? b.robot ?? '';

function couplingDefaultsOf(robot) {
  if (!robot) return null;
  const candidates = [
    robot.coupling,
    robot.paper_coupling,
    robot.defaults && robot.defaults.coupling,
    robot.paper_defaults && robot.paper_defaults.coupling,
    robot.paper_defaults,
    robot.defaults,
  ];
  return candidates.find((c) => c && typeof c === 'object' && 'gamma' in c) || null;
}

function sessionRadius(session) {
  const p = session && session.parameters;
  const c = p && (p.coupling || p);
  if (c && Number.isFinite(c.r_m)) return c.r_m;
  const robot = session && state.robots.find((r) => robotIdOf(r) === session.robot_id);
  const d = couplingDefaultsOf(robot);
  return d && Number.isFinite(d.r_m) ? d.r_m : 0.2;
}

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
};

const token = () => store.getToken(state.sid);

// --- feedback --------------------------------------------------------------------------------

let toastTimer = 0;
let lastToast = { text: '', at: 0 };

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

function robotStatus() {
  const s = state.session;
  if (!s) return null;
  const fresh = state.telemetry && performance.now() - state.telemetryAt < TELEMETRY_STALE_MS;
  if (!fresh && state.apiOk === false) return 'unknown'; // nobody to ask
  let st = (fresh && state.telemetry.robot) || s.robot || 'waiting';
  if (state.robotsLoaded && state.apiOk && !state.robots.some((r) => robotIdOf(r) === s.robot_id && r.alive !== false)) st = 'gone';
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
        const rid = robotIdOf(r);
        const sess = r.session_id || state.sessions.find((s) => s.robot_id === rid);
        const about = r.model ? `${esc(r.model)} · ${esc(r.n_joints)} joints` : 'model unknown (no answer yet)';
        return `<li class="robot" data-robot="${esc(rid)}" data-testid="robot-${esc(rid)}">
          <i class="dot ${r.alive === false ? 'down' : 'ok'}"></i><b>${esc(rid)}</b> <span class="muted">${about}</span>
          ${sess ? `<span class="tag">in session</span>` : ''}</li>`;
      })
      .join('');
  }
  // The form's robot choice, keeping the current selection.
  const sel = $('#f-robot');
  const prev = sel.value;
  const ids = state.robots.map(robotIdOf);
  const same = ids.length === sel.options.length && ids.every((id, i) => sel.options[i].value === id);
  if (!same) {
    sel.innerHTML = state.robots
      .map((r) => `<option value="${esc(robotIdOf(r))}">${esc(robotIdOf(r))} (${esc(r.model)})</option>`)
      .join('');
    if (ids.includes(prev)) sel.value = prev;
    else if (ids.length) onRobotChosen();
  }
  $('#f-submit').disabled = !ids.length;
}

function onRobotChosen() {
  const robot = state.robots.find((r) => robotIdOf(r) === $('#f-robot').value);
  fillCouplingDefaults(robot);
  renderBehaviourChoice();
}

function fillCouplingDefaults(robot) {
  const c = couplingDefaultsOf(robot);
  if (!c) return;
  const round = (v) => (Number.isFinite(v) ? Number(v.toPrecision(6)) : '');
  $('#f-gamma').value = round(c.gamma);
  $('#f-eta').value = round(c.eta);
  $('#f-rm').value = round(c.r_m);
  $('#f-beta').value = round(c.beta);
}

function renderBehaviourChoice() {
  const robot = state.robots.find((r) => robotIdOf(r) === $('#f-robot').value);
  const sel = $('#f-behaviour');
  const prev = sel.value;
  const fits = state.behaviours.filter((b) => !robot || !behaviourModelOf(b) || behaviourModelOf(b) === robot.model);
  sel.innerHTML =
    '<option value="">its demonstration (learned)</option>' +
    fits.map((b) => `<option value="${esc(behaviourIdOf(b))}">saved: ${esc(b.name)}</option>`).join('');
  if (fits.some((b) => behaviourIdOf(b) === prev)) sel.value = prev;
}

function renderBehaviours() {
  const ul = $('#behaviour-list');
  if (!state.behaviours.length) {
    ul.innerHTML = '<li class="empty">None saved yet.</li>';
  } else {
    const model = state.session && state.session.model;
    ul.innerHTML = state.behaviours
      .map((b) => {
        const bid = behaviourIdOf(b);
        const m = behaviourModelOf(b);
        const fits = !model || !m || m === model;
        return `<li class="behaviour" data-bid="${esc(bid)}" data-name="${esc(b.name)}">
          <div><b>${esc(b.name)}</b> <span class="muted">${esc(m)}${b.steps != null ? ` · ${esc(b.steps)} step${b.steps === 1 ? '' : 's'}` : ''}${
            Number.isFinite(b.created_at) ? ` · ${new Date(b.created_at * 1000).toLocaleString()}` : ''}</span></div>
          <div class="row">
            <button data-bact="load" ${fits && state.sid ? '' : 'disabled'} title="Load these weights into the open session">Load</button>
            <button data-bact="export" title="Download as JSON">Export</button>
          </div></li>`;
      })
      .join('');
  }
  renderBehaviourChoice();
}

function renderSessions() {
  const ul = $('#session-list');
  if (!state.sessions.length) {
    ul.innerHTML = '<li class="empty">No sessions yet.</li>';
    return;
  }
  ul.innerHTML = state.sessions
    .map((s) => {
      const sid = sessionIdOf(s);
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
}

// --- the selected session --------------------------------------------------------------------

function renderSession() {
  const s = state.session;
  $('#session-title').textContent = s ? `${s.robot_id} · ${s.model}` : state.sid ? 'Session…' : 'No session selected';
  const chips = $('#session-chips');
  if (!s) {
    chips.innerHTML = '';
  } else {
    const t = state.telemetry;
    const coaching = (t && t.coaching) || s.coaching;
    const pattern = (t && t.pattern) || s.pattern;
    const version = t ? t.behaviour_version : s.behaviour_version;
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
  const b = state.behaviours.find((x) => behaviourIdOf(x) === bid);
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

function applySession(s) {
  if (!s || sessionIdOf(s) !== state.sid) return;
  const first = !state.session;
  state.session = s;
  if (first) {
    charts.setJoints(s.joint_names);
    if (!view.planes[state.sid]) setPlane(s.task_dim === 2 ? 'xy' : null, false);
  }
  if (state.lastVersion !== null && s.behaviour_version !== state.lastVersion) refreshPath();
  state.lastVersion = s.behaviour_version;
  // Keep the session list's entry in step with what the session just told us.
  const i = state.sessions.findIndex((x) => sessionIdOf(x) === state.sid);
  if (i >= 0 && state.sessions[i] !== s) {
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
  if (st.state === 'open' && was !== 'open' && st.attempt === 0 && state.socketEverOpen) {
    feedback('Stream reconnected', 'ok');
    refreshSession();
    refreshPath();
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
    if (state.lastVersion !== null && msg.behaviour_version !== state.lastVersion) {
      state.lastVersion = msg.behaviour_version;
      refreshPath();
    }
    if (state.telemetryCount % 10 === 1) {
      renderReadout();
      renderSession();
    }
  } else if (msg.type === 'state') {
    if (msg.role === 'watcher' && token() && !state.tokenRejected) {
      state.tokenRejected = true;
      feedback('The service does not accept this browser\'s coach token: watching only', 'warn');
    } else if (msg.role === 'coach') state.tokenRejected = false;
    state.wsRole = msg.role || null;
    applySession(msg.session || msg.state || msg);
  } else if (msg.type === 'error') {
    state.gestureErrors++;
    feedback(`Stream refused: ${msg.detail}`, 'error');
  }
}

function renderReadout() {
  const t = state.telemetry;
  if (!t) return;
  const c = Math.hypot(...(t.c_y || [0]));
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
    state.robots = asList(await api.robots(), 'robots');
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
    list = asList(await api.sessions(), 'sessions');
  } catch {
    return;
  }
  if (epoch !== sessionsEpoch) return;
  state.sessions = list;
  const ids = list.map(sessionIdOf);
  store.pruneTokens(ids);
  renderSessions();
  renderRobots();
  if (state.sid && !ids.includes(state.sid)) {
    feedback('The session ended', 'warn');
    selectSession(null);
  } else if (!state.sid && view.sessionId && ids.includes(view.sessionId)) {
    selectSession(view.sessionId); // restore the tab's view after a reload
  } else if (state.sid) {
    const s = list.find((x) => sessionIdOf(x) === state.sid);
    if (s && !state.session) applySession(s);
  }
}

async function refreshSession() {
  const sid = state.sid;
  if (!sid) return;
  try {
    const s = await api.session(sid);
    if (sid === state.sid) applySession(s.session || s);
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
    if (sid === state.sid && p) {
      state.paths = p;
      if (!view.planes[sid] && Array.isArray(p.original) && p.original.length) setPlane(bestPlane(p.original), false);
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
    state.behaviours = asList(await api.behaviours(), 'behaviours');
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

let restQueue = null;
let restTimer = 0;

function sendGesture(g) {
  if (!state.sid) return;
  state.gesturesSent++;
  if (state.socket && state.socket.send({ type: 'gesture', gesture: g })) return;
  // No stream right now: send over REST at 10 Hz so the gesture still reaches the service.
  restQueue = g;
  if (!restTimer) {
    restTimer = setTimeout(async () => {
      restTimer = 0;
      const q = restQueue;
      restQueue = null;
      if (!q) return;
      try {
        await api.gestures(state.sid, [q], token());
      } catch (err) {
        feedback(`Gesture refused: ${errorText(err)}`, 'error');
      }
    }, 100);
  }
}

function releaseGesture() {
  const status = $('#gesture-status');
  status.textContent = `Released after ${pathView.sent} gesture messages. The field is off.`;
  if (!state.sid) return;
  const g = { kind: 'release' };
  clearTimeout(restTimer);
  restTimer = 0;
  restQueue = null;
  if (state.socket && state.socket.send({ type: 'gesture', gesture: g })) return;
  api.gestures(state.sid, [g], token()).catch((err) => feedback(`Release refused: ${errorText(err)}`, 'error'));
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
  fillCouplingDefaults(state.robots.find((r) => robotIdOf(r) === $('#f-robot').value));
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
  const sid = sessionIdOf(res.session);
  sessionsEpoch++;
  store.setToken(sid, res.coach_token);
  state.sessions = [...state.sessions.filter((s) => sessionIdOf(s) !== sid), res.session];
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
  if (sess) selectSession(sessionIdOf(sess));
  else {
    $('#f-robot').value = li.dataset.robot;
    onRobotChosen();
  }
});

const ACTIONS = {
  start: { label: 'Start coaching', run: (sid, tk) => api.coaching(sid, 'start', tk), ok: 'Coaching on: your gestures are being learned' },
  pause: { label: 'Pause coaching', run: (sid, tk) => api.coaching(sid, 'pause', tk), ok: 'Coaching paused' },
  stop: { label: 'Stop coaching', run: (sid, tk) => api.coaching(sid, 'stop', tk), ok: 'Coaching stopped: step kept (undo to revert)' },
  undo: { label: 'Undo', run: (sid, tk) => api.undo(sid, tk), ok: 'Last coaching step undone' },
  original: { label: 'Switch to original', run: (sid, tk) => api.pattern(sid, 'original', tk), ok: 'Showing the original pattern' },
  coached: { label: 'Switch to coached', run: (sid, tk) => api.pattern(sid, 'coached', tk), ok: 'Back to the coached pattern' },
  delete: { label: 'End session', run: (sid, tk) => api.deleteSession(sid, tk), ok: 'Session ended' },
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
  applySession(res && (res.session || res));
  refreshPath();
});

$('#save-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const name = $('#save-name').value.trim();
  if (!name) return;
  const res = await act('Save behaviour', $('#save-form button'), () => api.saveBehaviour(sid, name, token()), {
    ok: (r) => `Saved “${(r && (r.name || (r.behaviour && r.behaviour.name))) || name}”`,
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
      applySession(res && (res.session || res));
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
setInterval(refreshSession, POLL_SESSION_MS);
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
  get stats() {
    return {
      telemetry: state.telemetryCount,
      gesturesSent: state.gesturesSent,
      gestureErrors: state.gestureErrors,
      ws: state.ws.state,
      role: state.wsRole || null,
    };
  },
};
