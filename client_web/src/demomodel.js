// Pure helpers of the start form's movement and joint choice (issue 18): joint units, which
// joints take part by default, what a demonstration's summary says, the request fields, and
// the one message an API refusal becomes. No DOM here, so `npm test` runs them in Node.

/** Shortest and longest recording the API takes, s (POST .../demonstrations/record). */
export const RECORD_MIN_S = 2;
export const RECORD_MAX_S = 120;
export const RECORD_DEFAULT_S = 10;

/** Label of a robot: its id, and its model only where it says something more. */
export function robotLabel(robotId, model) {
  const id = String(robotId ?? '');
  if (!model || model === id) return id;
  return `${id} (${model})`;
}

/** The unit of each joint ("rad" revolute, "m" prismatic); "rad" where the API says nothing. */
export function jointUnits(source, n) {
  const units = source && Array.isArray(source.joint_units) ? source.joint_units : [];
  const count = Number.isInteger(n) ? n : units.length;
  return Array.from({ length: count }, (_, i) => (units[i] === 'm' ? 'm' : 'rad'));
}

/** "q (rad)", "q (m)" or "q (rad, m)": the axis words for a set of joint units. */
export function unitsText(units) {
  const set = [...new Set(units)];
  if (!set.length) return 'rad';
  return set.sort((a, b) => (a === 'rad' ? -1 : b === 'rad' ? 1 : 0)).join(', ');
}

/** The joints ticked by default: the ones the robot names as active (a gripper's fingers are
 * held), else every joint. */
export function defaultJoints(robot) {
  const names = (robot && robot.joint_names) || [];
  const active = robot && Array.isArray(robot.active_joints) ? robot.active_joints.filter((j) => names.includes(j)) : [];
  return active.length ? active : names.slice();
}

/** The `joints` field of the session request: the ticked names in the model's order, or
 * undefined when they are what the service does without it (the robot's active joints, or all).
 * Throws when none is ticked (there would be nothing to coach). */
export function jointsField(robot, ticked) {
  const names = (robot && robot.joint_names) || [];
  const chosen = names.filter((j) => ticked.has(j));
  if (names.length && !chosen.length) throw new Error('Tick at least one joint that takes part');
  const fallback = defaultJoints(robot);
  if (chosen.length === fallback.length && chosen.every((j, i) => j === fallback[i])) return undefined;
  return chosen;
}

/** The recording time typed in the form, or an Error saying what is accepted. */
export function recordDuration(text) {
  const v = Number(String(text ?? '').trim());
  if (!String(text ?? '').trim() || !Number.isFinite(v) || v < RECORD_MIN_S || v > RECORD_MAX_S) {
    return new Error(`Give a recording time from ${RECORD_MIN_S} to ${RECORD_MAX_S} s (at least 2 whole periods of the movement)`);
  }
  return v;
}

const fixed = (v, d) => (Number.isFinite(v) ? v.toFixed(d) : '?');

/** One line about a demonstration (DemonstrationOut): frequency, whole periods, length, joints. */
export function demoSummary(d) {
  if (!d) return '';
  const periods = Number.isFinite(d.periods) ? Math.floor(d.periods) : null;
  const parts = [
    Number.isFinite(d.frequency_hz) ? `${fixed(d.frequency_hz, 3)} Hz` : 'frequency not found',
    periods === null ? null : `${periods} whole period${periods === 1 ? '' : 's'}`,
    `${fixed(d.duration_s, 1)} s`,
    Number.isFinite(d.n_samples) ? `${d.n_samples} samples` : null,
    Array.isArray(d.joint_names) ? `${d.joint_names.length} joints` : null,
  ];
  return parts.filter(Boolean).join(' · ');
}

/** The choice's words for a stored demonstration. */
export function demoOptionText(d) {
  const when = Number.isFinite(d.created) ? new Date(d.created * 1000).toLocaleTimeString() : '';
  const how = d.source === 'recorded' ? 'recorded' : 'uploaded';
  const name = d.name && d.name !== 'upload' ? `${d.name} · ` : '';
  return `${name}${how} ${when} · ${fixed(d.frequency_hz, 2)} Hz · ${fixed(d.duration_s, 0)} s`.replace(/\s+/g, ' ').trim();
}

// What to do after each kind of refusal (the API's detail says what was wrong).
const HINTS = {
  upload: 'Choose a CSV (time, q1..qn, one column per joint of this robot) or an NPZ (time, positions) with at least 2 whole periods.',
  record: 'Record again while the robot moves a steady rhythm, long enough for at least 2 whole periods.',
  start: 'Choose another movement or joints, or end the robot’s other session first.',
  delete: 'Reload the list and try again.',
};

/** One clear message for a refused action: what was refused, the API's reason, what to do. */
export function refusalText(kind, label, detail, status) {
  const why = String(detail || 'no answer').replace(/\s+$/, '').replace(/[.]$/, '');
  const code = status ? ` (HTTP ${status})` : '';
  const hint = status === 0 || !status ? 'Check that the API is running, then try again.' : HINTS[kind] || '';
  return `${label} refused: ${why}${code}. ${hint}`.trim();
}

/** The decimated recording as uPlot columns: [t, joint1, ...] (null where a value is missing). */
export function demoColumns(d) {
  const t = Array.isArray(d && d.time) ? d.time : [];
  const q = Array.isArray(d && d.positions) ? d.positions : [];
  const n = q.length ? q[0].length : 0;
  const cols = [t.slice()];
  for (let j = 0; j < n; j++) cols.push(q.map((row) => (Number.isFinite(row[j]) ? row[j] : null)));
  return cols;
}

/** A ROS 2 robot's link in a few words: namespace, state rate, age of the last state, drops by
 * cause (null for a simulated robot). */
export function linkText(link) {
  if (!link) return null;
  const ns = link.namespace ? link.namespace : '/';
  const rate = Number.isFinite(link.state_rate_hz) ? `${Math.round(link.state_rate_hz)} Hz` : 'no state yet';
  const age = Number.isFinite(link.state_age_s) ? `, last state ${link.state_age_s < 1 ? `${Math.round(link.state_age_s * 1000)} ms` : `${link.state_age_s.toFixed(1)} s`} ago` : '';
  const drops = Object.entries(link.dropped || {}).filter(([, n]) => n > 0);
  const dropped = drops.length ? `, dropped ${drops.map(([cause, n]) => `${n} ${cause}`).join(', ')}` : '';
  return `ROS 2 ${ns} · ${rate}${age}${dropped}`;
}
