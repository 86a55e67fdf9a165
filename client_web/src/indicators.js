// The connection state in the top bar: the API, the session's stream (WebSocket) and its robot.

import { $, freshTelemetry, state, TELEMETRY_STALE_MS } from './state.js';

function setIndicator(id, st, text, title = '') {
  const el = $(id);
  el.dataset.state = st;
  $('b', el).textContent = text;
  el.title = title;
}

export function renderApiIndicator() {
  if (state.apiOk === null) setIndicator('#ind-api', 'unknown', '…');
  else if (state.apiOk) setIndicator('#ind-api', 'ok', 'ok');
  else setIndicator('#ind-api', 'down', 'unreachable', 'the API does not answer; retrying');
}

export function renderWsIndicator() {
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
  const t = freshTelemetry();
  if (!t && state.apiOk === false) return 'unknown'; // nobody to ask
  let st = t ? t.robot : s.robot;
  if (state.robotsLoaded && state.apiOk && !state.robots.some((r) => r.robot_id === s.robot_id && r.alive)) st = 'gone';
  return st;
}

export function renderRobotIndicator() {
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
