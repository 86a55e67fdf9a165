// The sidebar's lists: live robots (and the start form's robot choice with the paper's
// coaching defaults), saved behaviours, sessions. Each renders from the page state.

import * as store from './store.js';
import { $, esc, isCoach, state } from './state.js';
import { linkText, robotLabel } from './demomodel.js';
import { renderMovementChoice } from './demonstrations.js';

export const READ_ONLY = "Read-only: you are watching without this session's coach token (paste it in “Take control”)";

let robotsHtml = null; // what the robot list shows now

/** Re-render the robot list only when its content changed (an element a user points at stays). */
export function renderRobots() {
  const ul = $('#robot-list');
  let html;
  if (!state.robots.length) {
    html = `<li class="empty">${state.apiOk === false ? 'API unreachable.' : 'No live robot. Start one with <code>dmp-coach sim</code>.'}</li>`;
  } else {
    html = state.robots
      .map((r) => {
        const rid = r.robot_id;
        const sess = r.session_id || state.sessions.find((s) => s.robot_id === rid);
        const model = r.model && r.model !== rid ? `${esc(r.model)} · ` : '';
        const about = r.model ? `${model}${esc(r.n_joints)} joints` : 'model unknown (no answer yet)';
        const lt = linkText(r.link);
        const link = lt ? `<div class="link small muted" data-testid="robot-link-${esc(rid)}"
          title="${esc(`${r.link.joint_states} → ${r.link.commands}; model from ${r.link.description || 'its info'}`)}">${esc(lt)}</div>` : '';
        return `<li class="robot" data-robot="${esc(rid)}" data-testid="robot-${esc(rid)}" title="${esc(robotLabel(rid, r.model))}">
          ${sess ? `<span class="tag">in session</span>` : ''}
          <i class="dot ${r.alive ? 'ok' : 'down'}"></i><b>${esc(rid)}</b> <span class="muted">${about}</span>${link}</li>`;
      })
      .join('');
  }
  if (html !== robotsHtml) {
    robotsHtml = html;
    ul.innerHTML = html;
  }
  // The form's robot choice, keeping the current selection.
  const sel = $('#f-robot');
  const prev = sel.value;
  const ids = state.robots.map((r) => r.robot_id);
  const same = ids.length === sel.options.length && ids.every((id, i) => sel.options[i].value === id);
  const labels = state.robots.map((r) => robotLabel(r.robot_id, r.model));
  if (!same || labels.some((l, i) => sel.options[i].textContent !== l)) {
    sel.innerHTML = state.robots.map((r, i) => `<option value="${esc(r.robot_id)}">${esc(labels[i])}</option>`).join('');
    if (ids.includes(prev)) sel.value = prev;
  }
  // Until the user picks one, the form offers a robot that has no session yet.
  const busy = (rid) => state.robots.some((r) => r.robot_id === rid && r.session_id) || state.sessions.some((s) => s.robot_id === rid);
  if (!sel.dataset.picked && busy(sel.value)) {
    const free = ids.find((id) => !busy(id));
    if (free) sel.value = free;
  }
  if (sel.value !== prev || !same) onRobotChosen();
  else renderMovementChoice(chosenRobot());
}

/** The robot chosen in the start form (undefined when none is listed). */
export function chosenRobot() {
  return state.robots.find((r) => r.robot_id === $('#f-robot').value);
}

export function onRobotChosen() {
  fillCouplingDefaults(chosenRobot());
  renderBehaviourChoice();
  renderMovementChoice(chosenRobot());
}

const round = (v) => (Number.isFinite(v) ? Number(v.toPrecision(6)) : '');

export function fillCouplingDefaults(robot) {
  // null while the robot's model is unknown; a URDF robot's are scaled from its reach
  const c = robot && (robot.coupling_defaults || robot.paper_coupling);
  if (!c) return;
  $('#f-gamma').value = round(c.gamma);
  $('#f-eta').value = round(c.eta);
  $('#f-rm').value = round(c.r_m);
  $('#f-beta').value = round(c.beta);
  const whose = robot.kind === 'urdf'
    ? `The values for ${robot.robot_id}, scaled from its reach${Number.isFinite(robot.reach) ? ` (${round(robot.reach)} m)` : ''}`
    : `The paper's values for ${robot.model}`;
  $('#f-paper').textContent = `${whose}: γ ${round(c.gamma)}, η ${round(c.eta)} 1/m, r_m ${round(c.r_m)} m, β ${round(c.beta)}.`;
}

export function renderBehaviourChoice() {
  const robot = chosenRobot();
  const sel = $('#f-behaviour');
  const prev = sel.value;
  const fits = state.behaviours.filter((b) => !robot || b.robot_model === robot.model);
  const html = '<option value="">the movement above (learned)</option>' +
    fits.map((b) => `<option value="${esc(b.id)}">saved: ${esc(b.name)}</option>`).join('');
  if (sel.dataset.html === html) return; // unchanged: an open choice stays open
  sel.dataset.html = html;
  sel.innerHTML = html;
  if (fits.some((b) => b.id === prev)) sel.value = prev;
}

export function behaviourName(bid) {
  const b = state.behaviours.find((x) => x.id === bid);
  return b ? b.name : bid;
}

let behavioursHtml = null; // what the behaviour list shows now

/** Re-render the behaviour list only when its content changed (a click on Load lands). */
export function renderBehaviours() {
  const ul = $('#behaviour-list');
  let html;
  if (!state.behaviours.length) {
    html = '<li class="empty">None saved yet.</li>';
  } else {
    const model = state.session && state.session.model;
    const coach = isCoach();
    html = state.behaviours
      .map((b) => {
        const fits = !model || b.robot_model === model;
        const why = !state.sid ? 'Open a session first' : !fits ? `Made for ${b.robot_model}, not ${model}` : !coach ? READ_ONLY : 'Load these weights into the open session (undoable)';
        return `<li class="behaviour" data-bid="${esc(b.id)}" data-name="${esc(b.name)}">
          <div><b>${esc(b.name)}</b> <span class="muted">${esc(b.robot_model)} · ${esc(b.steps)} step${b.steps === 1 ? '' : 's'} · ${
            new Date(b.created_at * 1000).toLocaleString()}</span></div>
          <div class="row">
            <button data-bact="load" ${fits && state.sid && coach ? '' : 'disabled'} title="${esc(why)}">Load</button>
            <button data-bact="export" title="Download as JSON (Import reads it back)">Export</button>
          </div></li>`;
      })
      .join('');
  }
  if (html !== behavioursHtml) {
    behavioursHtml = html;
    ul.innerHTML = html;
  }
  renderBehaviourChoice();
}

let sessionsHtml = null; // what the session list shows now

/** Re-render the session list only when its content changed (it keeps keyboard focus). */
export function renderSessions() {
  const html = !state.sessions.length ? '<li class="empty">No sessions yet.</li>' : state.sessions
    .map((s) => {
      const sid = s.session_id;
      const mine = !!store.getToken(sid);
      return `<li class="session ${sid === state.sid ? 'selected' : ''}" data-sid="${esc(sid)}" tabindex="0">
        <div><b>${esc(s.robot_id)}</b> ${s.model && s.model !== s.robot_id ? `<span class="muted">${esc(s.model)}</span>` : ''}
        <span class="tag ${mine ? 'coach' : 'watch'}">${mine ? 'coach' : 'watch'}</span></div>
        <div class="chips small">
          <span class="chip coaching-${esc(s.coaching)}">coaching ${esc(s.coaching)}</span>
          <span class="chip">${esc(patternText(s))}</span>
          <span class="chip robot-${esc(s.robot)}">robot ${esc(s.robot)}</span>
        </div></li>`;
    })
    .join('');
  if (html === sessionsHtml) return;
  sessionsHtml = html;
  $('#session-list').innerHTML = html;
}

/** What the session plays, in words that say the truth before any coaching: the service
 * calls the current weights "coached" even when no step changed them yet. */
export function patternText({ pattern, steps, behaviour_version: version, behaviour_id: bid, coaching }) {
  if (pattern === 'original') return 'original';
  if (coaching !== 'off') return steps ? 'coached (step running)' : 'coaching (first step running)';
  if (!steps && !bid) return version ? 'original (every step undone)' : 'original (not coached yet)';
  return 'coached';
}
