// The session bar's controls: coaching start / pause / stop, undo / redo, original / coached,
// end session. Each is one API call by the coach; its reply carries the session state.

import { api } from './api.js';
import { act, feedback } from './feedback.js';
import { READ_ONLY } from './lists.js';
import { refreshSessions, sessionsEdited } from './polling.js';
import { redoCount, renderControls } from './role.js';
import { applySession, refreshPath, selectSession } from './session.js';
import { $, freshTelemetry, isCoach, state, token } from './state.js';
import * as store from './store.js';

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

/** Run control `name` (its button `button` shows it busy), with feedback either way. */
export async function runAction(name, button) {
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const a = ACTIONS[name];
  if (!isCoach()) return feedback(`${a.label} refused: ${READ_ONLY}`, 'error');
  if (name === 'delete') return endSession(sid, a, button);
  const before = state.session;
  const res = await act(a.label, button, () => a.run(sid, token()), { ok: a.ok, done: renderControls });
  if (res === undefined) return;
  if (name === 'undo') state.undone++;
  else if (name === 'redo') state.undone = Math.max(0, state.undone - 1);
  else if (name === 'stop' || (name === 'start' && before && before.coaching === 'off')) state.undone = 0; // a new step: nothing to redo
  applySession(a.session(res));
  if (name === 'coached' && redoCount(state.session) > 0) offerRedo();
  refreshPath();
}

/** "End session", after the user confirms; a recorded session's recording is kept (linked). */
async function endSession(sid, a, button) {
  const recorded = !!(state.session && state.session.recording); // null: not recorded
  const kept = recorded ? ` Its recording is kept: download it from ${location.origin}${keptRecordingUrl(sid)} (linked in Activity).` : '';
  if (!confirm(`End this session? Unsaved coaching is lost.${kept}`)) return;
  const opts = recorded ? { ok: `${a.ok}; its recording is kept`, link: { href: keptRecordingUrl(sid), text: '↓ Recording' } } : { ok: a.ok };
  const res = await act(a.label, button, () => a.run(sid, token()), { ...opts, done: renderControls });
  if (res === undefined) return;
  sessionsEdited();
  store.setToken(sid, null);
  selectSession(null);
  refreshSessions();
}

/** "Coached" plays the current weights: a step undone before is not in them. Say so. */
function offerRedo() {
  feedback('Coached plays the current weights; the step you undid is not in them: Redo (R) brings it back', 'warn');
  const redo = $('[data-testid="btn-redo"]');
  redo.classList.add('offer');
  setTimeout(() => redo.classList.remove('offer'), 4000);
}

/** The Space shortcut: start coaching, or pause it while on. */
export function startOrPause() {
  const coaching = (freshTelemetry() || state.session || {}).coaching;
  const name = coaching === 'on' ? 'pause' : 'start';
  runAction(name, $(`[data-testid="btn-${name}"]`));
}

export function initActions() {
  $('#controls').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-action]');
    if (b) runAction(b.dataset.action, b);
  });
}
