// The sidebar's controls (lists.js renders it): the start form (robot, paper defaults, start
// session), and opening a session from the session list or the robot list.

import { api } from './api.js';
import { movementRequest } from './demonstrations.js';
import { act, feedback } from './feedback.js';
import { chosenRobot, fillCouplingDefaults, onRobotChosen } from './lists.js';
import { refreshSessions, sessionsEdited } from './polling.js';
import { applySession, selectSession } from './session.js';
import { $, state } from './state.js';
import * as store from './store.js';

/** The start form's request: POST /api/sessions (SessionCreate). Throws on a bad movement. */
function sessionRequest(f) {
  const body = {
    robot_id: f.robot_id.value,
    learner: f.learner.value,
    coupling: {
      gamma: Number(f.gamma.value),
      eta: Number(f.eta.value),
      r_m: Number(f.r_m.value),
      beta: Number(f.beta.value),
    },
  };
  if (f.behaviour_id.value) body.behaviour_id = f.behaviour_id.value;
  return Object.assign(body, movementRequest()); // issue 18: demonstration_id, joints
}

async function startSession(e) {
  e.preventDefault();
  let body;
  try {
    body = sessionRequest(e.currentTarget);
  } catch (err) {
    return feedback(`Start session refused: ${err.message}`, 'error', { dedupe: false });
  }
  const res = await act('Start session', $('#f-submit'), () => api.createSession(body), {
    ok: (r) => `Session started on ${r.session.robot_id}; you are its coach`,
  });
  if (!res) return;
  const sid = res.session.session_id;
  sessionsEdited();
  store.setToken(sid, res.coach_token);
  state.sessions = [...state.sessions.filter((s) => s.session_id !== sid), res.session];
  selectSession(sid);
  applySession(res.session);
  refreshSessions();
}

/** A robot clicked in the list: its session, else the start form for it. */
function openRobot(rid) {
  const sess = state.sessions.find((s) => s.robot_id === rid);
  if (sess) return selectSession(sess.session_id);
  $('#f-robot').value = rid;
  $('#f-robot').dataset.picked = '1';
  onRobotChosen();
}

export function initStartForm() {
  $('#f-robot').addEventListener('change', (e) => {
    e.target.dataset.picked = '1'; // the user's choice: no longer moved to a robot without a session
    onRobotChosen();
  });
  $('#f-defaults').addEventListener('click', () => {
    fillCouplingDefaults(chosenRobot());
    feedback("Coaching field reset to the paper's values", 'ok');
  });
  $('#session-form').addEventListener('submit', startSession);
}

export function initListClicks() {
  $('#session-list').addEventListener('click', (e) => {
    const li = e.target.closest('li[data-sid]');
    if (li) selectSession(li.dataset.sid);
  });
  $('#session-list').addEventListener('keydown', (e) => {
    const li = e.target.closest('li[data-sid]');
    if (li && (e.key === 'Enter' || e.key === ' ')) {
      e.preventDefault();
      e.stopPropagation(); // not the Space shortcut
      selectSession(li.dataset.sid);
    }
  });
  $('#robot-list').addEventListener('click', (e) => {
    const li = e.target.closest('li[data-robot]');
    if (li) openRobot(li.dataset.robot);
  });
}
