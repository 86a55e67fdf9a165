// The landmark-to-gesture path on synthetic poses, against eq. 18-21 computed by hand.
import assert from 'node:assert/strict';
import { test } from 'node:test';

import {
  DEFAULT_CALIBRATION, JOINTS, MIN_VISIBILITY, applyCalibration, interpretSkeleton, nearestPerson,
  pullGesture, pushGesture, skeletonGesture, toSensorFrame, trackedArms,
} from '../src/pose/landmarks.js';

const close = (a, b, tol = 1e-9) => {
  assert.equal(a.length, b.length, `${a} vs ${b}`);
  a.forEach((v, k) => assert.ok(Math.abs(v - b[k]) <= tol, `${a} != ${b}`));
};

/** 33 MediaPipe world landmarks (metres; x image right, y down, z away from the camera), all
 * hidden except the given joints. */
function pose(joints, vis = {}) {
  const lms = Array.from({ length: 33 }, () => ({ x: 0, y: 0, z: 0, visibility: 0.0 }));
  for (const [name, [x, y, z]] of Object.entries(joints)) lms[JOINTS[name]] = { x, y, z, visibility: vis[name] ?? 0.99 };
  return lms;
}

// The coach faces the camera: right arm pointing at the camera (towards the robot), left arm
// low and forward. MediaPipe frame: the coach's right is image left (x < 0), up is y < 0.
const COACH = {
  left_shoulder: [0.2, -0.45, 0.0],
  right_shoulder: [-0.2, -0.45, 0.0],
  right_elbow: [-0.2, -0.2, -0.1],
  right_wrist: [-0.2, -0.2, -0.4],
  left_elbow: [0.25, -0.2, 0.0],
  left_wrist: [0.25, 0.05, -0.3],
};

test('sensor frame: x to the coach\'s left, y up, z towards the camera (MediaPipe rotated by pi about x)', () => {
  close(toSensorFrame({ x: 0.1, y: -0.2, z: -0.3 }), [0.1, 0.2, 0.3]);
});

test('landmarks -> skeleton gesture in the sensor frame', () => {
  const arms = trackedArms(pose(COACH));
  assert.ok(arms.left && arms.right);
  const g = skeletonGesture(arms.joints);
  assert.equal(g.kind, 'skeleton');
  close(g.right.wrist, [-0.2, 0.2, 0.4]);
  close(g.right.elbow, [-0.2, 0.2, 0.1]);
  close(g.left.wrist, [0.25, -0.05, 0.3]);
  close(g.left.elbow, [0.25, 0.2, 0.0]);
  assert.deepEqual(Object.keys(g).sort(), ['kind', 'left', 'right']); // the protocol's fields only
});

test('eq. 18-21 through the default transform (coach facing the robot, 2 m away), by hand', () => {
  const g = skeletonGesture(trackedArms(pose(COACH)).joints);
  // default: robot = (2 - z, -x, y). Right wrist (1.6, 0.2, 0.2), elbow (1.9, 0.2, 0.2):
  // eq. 18 d_R = unit(wrist - elbow) = (-1, 0, 0); eq. 20 o_R = wrist + 0.1 d_R = (1.5, 0.2, 0.2).
  const right = interpretSkeleton(g, [1.6, 0.25]); // planar end-effector: x-y distance
  assert.equal(right.hand, 'right');
  close(right.d, [-1, 0, 0]);
  close(right.o, [1.5, 0.2, 0.2]);
  // Left wrist (1.7, -0.25, -0.05), elbow (2.0, -0.25, 0.2): eq. 19
  // d_L = unit(elbow - wrist) = (0.3, 0, 0.25) / 0.3905124838, eq. 21 o_L = wrist - 0.1 d_L.
  const left = interpretSkeleton(g, [1.7, -0.3, 0.0]);
  assert.equal(left.hand, 'left');
  close(left.d, [0.7682212796, 0, 0.6401843997]);
  close(left.o, [1.6231778720, -0.25, -0.1140184400]);
  close(left.wrists.right, [1.6, 0.2, 0.2]);
});

test('push and pull alone, in the robot frame (eq. 18-21)', () => {
  const hand = { wrist: [1.0, -0.4, 1.0], elbow: [0.7, -0.4, 0.6] }; // forearm (0.3, 0, 0.4)
  const push = pushGesture(hand, 0.1);
  close(push.d, [0.6, 0, 0.8]);
  close(push.o, [1.06, -0.4, 1.08]);
  const pull = pullGesture({ wrist: [1.0, 0.5, 1.0], elbow: [1.3, 0.5, 1.4] }, 0.2);
  close(pull.d, [0.6, 0, 0.8]);
  close(pull.o, [0.88, 0.5, 0.84]);
  assert.throws(() => pushGesture({ wrist: [1, 1, 1], elbow: [1, 1, 1] }, 0.1), /zero-length/);
});

test('the default transform is a proper rotation and puts the coach 2 m in front of the robot', () => {
  const R = DEFAULT_CALIBRATION.rotation;
  const det = R[0][0] * (R[1][1] * R[2][2] - R[1][2] * R[2][1]) - R[0][1] * (R[1][0] * R[2][2] - R[1][2] * R[2][0]) +
    R[0][2] * (R[1][0] * R[2][1] - R[1][1] * R[2][0]);
  assert.equal(det, 1);
  close(applyCalibration(DEFAULT_CALIBRATION, [0, 0, 0]), [2, 0, 0]);
  close(applyCalibration(DEFAULT_CALIBRATION, [0, 0, 1]), [1, 0, 0]); // towards the robot
  close(applyCalibration(DEFAULT_CALIBRATION, [0, 1, 0]), [2, 0, 1]); // up
});

test('confidence gate: an arm below the visibility threshold is left out, none tracked is a release', () => {
  assert.equal(MIN_VISIBILITY, 0.5);
  let arms = trackedArms(pose(COACH, { right_wrist: 0.49 }));
  assert.ok(arms.left && !arms.right);
  let g = skeletonGesture(arms.joints);
  assert.ok(g.left && !g.right);
  arms = trackedArms(pose(COACH, { right_wrist: 0.3, left_elbow: 0.2 }));
  assert.ok(!arms.left && !arms.right);
  assert.deepEqual(skeletonGesture(arms.joints), { kind: 'release' });
  // shoulders not seen: no pose at all
  assert.equal(trackedArms(pose(COACH, { left_shoulder: 0.1 })), null);
  assert.equal(trackedArms(null), null);
  assert.deepEqual(skeletonGesture(null), { kind: 'release' });
  // exactly at the threshold counts
  assert.ok(trackedArms(pose(COACH, { right_wrist: 0.5, right_elbow: 0.5 })).right);
});

test('non-finite landmarks and zero-length forearms never reach the service', () => {
  const bad = pose({ ...COACH, right_wrist: [NaN, 0, 0] });
  const arms = trackedArms(bad);
  assert.ok(!arms.right && arms.left);
  const g = skeletonGesture({ right_wrist: [0, 0, 0], right_elbow: [0, 0, 0] });
  assert.deepEqual(g, { kind: 'release' });
});

test('more than one person: the one nearest the camera (widest shoulders in the image)', () => {
  const img = (w) => {
    const lms = Array.from({ length: 33 }, () => ({ x: 0.5, y: 0.5 }));
    lms[JOINTS.left_shoulder] = { x: 0.5 + w / 2, y: 0.4 };
    lms[JOINTS.right_shoulder] = { x: 0.5 - w / 2, y: 0.4 };
    return lms;
  };
  assert.equal(nearestPerson([img(0.1), img(0.3), img(0.2)]), 1);
  assert.equal(nearestPerson([img(0.25)]), 0);
  assert.equal(nearestPerson([]), -1);
  assert.equal(nearestPerson(null), -1);
  assert.equal(nearestPerson([[]]), -1);
});
