// "Share control" (issue 20, item 7): the coach sees its own coach token (it lives in this
// browser's storage only) and copies it, so another browser can paste it into "Take control".

import { $, isCoach, state, token } from './state.js';

/** Copy text to the clipboard: the async Clipboard API, else a selected field and
 * execCommand (pages served over plain http on another host have no Clipboard API).
 * Resolves true when copied. */
export async function copyText(text, field) {
  try {
    if (navigator.clipboard && window.isSecureContext) {
      await navigator.clipboard.writeText(text);
      return true;
    }
  } catch {
    /* refused (permission, focus): try the old way */
  }
  if (!field) return false;
  field.focus();
  field.select();
  try {
    return document.execCommand('copy');
  } catch {
    return false;
  }
}

function say(text, kind) {
  const el = $('#share-msg');
  el.textContent = text;
  el.dataset.kind = kind;
}

/** Show or hide the button and the panel as the role allows (only the coach has a token). */
export function renderShare() {
  const coach = isCoach();
  $('#btn-share').hidden = !coach;
  const panel = $('#share-panel');
  if (!coach) panel.hidden = true;
  else if (!panel.hidden) $('#share-token').value = token();
}

async function copy() {
  const tk = token();
  if (!tk) return;
  const ok = await copyText(tk, $('#share-token'));
  say(ok ? 'Copied. Paste it into “Take control” in the other browser.'
    : 'Could not copy: select the token above and copy it (Ctrl+C).', ok ? 'ok' : 'error');
}

export function initShare() {
  $('#btn-share').addEventListener('click', () => {
    const panel = $('#share-panel');
    panel.hidden = !panel.hidden;
    if (panel.hidden) return;
    $('#share-token').value = token() || '';
    $('#share-sid').textContent = state.sid || '';
    say('', '');
    $('#share-token').select();
  });
  $('#share-copy').addEventListener('click', copy);
  $('#share-close').addEventListener('click', () => ($('#share-panel').hidden = true));
  $('#share-token').addEventListener('focus', (e) => e.target.select());
}
