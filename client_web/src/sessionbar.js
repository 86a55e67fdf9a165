// The session bar: the open session's title and chips (coaching, pattern, version, steps), the
// active controls, the recording link, and the 3-D view beside it. Renders from the page state.

import { renderRate } from './coach.js';
import { robotLabel } from './demomodel.js';
import { renderRobotIndicator, renderWsIndicator } from './indicators.js';
import { behaviourName, patternText } from './lists.js';
import { redoCount, renderRole } from './role.js';
import { $, $$, esc, freshTelemetry, state } from './state.js';
import * as store from './store.js';

export function renderSession() {
  const s = state.session;
  $('#session-title').textContent = s ? robotLabel(s.robot_id, s.model) : state.sid ? 'Session…' : 'No session selected';
  if (!s) $('#session-chips').innerHTML = '';
  else renderChips(s);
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

function renderChips(s) {
  // The telemetry is newer than the session state, but only while it flows: stale (robot
  // gone, stream stalled) it would hide what a control just changed.
  const t = freshTelemetry();
  const { coaching, pattern, behaviour_version: version } = t || s;
  const version_ = Math.max(version ?? 0, s.behaviour_version ?? 0);
  const words = patternText({ ...s, coaching, pattern, behaviour_version: version_ });
  const redo = redoCount(s);
  $('#session-chips').innerHTML = `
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

/** The 3-D view's switch. */
export function initSessionBar() {
  $('#meshcat-toggle').addEventListener('change', (e) => {
    store.setPref('meshcat', e.target.checked);
    renderMeshcat();
  });
}
