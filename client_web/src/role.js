// The page's role in the open session (coach with its token, else watcher) and the controls
// it allows: a watcher's are off, with the reason as tooltip.

import { READ_ONLY, renderBehaviours } from './lists.js';
import { renderShare } from './share.js';
import { $, $$, state, token } from './state.js';

/** The controls that change the session: off for a watcher, with the reason as tooltip. */
const COACH_CONTROLS = '#controls [data-action], #save-form input, #save-form button, #typed-form input, #typed-form button';

export function renderRole() {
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
export function redoCount(s) {
  if (!s) return 0;
  if (Number.isFinite(s.redo_steps)) return s.redo_steps;
  if (typeof s.can_redo === 'boolean') return s.can_redo ? Math.max(1, state.undone) : 0;
  return state.undone || null;
}

export function renderControls() {
  const watching = !!state.sid && !token();
  for (const c of $$(COACH_CONTROLS)) {
    if (c.classList.contains('busy')) continue;
    c.disabled = watching;
    if (!c.dataset.title) c.dataset.title = c.title || '';
    c.title = watching ? READ_ONLY : c.dataset.title;
  }
  $('#controls').title = watching ? READ_ONLY : '';
  renderRedo(watching);
  renderBehaviours();
}

function renderRedo(watching) {
  const redo = $('[data-testid="btn-redo"]');
  const n = redoCount(state.session);
  redo.dataset.available = n === null ? '' : String(n);
  if (!watching && !redo.classList.contains('busy')) {
    redo.disabled = n === 0;
    redo.title = n ? `Redo the step last undone (${n} to redo)` : n === 0 ? 'Nothing to redo (undo a step first)' : 'Redo the step last undone';
  }
}
