// Keyboard shortcuts and the help overlay ("?"). Keys act only when no text field has the
// focus; each is a click on the control it names, so the same checks and feedback apply.

import { $ } from './state.js';

/** key -> [what it does (help overlay), how]: `how` is a data-testid to click or a function. */
export const SHORTCUTS = [
  [' ', 'Space', 'start coaching, or pause it while on', 'start-or-pause'],
  ['s', 'S', 'stop coaching (ends the step: undoable)', 'btn-stop'],
  ['u', 'U', 'undo the last step', 'btn-undo'],
  ['r', 'R', 'redo the step last undone', 'btn-redo'],
  ['o', 'O', 'play the original pattern', 'btn-original'],
  ['c', 'C', 'play the coached pattern', 'btn-coached'],
  ['Escape', 'Esc', 'release the gesture (the field switches off); close this help', 'release'],
  ['?', '?', 'show or hide this help', 'help'],
];

function typing(target) {
  const t = target && target.tagName;
  return t === 'INPUT' || t === 'SELECT' || t === 'TEXTAREA' || (target && target.isContentEditable);
}

export function toggleHelp(show) {
  const el = $('#help');
  el.hidden = show === undefined ? !el.hidden : !show;
  if (!el.hidden) $('#help-close').focus();
}

/** @param {{ startOrPause: () => void, release: () => void }} actions */
export function installShortcuts({ startOrPause, release }) {
  $('#help-keys').innerHTML = SHORTCUTS.map(([, label, what]) => `<tr><td><kbd>${label}</kbd></td><td>${what}</td></tr>`).join('');
  $('#help-close').addEventListener('click', () => toggleHelp(false));
  $('#btn-help').addEventListener('click', () => toggleHelp());
  $('#help').addEventListener('click', (e) => {
    if (e.target === e.currentTarget) toggleHelp(false);
  });
  document.addEventListener('keydown', (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.key === 'Escape') {
      if (!$('#help').hidden) toggleHelp(false);
      release();
      return;
    }
    if (typing(e.target)) return;
    const hit = SHORTCUTS.find(([key]) => key === (e.key.length === 1 ? e.key.toLowerCase() : e.key) || key === e.key);
    if (!hit) return;
    e.preventDefault();
    if (e.target && e.target.tagName === 'BUTTON') e.target.blur(); // its own activation must not follow
    const how = hit[3];
    if (how === 'help') toggleHelp();
    else if (how === 'start-or-pause') startOrPause();
    else if (how === 'release') release();
    else {
      const b = document.querySelector(`[data-testid="${how}"]`);
      if (b && !b.disabled) b.click();
      else if (b) b.dispatchEvent(new CustomEvent('refused-shortcut', { bubbles: true }));
    }
  });
}
