// The selected session: choosing one, its WebSocket (telemetry and pushed session state), the
// live plots, and the polls of its state and paths. The session bar renders it (sessionbar.js).
//
// The API's objects are read exactly as docs/architecture.md and server/api/schemas.py define
// them: sessions (SessionState) {session_id, robot_id, parameters.coupling, ...}.

import { api } from './api.js';
import { Charts, couplingNorm } from './charts.js';
import { openStream, pathView, release, renderRate, setPlane, setTypedDims } from './coach.js';
import { jointUnits } from './demomodel.js';
import { feedback } from './feedback.js';
import { renderRobotIndicator, renderWsIndicator } from './indicators.js';
import { renderSessions } from './lists.js';
import { PLANES } from './pathview.js';
import { renderSession } from './sessionbar.js';
import { SessionSocket } from './socket.js';
import { $, state, token, view } from './state.js';
import * as store from './store.js';
import { checkStoredToken } from './tokens.js';

const POLL_SESSION_MS = 1000; // only while the WebSocket does not push the session state
const STATE_STALE_MS = 5000; // the WebSocket pushes it once a second; poll only if it stays silent
const POLL_PATH_MS = 1000;
const INDICATORS_MS = 500;

export const charts = new Charts({ joints: $('#chart-joints'), coupling: $('#chart-coupling'), omega: $('#chart-omega') });

/** A behaviour version seen (session state or telemetry): on a change the paths are re-fetched. */
function noteVersion(version) {
  if (state.lastVersion !== null && version !== state.lastVersion) refreshPath();
  state.lastVersion = version;
}

/** Take `s` as the open session's state (a reply, a poll or the socket's push) and render it. */
export function applySession(s) {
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

/** Open session `sid` (null: none): what the page held of the previous one goes. */
export function selectSession(sid) {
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

/** One message of the session's WebSocket: telemetry (50 Hz), the session state, an error. */
export function onSocketMessage(msg) {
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

/** Fetch the open session's original and current paths (once at a time; a call meanwhile
 * fetches again afterwards). */
export async function refreshPath() {
  const sid = state.sid;
  if (!sid) return;
  if (pathBusy) {
    pathAgain = true;
    return;
  }
  pathBusy = true;
  try {
    showPaths(sid, await api.path(sid));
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

function showPaths(sid, p) {
  if (sid !== state.sid) return;
  state.paths = p;
  if (!view.planes[sid] && p.original.length) setPlane(bestPlane(p.original), false);
  pathView.setPaths(p.original, p.current);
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

/** Poll the open session's state (only while the WebSocket does not push it: socket down, or
 * open but silent) and paths, and keep the indicators current. */
export function pollSession() {
  setInterval(() => {
    if (state.ws.state !== 'open' || performance.now() - state.stateAt > STATE_STALE_MS) refreshSession();
  }, POLL_SESSION_MS);
  setInterval(refreshPath, POLL_PATH_MS);
  setInterval(() => {
    renderWsIndicator();
    renderRobotIndicator();
    renderRate();
  }, INDICATORS_MS);
}
