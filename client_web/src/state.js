// What the page holds, shared by its modules: the DOM helpers, the page state, the tab's view
// state (store.js) and the open session's coach token.

import * as store from './store.js';

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

export function esc(s) {
  return String(s ?? '').replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]);
}

export const view = store.getView();
if (!view.planes) view.planes = {};

export const state = {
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
  gestureErrors: 0,
  lastVersion: null,
  paths: null,
  stateAt: -Infinity, // when the WebSocket last pushed the session state
  socketEverOpen: false, // per session: the next open is a reconnection
  tokenRejected: false, // per session: reported once
  wsRole: null,
  undone: 0, // steps this page undid and may redo (when the session state does not say)
  heldSince: null, // when the current gesture (pointer or typed) began, performance.now()
  typed: null, // the typed gesture being applied {kind: 'point', o, d}
};

/** Telemetry older than this is stale: the robot is gone or the stream stalled. */
export const TELEMETRY_STALE_MS = 2000;

/** The latest telemetry while it is fresh (robot there, stream flowing), else null. */
export function freshTelemetry() {
  return state.telemetry && performance.now() - state.telemetryAt < TELEMETRY_STALE_MS ? state.telemetry : null;
}

/** The open session's coach token (null: watching). */
export const token = () => store.getToken(state.sid);

/** The open session's coach token is held by this page: it may change the session. */
export const isCoach = () => !!(state.sid && token());
