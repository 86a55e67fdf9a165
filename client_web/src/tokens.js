// The open session's coach token: "Take control" with a pasted token, and a stored token the
// service refuses. A token is checked with the service (GET .../role) before the page claims
// Coach; a refused one is said so and never stored (or forgotten).

import { api, ApiError } from './api.js';
import { openStream } from './coach.js';
import { errorText, feedback } from './feedback.js';
import { renderSessions } from './lists.js';
import { renderRole } from './role.js';
import { $, state, token } from './state.js';
import * as store from './store.js';

const refusedByService = (err) => err instanceof ApiError && (err.status === 401 || err.status === 403);

/** The socket says this browser's stored token is not the coach's: check it once over REST and
 * forget it if the service refuses it (a wrong token never stays). */
export async function checkStoredToken() {
  const sid = state.sid;
  const tk = token();
  if (!tk || state.tokenRejected) return;
  state.tokenRejected = true;
  try {
    await api.role(sid, tk);
  } catch (err) {
    if (refusedByService(err) && sid === state.sid && token() === tk) {
      store.setToken(sid, null);
      feedback("The service does not accept this browser's coach token: forgotten, watching only", 'warn');
      openStream();
      renderSessions();
      renderRole();
    }
  }
}

function say(text, kind) {
  const msg = $('#claim-msg');
  msg.textContent = text;
  msg.dataset.kind = kind;
}

/** The service's answer ({role}) for token `tk` in session `sid`, or null when it refuses it (said). */
async function askRole(sid, tk) {
  try {
    return { role: (await api.role(sid, tk)).role };
  } catch (err) {
    say(refusedByService(err)
      ? 'Wrong token: the service refused it. It was not stored; you are still watching.'
      : `Could not check the token (${errorText(err)}): not stored; you are still watching.`, 'error');
    $('#claim-token').value = '';
    // the service's words say it once ("wrong coach token for this session (HTTP 403)")
    feedback(`Take control refused: ${errorText(err)}`, 'error');
    return null;
  }
}

async function claim(e) {
  e.preventDefault();
  const tk = $('#claim-token').value.trim();
  const sid = state.sid;
  if (!tk || !sid) return;
  say('Checking the token…', 'busy');
  const answer = await askRole(sid, tk);
  if (answer === null || sid !== state.sid) return;
  $('#claim-token').value = '';
  if (answer.role !== 'coach') {
    say('The service does not take this token as the coach’s: not stored; you are still watching.', 'error');
    feedback('Take control refused: the token is not the coach token', 'error');
    return;
  }
  $('#claim-msg').textContent = '';
  store.setToken(sid, tk);
  state.tokenRejected = false;
  if (state.socket) state.socket.restart();
  openStream();
  feedback('Token accepted: you are the coach', 'ok');
  renderRole();
  renderSessions();
}

export function initClaim() {
  $('#claim-form').addEventListener('submit', claim);
}
