// Feedback for every action: a toast and a numbered line in Activity (each line's data-seq),
// the API's refusal text shown as it comes.

import { ApiError } from './api.js';
import { $ } from './state.js';

let toastTimer = 0;
let lastToast = { text: '', at: 0 };
let count = 0; // activity lines ever written

export const feedbackCount = () => count;

/** A toast and an Activity line. An equal message within 2 s is dropped (no storm of equal
 * warnings), except with `dedupe: false`: the outcome of each action the user took is always
 * written (two quick Undos are two lines). `link` ({href, text}) ends the Activity line with a
 * download link (e.g. an ended session's kept recording). */
export function feedback(text, kind = 'ok', { dedupe = true, link = null } = {}) {
  const now = performance.now();
  if (dedupe && text === lastToast.text && now - lastToast.at < 2000) return;
  lastToast = { text, at: now };
  const toast = $('#toast');
  toast.textContent = text;
  toast.className = `show ${kind}`;
  toast.dataset.kind = kind;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (toast.className = ''), kind === 'error' ? 6000 : 3000);
  const li = document.createElement('li');
  li.className = kind;
  li.dataset.kind = kind;
  li.dataset.seq = String(++count);
  const time = new Date().toLocaleTimeString();
  li.innerHTML = `<time>${time}</time> `;
  li.appendChild(document.createTextNode(text));
  if (link) {
    const a = document.createElement('a');
    a.href = link.href;
    a.download = '';
    a.textContent = link.text;
    li.appendChild(document.createTextNode(' '));
    li.appendChild(a);
  }
  const log = $('#activity');
  log.prepend(li);
  while (log.children.length > 60) log.lastChild.remove();
}

export function errorText(err) {
  if (err instanceof ApiError) return err.status ? `${err.detail} (HTTP ${err.status})` : err.detail;
  return String(err && err.message ? err.message : err);
}

/** Run one user action with a busy button, then report success or the API's refusal;
 * afterwards `done()` puts the controls back as the role allows. */
export async function act(label, button, fn, { ok, done, link } = {}) {
  if (button) {
    button.classList.add('busy');
    button.disabled = true;
  }
  try {
    const result = await fn();
    feedback(typeof ok === 'function' ? ok(result) : ok || `${label}: done`, 'ok', { dedupe: false, link });
    return result;
  } catch (err) {
    feedback(`${label} refused: ${errorText(err)}`, 'error', { dedupe: false });
    return undefined;
  } finally {
    if (button) {
      button.classList.remove('busy');
      button.disabled = false;
    }
    if (done) done();
  }
}
