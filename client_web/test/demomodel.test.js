// The start form's movement and joint choice, without a browser (src/demomodel.js).
import assert from 'node:assert/strict';
import { test } from 'node:test';

import {
  RECORD_MAX_S, RECORD_MIN_S, defaultJoints, demoColumns, demoSummary, jointUnits, jointsField, recordDuration,
  linkText, refusalText, robotLabel, unitsText,
} from '../src/demomodel.js';

const PANDA = {
  robot_id: 'panda',
  joint_names: ['j1', 'j2', 'j3', 'j4', 'j5', 'j6', 'j7', 'finger1', 'finger2'],
  joint_units: ['rad', 'rad', 'rad', 'rad', 'rad', 'rad', 'rad', 'm', 'm'],
  active_joints: ['j1', 'j2', 'j3', 'j4', 'j5', 'j6', 'j7'],
};
const UR5 = { robot_id: 'ur5', joint_names: ['a', 'b', 'c', 'd', 'e', 'f'], joint_units: null, active_joints: null };

test('a robot is named by its id, its model only when it says more', () => {
  assert.equal(robotLabel('planar3', 'planar3'), 'planar3');
  assert.equal(robotLabel('r1', 'planar3'), 'r1 (planar3)');
  assert.equal(robotLabel('ur5', null), 'ur5');
});

test('joint units: prismatic in metres, revolute (or unsaid) in radians', () => {
  assert.deepEqual(jointUnits(PANDA, 9).slice(6), ['rad', 'm', 'm']);
  assert.deepEqual(jointUnits(UR5, 6), Array(6).fill('rad'));
  assert.deepEqual(jointUnits(null, 2), ['rad', 'rad']);
  assert.deepEqual(jointUnits({ joint_units: ['m', 'bogus'] }), ['m', 'rad']);
  assert.equal(unitsText(jointUnits(PANDA, 9)), 'rad, m');
  assert.equal(unitsText(['m', 'rad']), 'rad, m');
  assert.equal(unitsText(['rad', 'rad']), 'rad');
  assert.equal(unitsText([]), 'rad');
});

test('the fingers are unticked by default when the robot names its active joints', () => {
  assert.deepEqual(defaultJoints(PANDA), PANDA.active_joints);
  assert.deepEqual(defaultJoints(UR5), UR5.joint_names);
  assert.deepEqual(defaultJoints({ joint_names: ['a'], active_joints: ['nope'] }), ['a']);
  assert.deepEqual(defaultJoints(undefined), []);
});

test('the joints field is sent only when the choice differs from the default, in model order', () => {
  assert.equal(jointsField(PANDA, new Set(PANDA.active_joints)), undefined);
  assert.deepEqual(jointsField(PANDA, new Set([...PANDA.active_joints, 'finger1'])), [...PANDA.active_joints, 'finger1']);
  assert.deepEqual(jointsField(UR5, new Set(['c', 'a'])), ['a', 'c']);
  assert.equal(jointsField(UR5, new Set(UR5.joint_names)), undefined);
  assert.throws(() => jointsField(UR5, new Set()), /at least one joint/);
  assert.equal(jointsField(null, new Set()), undefined); // no robot named yet
});

test('the recording time: 2 to 120 s, anything else refused with what is accepted', () => {
  assert.equal(recordDuration('10'), 10);
  assert.equal(recordDuration(` ${RECORD_MIN_S} `), RECORD_MIN_S);
  assert.equal(recordDuration(String(RECORD_MAX_S)), RECORD_MAX_S);
  for (const bad of ['', '1.9', '121', 'abc', 'NaN', 'Infinity', null]) {
    const r = recordDuration(bad);
    assert.ok(r instanceof Error, bad);
    assert.match(r.message, /from 2 to 120 s/);
  }
});

test("a demonstration's summary: frequency, whole periods, length, samples, joints", () => {
  const d = { frequency_hz: 0.5, periods: 3.7, duration_s: 7.4, n_samples: 3700, joint_names: ['a', 'b'] };
  assert.equal(demoSummary(d), '0.500 Hz · 3 whole periods · 7.4 s · 3700 samples · 2 joints');
  assert.equal(demoSummary({ ...d, periods: 1.2 }), '0.500 Hz · 1 whole period · 7.4 s · 3700 samples · 2 joints');
  assert.match(demoSummary({ ...d, frequency_hz: null }), /^frequency not found/);
  assert.equal(demoSummary(null), '');
});

test('a refusal is one message: what, why (the API said), what to do', () => {
  const t = refusalText('record', 'Recording on ur5', 'fewer than 2 periods (1.4) in the recording.', 422);
  assert.equal(t, 'Recording on ur5 refused: fewer than 2 periods (1.4) in the recording (HTTP 422). '
    + 'Record again while the robot moves a steady rhythm, long enough for at least 2 whole periods.');
  assert.match(refusalText('upload', 'Upload of a.csv', 'bad', 413), /Choose a CSV/);
  assert.match(refusalText('upload', 'Upload of a.csv', 'the API is unreachable', 0), /Check that the API is running/);
  assert.equal((t.match(/refused/g) || []).length, 1);
});

test('the decimated recording becomes uPlot columns, a missing value a gap', () => {
  const cols = demoColumns({ time: [0, 0.1], positions: [[1, 2], [3, NaN]] });
  assert.deepEqual(cols, [[0, 0.1], [1, 3], [2, null]]);
  assert.deepEqual(demoColumns({}), [[]]);
});

test("a ROS 2 robot's link says its namespace, state rate, last state and drops by cause", () => {
  assert.equal(linkText(null), null);
  const link = { kind: 'ros2', namespace: '/arm', state_rate_hz: 499.6, state_age_s: 0.004, dropped: { malformed_cdr: 3, nan: 0 } };
  assert.equal(linkText(link), 'ROS 2 /arm · 500 Hz, last state 4 ms ago, dropped 3 malformed_cdr');
  assert.equal(linkText({ namespace: '', state_rate_hz: null, state_age_s: null, dropped: {} }), 'ROS 2 / · no state yet');
  assert.equal(linkText({ namespace: '/x', state_rate_hz: 0, state_age_s: 12.34 }), 'ROS 2 /x · 0 Hz, last state 12.3 s ago');
});
