// The sidebar's polls: live robots (also the API indicator), sessions (restoring the tab's
// session after a reload, noticing the open one ended) and saved behaviours.
//
// The API's objects are read exactly as docs/architecture.md and server/api/schemas.py define
// them: robots {robot_id, model, paper_coupling, session_id, ...}, behaviours {id, name,
// robot_model, ...}.

import { api, ApiError } from './api.js';
import { feedback } from './feedback.js';
import { renderApiIndicator, renderRobotIndicator } from './indicators.js';
import { renderBehaviours, renderRobots, renderSessions } from './lists.js';
import { applySession, selectSession } from './session.js';
import { state, view } from './state.js';
import * as store from './store.js';

const POLL_ROBOTS_MS = 2000;
const POLL_SESSIONS_MS = 2000;
const POLL_BEHAVIOURS_MS = 5000;

/** Run `fn` now and every `ms`, never two at once. */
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

/** This page created or ended a session: a sessions poll under way carries a stale list. */
export function sessionsEdited() {
  sessionsEpoch++;
}

export async function refreshSessions() {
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

export async function refreshBehaviours() {
  try {
    state.behaviours = await api.behaviours();
  } catch {
    return;
  }
  renderBehaviours();
}

/** Start the three polls (each runs at once). */
export function pollLists() {
  poller(refreshRobots, POLL_ROBOTS_MS);
  poller(refreshSessions, POLL_SESSIONS_MS);
  poller(refreshBehaviours, POLL_BEHAVIOURS_MS);
}
