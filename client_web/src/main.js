// dmp-coach dashboard: robots and sessions, the Meshcat view, live plots, coaching by pointer,
// controls, and the connection state. Talks to the API of docs/architecture.md only.
// Modules: state.js (page state), feedback.js, lists.js (sidebar), coach.js (gestures),
// shortcuts.js (keys, help overlay), api.js, socket.js, charts.js, pathview.js, store.js.

import './style.css';
import { api, ApiError } from './api.js';
import { Charts, couplingNorm } from './charts.js';
import { pathView, stream, openStream, release, renderRate, setMode, setPlane, setTypedDims } from './coach.js';
import { act, errorText, feedback, feedbackCount } from './feedback.js';
import {
  READ_ONLY, behaviourName, chosenRobot, fillCouplingDefaults, onRobotChosen, patternText,
  renderBehaviours, renderRobots, renderSessions,
} from './lists.js';
import { installShortcuts } from './shortcuts.js';
import { SessionSocket } from './socket.js';
import { $, $$, esc, isCoach, state, token, view } from './state.js';
import { PLANES } from './pathview.js';
import * as store from './store.js';
import { initWebcam } from './pose/panel.js'; // issue 10: webcam coaching
import { demonstrationState, initDemonstrations, movementRequest } from './demonstrations.js'; // issue 18
import { jointUnits, robotLabel } from './demomodel.js';
import { initShare, renderShare } from './share.js'; // issue 20, item 7

const POLL_ROBOTS_MS = 2000;
const POLL_SESSIONS_MS = 2000;
const POLL_SESSION_MS = 1000; // only while the WebSocket does not push the session state
const STATE_STALE_MS = 5000; // the WebSocket pushes it once a second; poll only if it stays silent
const POLL_PATH_MS = 1000;
const POLL_BEHAVIOURS_MS = 5000;
const TELEMETRY_STALE_MS = 2000;

// The API's objects are read exactly as docs/architecture.md and server/api/schemas.py define
// them: robots {robot_id, model, paper_coupling, session_id, ...}, sessions (SessionState)
// {session_id, robot_id, parameters.coupling, ...}, behaviours {id, name, robot_model, ...}.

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

// --- role and controls -----------------------------------------------------------------------

/** The controls that change the session: off for a watcher, with the reason as tooltip. */
const COACH_CONTROLS = '#controls [data-action], #save-form input, #save-form button, #typed-form input, #typed-form button';

function renderRole() {
  const el = $('#role');
  const watching = !!state.sid && !token();
  if (!state.sid) {
    el.dataset.role = 'none';
    el.textContent = 'no session';
    el.title = '';
  } else if (!watching) {
    el.dataset.role = 'coach';
    el.textContent = 'Coach';
    el.title = "you hold this session's coach token (the service accepted it)";
  } else {
    el.dataset.role = 'watcher';
    el.textContent = 'Watching (read-only)';
    el.title = 'without the coach token the service refuses changes';
  }
  $('#claim-form').hidden = !watching;
  $('#readonly-reason').hidden = !watching;
  renderShare();
  document.body.classList.toggle('watcher', watching);
  renderControls();
}

/** Steps to redo: what the session state says, else what this page undid (null: unknown). */
function redoCount(s) {
  if (!s) return 0;
  if (Number.isFinite(s.redo_steps)) return s.redo_steps;
  if (typeof s.can_redo === 'boolean') return s.can_redo ? Math.max(1, state.undone) : 0;
  return state.undone || null;
}

function renderControls() {
  const watching = !!state.sid && !token();
  for (const c of $$(COACH_CONTROLS)) {
    if (c.classList.contains('busy')) continue;
    c.disabled = watching;
    if (!c.dataset.title) c.dataset.title = c.title || '';
    c.title = watching ? READ_ONLY : c.dataset.title;
  }
  $('#controls').title = watching ? READ_ONLY : '';
  const redo = $('[data-testid="btn-redo"]');
  const n = redoCount(state.session);
  redo.dataset.available = n === null ? '' : String(n);
  if (!watching && !redo.classList.contains('busy')) {
    redo.disabled = n === 0;
    redo.title = n ? `Redo the step last undone (${n} to redo)` : n === 0 ? 'Nothing to redo (undo a step first)' : 'Redo the step last undone';
  }
  renderBehaviours();
}

// --- the selected session --------------------------------------------------------------------

function renderSession() {
  const s = state.session;
  $('#session-title').textContent = s ? robotLabel(s.robot_id, s.model) : state.sid ? 'Session…' : 'No session selected';
  const chips = $('#session-chips');
  if (!s) {
    chips.innerHTML = '';
  } else {
    // The telemetry is newer than the session state, but only while it flows: stale (robot
    // gone, stream stalled) it would hide what a control just changed.
    const t = freshTelemetry();
    const { coaching, pattern, behaviour_version: version } = t || s;
    const version_ = Math.max(version ?? 0, s.behaviour_version ?? 0);
    const words = patternText({ ...s, coaching, pattern, behaviour_version: version_ });
    const redo = redoCount(s);
    chips.innerHTML = `
      <span class="chip coaching-${esc(coaching)}" data-testid="chip-coaching" data-value="${esc(coaching)}">coaching ${esc(coaching)}</span>
      <span class="chip" data-testid="chip-pattern" data-value="${esc(pattern)}" title="what the robot plays">pattern: ${esc(words)}</span>
      <span class="chip" data-testid="chip-version" data-value="${esc(version_)}" title="the behaviour's version: +1 after every finished step (stop, undo, redo, load, switch)">version ${esc(version_)}</span>
      <span class="chip" data-testid="chip-steps">${esc(s.steps)} step${s.steps === 1 ? '' : 's'} to undo</span>
      ${redo ? `<span class="chip" data-testid="chip-redo">${esc(redo)} to redo</span>` : ''}
      ${s.behaviour_id ? `<span class="chip" data-testid="chip-behaviour">from “${esc(behaviourName(s.behaviour_id))}”</span>` : ''}
      ${movementChips(s)}`;
    for (const b of $$('#controls [data-action]')) {
      const a = b.dataset.action;
      b.classList.toggle('active', (a === 'start' && coaching === 'on') || (a === 'pause' && coaching === 'paused') ||
        (a === 'original' && words.startsWith('original')) || (a === 'coached' && pattern === 'coached' && !words.startsWith('original')));
    }
  }
  const rec = $('#recording-link');
  rec.hidden = !state.sid;
  if (state.sid) rec.href = `/api/sessions/${encodeURIComponent(state.sid)}/recording.mcap`;
  $('#session-bar').classList.toggle('empty', !state.sid);
  renderMeshcat();
  renderRole();
  renderRobotIndicator();
  renderWsIndicator();
  renderRate();
}

/** Issue 18: what the session learned (a stored demonstration) and the joints it holds. */
function movementChips(s) {
  const held = Array.isArray(s.active_joints) ? s.joint_names.filter((j) => !s.active_joints.includes(j)) : [];
  return (s.demonstration_id ? `<span class="chip" data-testid="chip-demo" title="${esc(s.demonstration_id)}">learned a stored demonstration</span>` : '') +
    (held.length ? `<span class="chip" data-testid="chip-held" title="held where they were: ${esc(held.join(', '))}">${held.length} joint${held.length === 1 ? '' : 's'} held</span>` : '');
}

/** The 3-D view: the session's Meshcat viewer in an iframe, unless switched off (remembered
 * per browser): then the iframe has no document at all, so it renders nothing. */
function renderMeshcat() {
  const url = state.session && state.session.meshcat_url;
  const on = store.getPref('meshcat', true);
  $('#meshcat-toggle').checked = on;
  const frame = $('#meshcat');
  const link = $('#meshcat-link');
  const placeholder = $('#meshcat-placeholder');
  link.hidden = !url;
  if (url) link.href = url;
  if (url && on) {
    if (frame.getAttribute('src') !== url) frame.setAttribute('src', url);
    frame.hidden = false;
    placeholder.hidden = true;
    return;
  }
  if (frame.getAttribute('src')) frame.removeAttribute('src');
  frame.hidden = true;
  placeholder.hidden = false;
  placeholder.textContent = url
    ? '3-D view off (it renders nothing, so the page and the gesture stream have the CPU). Switch it on above, or open it in its own tab.'
    : state.sid
      ? 'This session has no Meshcat viewer (the service runs without one).'
      : "The session's Meshcat viewer appears here.";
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
  // joint units ("rad" / "m"): the session's, else its robot's (a no-op while unchanged)
  const robot = state.robots.find((r) => r.robot_id === s.robot_id);
  charts.setJoints(s.joint_names, jointUnits(s.joint_units && s.joint_units.length ? s : robot, s.joint_names.length));
  if (first) {
    setTypedDims(s.task_dim);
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
  release();
  if (state.socket) state.socket.close();
  Object.assign(state, {
    socket: null, sid, session: null, telemetry: null, telemetryCount: 0, telemetryAt: 0, lastVersion: null,
    paths: null, ws: { state: 'idle', attempt: 0 }, stateAt: -Infinity, socketEverOpen: false,
    tokenRejected: false, wsRole: null, undone: 0,
  });
  charts.clear();
  pathView.reset();
  store.updateView({ sessionId: sid });
  const plane = sid && view.planes[sid];
  if (plane) setPlane(plane, false);
  $('#claim-msg').textContent = '';
  renderSessions();
  renderSession();
  openStream();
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

/** The socket says this browser's stored token is not the coach's: check it once over REST and
 * forget it if the service refuses it (a wrong token never stays). */
async function checkStoredToken() {
  const sid = state.sid;
  const tk = token();
  if (!tk || state.tokenRejected) return;
  state.tokenRejected = true;
  try {
    await api.role(sid, tk);
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403) && sid === state.sid && token() === tk) {
      store.setToken(sid, null);
      feedback("The service does not accept this browser's coach token: forgotten, watching only", 'warn');
      openStream();
      renderSessions();
      renderRole();
    }
  }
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
    if (msg.role === 'watcher' && token()) checkStoredToken();
    else if (msg.role === 'coach') state.tokenRejected = false;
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

// --- charts ----------------------------------------------------------------------------------

const charts = new Charts({ joints: $('#chart-joints'), coupling: $('#chart-coupling'), omega: $('#chart-omega') });

// --- wiring: sidebar -------------------------------------------------------------------------

$('#f-robot').addEventListener('change', (e) => {
  e.target.dataset.picked = '1'; // the user's choice: no longer moved to a robot without a session
  onRobotChosen();
});
initDemonstrations();
initShare();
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
  try {
    Object.assign(body, movementRequest()); // issue 18: demonstration_id, joints
  } catch (err) {
    return feedback(`Start session refused: ${err.message}`, 'error', { dedupe: false });
  }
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
  if (li && (e.key === 'Enter' || e.key === ' ')) {
    e.preventDefault();
    e.stopPropagation(); // not the Space shortcut
    selectSession(li.dataset.sid);
  }
});
$('#robot-list').addEventListener('click', (e) => {
  const li = e.target.closest('li[data-robot]');
  if (!li) return;
  const sess = state.sessions.find((s) => s.robot_id === li.dataset.robot);
  if (sess) selectSession(sess.session_id);
  else {
    $('#f-robot').value = li.dataset.robot;
    $('#f-robot').dataset.picked = '1';
    onRobotChosen();
  }
});

// --- wiring: session controls ----------------------------------------------------------------

// Each control, and the session state in its reply: coaching {step, session}, undo / redo
// {undone | redone, session}, pattern the session state itself; delete {deleted}.
const inReply = (r) => r.session;
const isReply = (r) => r;
const ACTIONS = {
  start: { label: 'Start coaching', run: (sid, tk) => api.coaching(sid, 'start', tk), session: inReply, ok: 'Coaching on: your gestures are being learned' },
  pause: { label: 'Pause coaching', run: (sid, tk) => api.coaching(sid, 'pause', tk), session: inReply, ok: 'Coaching paused' },
  stop: { label: 'Stop coaching', run: (sid, tk) => api.coaching(sid, 'stop', tk), session: inReply, ok: 'Coaching stopped: step kept (undo to revert)' },
  undo: { label: 'Undo', run: (sid, tk) => api.undo(sid, tk), session: inReply, ok: 'Last step undone (Redo brings it back)' },
  redo: { label: 'Redo', run: (sid, tk) => api.redo(sid, tk), session: inReply, ok: 'Undone step redone' },
  original: { label: 'Switch to original', run: (sid, tk) => api.pattern(sid, 'original', tk), session: isReply, ok: 'Showing the original pattern' },
  coached: { label: 'Switch to coached', run: (sid, tk) => api.pattern(sid, 'coached', tk), session: isReply, ok: 'Back to the coached pattern' },
  delete: { label: 'End session', run: (sid, tk) => api.deleteSession(sid, tk), session: null, ok: 'Session ended' },
};

/** Where an ended session's recording stays downloadable (GET /api/recordings lists them). */
const keptRecordingUrl = (sid) => `/api/recordings/${encodeURIComponent(sid)}/recording.mcap`;

async function runAction(name, button) {
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  if (!isCoach()) return feedback(`${ACTIONS[name].label} refused: ${READ_ONLY}`, 'error');
  const a = ACTIONS[name];
  const recorded = name === 'delete' && !!(state.session && state.session.recording); // null: not recorded
  const kept = recorded ? ` Its recording is kept: download it from ${location.origin}${keptRecordingUrl(sid)} (linked in Activity).` : '';
  if (name === 'delete' && !confirm(`End this session? Unsaved coaching is lost.${kept}`)) return;
  const before = state.session;
  const opts = recorded ? { ok: `${a.ok}; its recording is kept`, link: { href: keptRecordingUrl(sid), text: '↓ Recording' } } : { ok: a.ok };
  const res = await act(a.label, button, () => a.run(sid, token()), { ...opts, done: renderControls });
  if (res === undefined) return;
  if (name === 'delete') {
    sessionsEpoch++;
    store.setToken(sid, null);
    selectSession(null);
    refreshSessions();
    return;
  }
  if (name === 'undo') state.undone++;
  else if (name === 'redo') state.undone = Math.max(0, state.undone - 1);
  else if (name === 'stop' || (name === 'start' && before && before.coaching === 'off')) state.undone = 0; // a new step: nothing to redo
  applySession(a.session(res));
  // "Coached" plays the current weights: a step undone before is not in them. Say so.
  if (name === 'coached' && redoCount(state.session) > 0) {
    feedback('Coached plays the current weights; the step you undid is not in them: Redo (R) brings it back', 'warn');
    const redo = $('[data-testid="btn-redo"]');
    redo.classList.add('offer');
    setTimeout(() => redo.classList.remove('offer'), 4000);
  }
  refreshPath();
}

$('#controls').addEventListener('click', (e) => {
  const b = e.target.closest('button[data-action]');
  if (b) runAction(b.dataset.action, b);
});

$('#save-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const name = $('#save-name').value.trim();
  if (!name) return;
  const res = await act('Save behaviour', $('#save-form button'), () => api.saveBehaviour(sid, name, token()), {
    ok: (r) => `Saved “${r.name}”`, done: renderControls,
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
    const res = await act(`Load “${name}”`, b, () => api.loadBehaviour(sid, bid, token()), { ok: `Loaded “${name}”`, done: renderControls });
    if (res !== undefined) {
      state.undone = 0;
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

// Import: an exported behaviour document (file picker) -> POST /api/behaviours.
$('#import-btn').addEventListener('click', () => $('#import-file').click());
$('#import-file').addEventListener('change', async (e) => {
  const file = e.target.files && e.target.files[0];
  e.target.value = '';
  if (!file) return;
  let doc;
  try {
    doc = JSON.parse(await file.text());
  } catch (err) {
    return feedback(`Import refused: ${file.name} is not JSON (${err.message})`, 'error');
  }
  const res = await act(`Import ${file.name}`, $('#import-btn'), () => api.importBehaviour(doc), {
    ok: (r) => `Imported “${r.name}” (${r.robot_model})`,
  });
  if (res !== undefined) refreshBehaviours();
});

// --- wiring: tokens --------------------------------------------------------------------------

// A pasted token is checked with the service (GET .../role) before the page claims Coach; a
// refused one is said so and never stored.
$('#claim-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const tk = $('#claim-token').value.trim();
  const sid = state.sid;
  if (!tk || !sid) return;
  const msg = $('#claim-msg');
  msg.textContent = 'Checking the token…';
  msg.dataset.kind = 'busy';
  let role = null;
  try {
    role = (await api.role(sid, tk)).role;
  } catch (err) {
    const wrong = err instanceof ApiError && (err.status === 401 || err.status === 403);
    msg.textContent = wrong
      ? 'Wrong token: the service refused it. It was not stored; you are still watching.'
      : `Could not check the token (${errorText(err)}): not stored; you are still watching.`;
    msg.dataset.kind = 'error';
    $('#claim-token').value = '';
    // the service's words say it once ("wrong coach token for this session (HTTP 403)")
    feedback(`Take control refused: ${errorText(err)}`, 'error');
    return;
  }
  if (sid !== state.sid) return;
  $('#claim-token').value = '';
  if (role !== 'coach') {
    msg.textContent = 'The service does not take this token as the coach’s: not stored; you are still watching.';
    msg.dataset.kind = 'error';
    feedback('Take control refused: the token is not the coach token', 'error');
    return;
  }
  msg.textContent = '';
  store.setToken(sid, tk);
  state.tokenRejected = false;
  if (state.socket) state.socket.restart();
  openStream();
  feedback('Token accepted: you are the coach', 'ok');
  renderRole();
  renderSessions();
});

// --- wiring: views ---------------------------------------------------------------------------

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
$('#meshcat-toggle').addEventListener('change', (e) => {
  store.setPref('meshcat', e.target.checked);
  renderMeshcat();
});

installShortcuts({
  startOrPause: () => {
    const s = state.session;
    const coaching = (freshTelemetry() || s || {}).coaching;
    runAction(coaching === 'on' ? 'pause' : 'start', $(`[data-testid="btn-${coaching === 'on' ? 'pause' : 'start'}"]`));
  },
  release: () => release(),
});
document.addEventListener('refused-shortcut', () => {
  if (state.sid && !isCoach()) feedback(READ_ONLY, 'warn');
});

// --- issue 10: webcam coaching (src/pose/): the panel streams skeleton gestures on the gesture
// stream; the pointer (or a typed gesture) has the field while it holds one.
initWebcam($('#webcam'), {
  sessionId: () => state.sid, token, session: () => state.session, telemetry: () => state.telemetry,
  path: () => (state.paths ? state.paths.current : null), pathView,
  hold: (g) => stream.hold(g), release: () => stream.release(), busy: () => !!(pathView.pointer || state.typed),
});
// --- end issue 10

setMode(view.mode === 'pull' ? 'pull' : 'push');
setPlane('xy', false);
renderSession();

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
  renderRate();
}, 500);

// For tests and the curious: what the page holds.
window.dmpCoach = {
  chartsHub: charts,
  get charts() {
    return { joints: charts.joints, coupling: charts.coupling, omega: charts.omega };
  },
  pathView,
  stream,
  state,
  get demonstrations() {
    return demonstrationState();
  },
  store,
  /** Hand one message to the page as if the session's WebSocket had delivered it. */
  receive: (msg) => onSocketMessage(msg),
  get stats() {
    const c = stream.counts;
    return {
      telemetry: state.telemetryCount,
      gesturesSent: c.sent, // gesture messages the stream sent (points and releases)
      gesturePoints: c.points,
      gestureReleases: c.releases,
      gesturesAccepted: c.accepted,
      gesturesDropped: c.dropped,
      gestureHeld: c.held,
      gestureErrors: state.gestureErrors,
      gestureWs: stream.ws,
      gestureRole: stream.role,
      ws: state.ws.state,
      role: state.wsRole,
      feedback: feedbackCount(),
    };
  },
};
