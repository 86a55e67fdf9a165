// The start form's movement and joints (issue 18): per robot, the default movement, a stored
// demonstration, an uploaded file (CSV / NPZ) or a recording of the live robot ("Record
// demonstration", with its progress), shown before use (joints over time with their units,
// the extracted frequency, whole periods) with Use / Discard; and the joints that take part
// (checkboxes; a gripper's fingers unticked when the robot names its active joints).

import uPlot from 'uplot';
import { api, ApiError } from './api.js';
import { jointPlot } from './charts.js';
import {
  RECORD_DEFAULT_S, defaultJoints, demoColumns, demoOptionText, demoSummary, jointUnits, jointsField,
  recordDuration, refusalText,
} from './demomodel.js';
import { feedback } from './feedback.js';
import { $, esc } from './state.js';

const demo = {
  robot: null, // the robot the choice is shown for (a RobotOut)
  list: [], // its stored demonstrations (DemonstrationOut)
  pending: null, // an upload or a recording, shown with Use / Discard
  shown: null, // the demonstration in the preview (with time and positions)
  plot: null,
  recording: null, // {timer, started, seconds} while a recording runs
  ticked: new Set(), // joints that take part
  jointsKey: '', // the robot and joint names the checkboxes were made for
  loadSeq: 0, // the newest list request: an older answer is dropped
};

const robotId = () => (demo.robot ? demo.robot.robot_id : null);

/** One message under the choice (and, for an error, the toast and Activity). */
function say(text, kind = 'ok') {
  const el = $('#demo-msg');
  el.textContent = text;
  el.dataset.kind = kind;
  el.hidden = !text;
  if (text && kind === 'error') feedback(text, 'error', { dedupe: false });
}

function refusal(kind, label, err) {
  const status = err instanceof ApiError ? err.status : undefined;
  const detail = err instanceof ApiError ? err.detail : String(err && err.message ? err.message : err);
  return refusalText(kind, label, detail, status);
}

/** Show the movement and joint choice for the robot chosen in the form (on every robot poll:
 * only a new robot, or its joints named at last, rebuilds anything). */
export function renderMovementChoice(robot) {
  const changed = (robot && robot.robot_id) !== robotId();
  demo.robot = robot || null;
  if (changed) {
    demo.pending = null;
    closePreview();
    say('');
    demo.list = [];
    renderSelect();
    if (robot) loadList();
  }
  renderJoints();
  renderBusy();
}

async function loadList(selectId) {
  const rid = robotId();
  if (!rid) return;
  const seq = ++demo.loadSeq;
  let list;
  try {
    list = await api.demonstrations(rid);
  } catch (err) {
    if (seq === demo.loadSeq) say(refusal('delete', 'Listing the stored demonstrations', err), 'warn');
    return;
  }
  if (seq !== demo.loadSeq || rid !== robotId()) return;
  demo.list = Array.isArray(list) ? list : [];
  renderSelect(selectId);
}

function renderSelect(selectId) {
  const sel = $('#f-demonstration');
  const prev = selectId !== undefined ? selectId : sel.value;
  const pendingId = demo.pending && demo.pending.demonstration_id;
  const stored = demo.list.filter((d) => d.demonstration_id !== pendingId);
  sel.innerHTML = '<option value="">default movement</option>' + (stored.length
    ? `<optgroup label="stored demonstrations">${stored
      .map((d) => `<option value="${esc(d.demonstration_id)}">${esc(demoOptionText(d))}</option>`).join('')}</optgroup>`
    : '');
  sel.value = stored.some((d) => d.demonstration_id === prev) ? prev : '';
}

function renderJoints() {
  const box = $('#f-joints');
  const r = demo.robot;
  const names = (r && r.joint_names) || [];
  const key = `${robotId()}|${names.join(',')}`;
  if (key === demo.jointsKey) return;
  demo.jointsKey = key;
  demo.ticked = new Set(defaultJoints(r));
  box.hidden = !names.length;
  box.classList.toggle('long', names.some((n) => n.length > 12)); // one column: names stay readable
  const units = jointUnits(r, names.length);
  const held = r && Array.isArray(r.active_joints) && r.active_joints.length ? 'The robot names its active joints; the others are held.' : '';
  $('#f-joints-list').innerHTML = names
    .map((n, i) => `<label class="joint" title="${esc(n)} (${units[i]})"><input type="checkbox" value="${esc(n)}"
      data-testid="joint-${esc(n)}" ${demo.ticked.has(n) ? 'checked' : ''} /><span>${esc(n)}</span> <small>${units[i]}</small></label>`)
    .join('');
  $('#f-joints-note').textContent = `Unticked joints are held where they are and left out of learning. ${held}`.trim();
}

/** The movement fields of the session request: {demonstration_id?, joints?}. Throws an Error
 * saying what to do when the choice cannot be sent (no joint ticked, a recording running). */
export function movementRequest() {
  if (demo.recording) throw new Error('A recording is running: wait for it, then Use or Discard it');
  const body = {};
  const did = $('#f-demonstration').value;
  if (did) body.demonstration_id = did;
  const joints = jointsField(demo.robot, demo.ticked);
  if (joints) body.joints = joints;
  return body;
}

function closePreview() {
  demo.shown = null;
  if (demo.plot) {
    demo.plot.destroy();
    demo.plot = null;
  }
  $('#demo-preview').hidden = true;
}

/** The preview of a demonstration: summary line and its joints over time (with units). */
async function showPreview(d, pending) {
  let full = d;
  if (!Array.isArray(d.time)) {
    try {
      full = await api.demonstration(d.robot_id || robotId(), d.demonstration_id);
    } catch (err) {
      full = { ...d, time: [], positions: [] };
      say(refusal('delete', 'Showing the demonstration', err), 'warn');
    }
  }
  if (full.robot_id && full.robot_id !== robotId()) return;
  closePreview();
  demo.shown = full;
  const el = $('#demo-preview');
  el.hidden = false;
  el.dataset.pending = pending ? 'true' : 'false';
  $('#demo-title').textContent = pending
    ? `${full.source === 'recorded' ? 'Recorded' : 'Uploaded'}: use it to start the session?`
    : 'The chosen demonstration';
  $('#demo-summary').textContent = demoSummary(full);
  $('#demo-use').hidden = !pending;
  $('#demo-discard').textContent = pending ? 'Discard' : 'Delete';
  $('#demo-discard').title = pending ? 'Delete this recording from the store' : 'Delete this stored demonstration';
  const names = full.joint_names || (demo.robot && demo.robot.joint_names) || [];
  const units = Array.isArray(full.joint_units) ? full.joint_units : jointUnits(demo.robot, names.length);
  const { series, scales, axes } = jointPlot(names, units);
  const chart = $('#demo-chart');
  demo.plot = new uPlot({
    width: Math.max(220, chart.clientWidth || 260),
    height: 150,
    legend: { show: true, live: false },
    cursor: { drag: { x: false, y: false }, points: { show: false } },
    scales: { x: { time: false }, ...scales },
    axes: [{ label: 't (s)', size: 30, labelSize: 12, grid: { stroke: '#e5e7eb' } }, ...axes.map((a) => ({ ...a, size: 44, labelSize: 12 }))],
    series: [{ label: 't' }, ...series],
  }, demoColumns(full), chart);
}

/** The ticked joints for an upload or a recording (undefined: the robot's default), or an
 * Error when none is ticked. */
function tickedJoints() {
  try {
    return jointsField(demo.robot, demo.ticked);
  } catch (err) {
    return err;
  }
}

async function upload(file) {
  const rid = robotId();
  if (!rid || !file) return;
  const joints = tickedJoints();
  if (joints instanceof Error) return say(joints.message, 'error');
  const button = $('#demo-upload');
  button.classList.add('busy');
  demo.busy = true;
  renderBusy();
  say(`Uploading ${file.name}…`, 'busy');
  try {
    const d = await api.uploadDemonstration(rid, file, joints);
    if (rid !== robotId()) return;
    demo.pending = d;
    say(`${file.name}: ${demoSummary(d)}. Use it or discard it.`, 'ok');
    await loadList();
    await showPreview(d, true);
  } catch (err) {
    say(refusal('upload', `Upload of ${file.name}`, err), 'error');
  } finally {
    button.classList.remove('busy');
    demo.busy = false;
    renderBusy();
  }
}

async function record() {
  const rid = robotId();
  if (!rid) return;
  const seconds = recordDuration($('#demo-duration').value);
  if (seconds instanceof Error) return say(seconds.message, 'error');
  const joints = tickedJoints();
  if (joints instanceof Error) return say(joints.message, 'error');
  const bar = $('#demo-progress');
  bar.max = seconds;
  bar.value = 0;
  const started = performance.now();
  const tick = () => {
    const t = Math.min(seconds, (performance.now() - started) / 1000);
    bar.value = t;
    $('#demo-progress-text').textContent = t < seconds
      ? `Recording ${rid}: ${t.toFixed(1)} / ${seconds} s. Keep the robot moving its rhythm.`
      : 'Recorded: finding the frequency and the periods…';
  };
  demo.recording = { started, seconds, timer: setInterval(tick, 100) };
  tick();
  $('#demo-recording').hidden = false;
  say('');
  renderBusy();
  try {
    const d = await api.recordDemonstration(rid, seconds, joints);
    if (rid !== robotId()) return;
    demo.pending = d;
    say(`Recorded ${seconds} s: ${demoSummary(d)}. Use it or discard it.`, 'ok');
    await loadList();
    await showPreview(d, true);
  } catch (err) {
    say(refusal('record', `Recording on ${rid}`, err), 'error');
  } finally {
    clearInterval(demo.recording.timer);
    demo.recording = null;
    $('#demo-recording').hidden = true;
    renderBusy();
  }
}

function use() {
  const d = demo.pending;
  if (!d) return;
  demo.pending = null;
  renderSelect(d.demonstration_id);
  showPreview(demo.shown || d, false);
  say(`The session will start from this demonstration (${demoSummary(d)}).`, 'ok');
}

async function discard() {
  const d = demo.shown || demo.pending;
  const rid = robotId();
  if (!d || !rid) return;
  const button = $('#demo-discard');
  button.classList.add('busy');
  try {
    await api.deleteDemonstration(rid, d.demonstration_id);
    if (demo.pending && demo.pending.demonstration_id === d.demonstration_id) demo.pending = null;
    closePreview();
    say(`Demonstration deleted; the default movement is chosen.`, 'ok');
    await loadList('');
  } catch (err) {
    say(refusal('delete', 'Deleting the demonstration', err), 'error');
  } finally {
    button.classList.remove('busy');
  }
}

/** Nothing else to start while a recording or an upload runs. */
function renderBusy() {
  const busy = !!demo.recording || !!demo.busy;
  const none = !robotId();
  for (const id of ['#demo-record', '#demo-upload', '#f-demonstration', '#demo-duration']) $(id).disabled = busy || none;
  $('#f-submit').disabled = busy || none;
}

/** Wire the choice's controls once. */
export function initDemonstrations() {
  $('#demo-duration').value = String(RECORD_DEFAULT_S);
  $('#f-demonstration').addEventListener('change', (e) => {
    const did = e.target.value;
    const d = demo.list.find((x) => x.demonstration_id === did);
    if (demo.pending) demo.pending = null;
    if (d) showPreview(d, false);
    else closePreview();
    say('');
  });
  $('#demo-upload').addEventListener('click', () => $('#demo-file').click());
  $('#demo-file').addEventListener('change', (e) => {
    const file = e.target.files && e.target.files[0];
    e.target.value = '';
    upload(file);
  });
  $('#demo-record').addEventListener('click', () => record());
  $('#demo-use').addEventListener('click', use);
  $('#demo-discard').addEventListener('click', discard);
  $('#f-joints-list').addEventListener('change', (e) => {
    const c = e.target.closest('input[type=checkbox]');
    if (!c) return;
    if (c.checked) demo.ticked.add(c.value);
    else demo.ticked.delete(c.value);
  });
}

/** For tests: what the choice holds. */
export const demonstrationState = () => ({
  robot: robotId(), list: demo.list.map((d) => d.demonstration_id), pending: demo.pending && demo.pending.demonstration_id,
  shown: demo.shown && demo.shown.demonstration_id, recording: !!demo.recording, ticked: [...demo.ticked],
  plotSeries: demo.plot ? demo.plot.series.slice(1).map((s) => s.label) : [],
});
