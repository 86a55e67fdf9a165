// The page's calibration procedure: targets on the path, a 1 s still hold per point, the pairs.
import assert from 'node:assert/strict';
import { test } from 'node:test';

import { CalibrationRun, HOLD_S, MOVE_S, N_TARGETS, STILL_M, calibrateBlocker, calibrationTargets, calibrationWrist, meanPoint } from '../src/pose/calibration.js';
import { applyCalibration, DEFAULT_CALIBRATION } from '../src/pose/landmarks.js';

const circle = Array.from({ length: 100 }, (_, i) => [1.8 + 0.6 * Math.cos((2 * Math.PI * i) / 100), 0.1 + 0.6 * Math.sin((2 * Math.PI * i) / 100)]);

test('targets: N points spread along the path, robot frame, z = 0 for a planar path', () => {
  assert.ok(N_TARGETS >= 4);
  const t = calibrationTargets(circle);
  assert.equal(t.length, N_TARGETS);
  assert.deepEqual(t[0], [2.4, 0.1, 0]);
  t.forEach((p, k) => assert.deepEqual(p, [...circle[(k * 100) / N_TARGETS], 0]));
  assert.deepEqual(calibrationTargets([[1, 2, 3]]), []);
  assert.deepEqual(calibrationTargets(null), []);
});

test('a point is taken after the wrist is held still for HOLD_S, as the mean of the hold', () => {
  const run = new CalibrationRun(calibrationTargets(circle));
  let taken = -1, t = 0;
  for (; taken < 0 && t < 5; t += 1 / 30) taken = run.feed(t, [0.1 + (Math.round(t * 30) % 2 ? 0.01 : -0.01), 0.2, 0.3]);
  assert.equal(taken, 0);
  assert.ok(t >= HOLD_S && t < HOLD_S + 0.1, `taken at ${t}`);
  assert.ok(Math.abs(run.sensor[0][0] - 0.1) < 0.002 && Math.abs(run.sensor[0][1] - 0.2) < 1e-12, `${run.sensor[0]}`);
  // the next hold starts only MOVE_S later
  assert.equal(run.feed(t + MOVE_S / 2, [0.1, 0.2, 0.3]), -1);
  assert.equal(run.window.length, 0);
});

test('a moving or lost hand restarts the hold', () => {
  const run = new CalibrationRun(calibrationTargets(circle));
  for (let k = 0; k < 90; k++) assert.equal(run.feed(k / 30, [k * 0.01, 0, 0]), -1); // 0.3 m/s: never still
  for (let k = 90; k < 200; k++) assert.equal(run.feed(k / 30, k % 20 === 0 ? null : [0, 0, 0]), -1); // lost every 0.67 s
  assert.equal(run.index, 0);
  assert.ok(STILL_M > 0.01 && STILL_M <= 0.05);
});

test('a full run gives the pairs of POST /calibration; they map through the transform they came from', () => {
  const targets = calibrationTargets(circle);
  const run = new CalibrationRun(targets);
  // the coach's hand at each target, seen in the sensor frame of the default transform:
  // sensor = R^T (robot - t)
  const R = DEFAULT_CALIBRATION.rotation, tr = DEFAULT_CALIBRATION.translation;
  const toSensor = (p) => [0, 1, 2].map((j) => R[0][j] * (p[0] - tr[0]) + R[1][j] * (p[1] - tr[1]) + R[2][j] * (p[2] - tr[2]));
  let t = 0;
  for (const target of targets) {
    const s = toSensor(target);
    let taken = -1;
    for (let k = 0; taken < 0 && k < 200; k++, t += 1 / 30) taken = run.feed(t, s);
    assert.ok(taken >= 0);
    t += MOVE_S;
  }
  assert.ok(run.done);
  const body = run.request();
  assert.equal(body.sensor_points.length, N_TARGETS);
  assert.deepEqual(body.robot_points, targets);
  body.sensor_points.forEach((s, i) => applyCalibration(DEFAULT_CALIBRATION, s).forEach((v, k) => assert.ok(Math.abs(v - targets[i][k]) < 1e-9)));
  assert.throws(() => new CalibrationRun(targets.slice(0, 3)), RangeError);
});

test('the calibrating wrist is the raised one; the mean of points', () => {
  assert.deepEqual(calibrationWrist({ left_wrist: [0, 0.3, 0], right_wrist: [0, 0.1, 0] }), [0, 0.3, 0]);
  assert.deepEqual(calibrationWrist({ right_wrist: [0, 0.1, 0] }), [0, 0.1, 0]);
  assert.equal(calibrationWrist({}), null);
  assert.deepEqual(meanPoint([[0, 0, 0], [2, 4, 6]]), [1, 2, 3]);
});

test('the reason Calibrate is disabled: the first missing step, none when it can start', () => {
  const ready = { session: true, coach: true, camera: 'tracking', path: true };
  assert.equal(calibrateBlocker(ready), null);
  const why = (change) => calibrateBlocker({ ...ready, ...change });
  assert.match(why({ session: false, camera: 'off' }), /needs a session/);
  assert.match(why({ coach: false, camera: 'off' }), /Only the coach calibrates/);
  assert.match(why({ camera: 'off' }), /start it first/);
  assert.match(why({ camera: 'error' }), /start it first/);
  assert.match(why({ camera: 'starting' }), /camera to start/);
  assert.match(why({ camera: 'loading' }), /pose model/);
  assert.match(why({ camera: 'lost' }), /nobody is seen/);
  assert.match(why({ camera: 'lost', seen: 'arms' }), /an arm in view/);
  assert.match(why({ path: false }), /path/);
  // each state has its own words
  const all = [{ session: false }, { coach: false }, { camera: 'off' }, { camera: 'starting' }, { camera: 'loading' },
    { camera: 'lost' }, { camera: 'lost', seen: 'arms' }, { path: false }].map(why);
  assert.equal(new Set(all).size, all.length);
});
