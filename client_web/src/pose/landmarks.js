// From MediaPipe Pose landmarks to the skeleton gesture of docs/protocol.md: pure functions
// (no DOM), unit-tested in client_web/test/.
//
// Sensor frame of the skeleton gestures (the webcam's): origin at the coach's mid-hip, x to the
// coach's left (image right for a camera facing the coach), y up, z from the coach towards
// the camera, metres. MediaPipe's world landmarks have the same origin and scale with y down
// and z away from the camera, so sensor = (x, -y, -z): a rotation by pi about x.
//
// The service maps the sensor frame to the robot's through the session's calibration (before
// one is fitted: the coach facing the robot, 2 m away) and applies eq. 18-21; it is the
// authority. interpretSkeleton below is the same math for the page's preview only.

/** MediaPipe Pose landmark indices of the joints the coach's gestures use (11-16). */
export const JOINTS = Object.freeze({
  left_shoulder: 11,
  right_shoulder: 12,
  left_elbow: 13,
  right_elbow: 14,
  left_wrist: 15,
  right_wrist: 16,
});

/** Bones drawn on the camera image: shoulders, upper arms, forearms. */
export const BONES = Object.freeze([
  ['left_shoulder', 'right_shoulder'],
  ['left_shoulder', 'left_elbow'],
  ['left_elbow', 'left_wrist'],
  ['right_shoulder', 'right_elbow'],
  ['right_elbow', 'right_wrist'],
]);

/** A hand counts as tracked only while MediaPipe's visibility of its wrist and its elbow is at
 * least this (0..1); a pose counts only while both shoulders are. */
export const MIN_VISIBILITY = 0.5;

/** Default distances xi from the hand to the field origin (eq. 20-21), as the service's. */
export const XI = Object.freeze({ push: 0.1, pull: 0.1 });

/** Sensor-to-robot transform used before a calibration: the coach faces the robot, 2 m in front
 * of it (server/coaching/calibration.py default_calibration; p_robot = R p + t). */
export const DEFAULT_CALIBRATION = Object.freeze({
  rotation: [[0, 0, -1], [-1, 0, 0], [0, 1, 0]],
  translation: [2, 0, 0],
});

const finite3 = (p) => Array.isArray(p) && p.length === 3 && p.every(Number.isFinite);

/** A MediaPipe world landmark {x, y, z} (metres) in the sensor frame. */
export function toSensorFrame(lm) {
  return [lm.x, -lm.y, -lm.z];
}

/** The visibility of a landmark (0 when MediaPipe gives none). */
const visibility = (lm) => (lm && Number.isFinite(lm.visibility) ? lm.visibility : 0);

/**
 * The coach's arms from one pose's world landmarks, gated by visibility.
 *
 * @param {Array<{x:number,y:number,z:number,visibility?:number}>|null} world 33 landmarks
 * @param {number} minVisibility
 * @returns {{joints: Object<string, number[]>, left: boolean, right: boolean, visibility: Object<string, number>}|null}
 *   the joints (sensor frame) of the tracked arms (both shoulders always, each arm's elbow and
 *   wrist only when that arm is tracked); null when no pose or the shoulders are not seen.
 */
export function trackedArms(world, minVisibility = MIN_VISIBILITY) {
  if (!Array.isArray(world) || world.length <= JOINTS.right_wrist) return null;
  const vis = {};
  for (const [name, i] of Object.entries(JOINTS)) vis[name] = visibility(world[i]);
  if (vis.left_shoulder < minVisibility || vis.right_shoulder < minVisibility) return null;
  const joints = {};
  const take = (name) => {
    const p = toSensorFrame(world[JOINTS[name]]);
    if (!finite3(p)) return false;
    joints[name] = p;
    return true;
  };
  if (!take('left_shoulder') || !take('right_shoulder')) return null;
  const arm = (side) =>
    vis[`${side}_elbow`] >= minVisibility && vis[`${side}_wrist`] >= minVisibility &&
    take(`${side}_elbow`) && take(`${side}_wrist`);
  const left = arm('left');
  const right = arm('right');
  return { joints, left, right, visibility: vis };
}

/**
 * The gesture to send for (filtered) joints: a skeleton with every tracked arm, or a release
 * when no arm is tracked (the field goes off at once).
 *
 * @param {Object<string, number[]>|null} joints sensor-frame joints (trackedArms().joints)
 * @returns {{kind:'skeleton', left?:{wrist:number[], elbow:number[]}, right?:{wrist:number[], elbow:number[]}}|{kind:'release'}}
 */
export function skeletonGesture(joints) {
  const g = { kind: 'skeleton' };
  for (const side of ['left', 'right']) {
    const wrist = joints && joints[`${side}_wrist`];
    const elbow = joints && joints[`${side}_elbow`];
    if (finite3(wrist) && finite3(elbow) && Math.hypot(wrist[0] - elbow[0], wrist[1] - elbow[1], wrist[2] - elbow[2]) > 1e-6) {
      g[side] = { wrist: wrist.slice(), elbow: elbow.slice() };
    }
  }
  return g.left || g.right ? g : { kind: 'release' };
}

/**
 * Which of several detected people coaches: the one nearest the camera, judged by the
 * largest shoulder width in the image (normalised image landmarks 11 and 12; nearer people
 * look bigger). MediaPipe Pose (legacy) reports one person; with several this picks.
 *
 * @param {Array<Array<{x:number,y:number}>>} poses image landmarks of each person
 * @returns {number} index of the chosen person, -1 when none has both shoulders
 */
export function nearestPerson(poses) {
  let best = -1, width = -Infinity;
  (poses || []).forEach((lms, i) => {
    const a = lms && lms[JOINTS.left_shoulder], b = lms && lms[JOINTS.right_shoulder];
    if (!a || !b) return;
    const w = Math.hypot(a.x - b.x, a.y - b.y);
    if (Number.isFinite(w) && w > width) {
      width = w;
      best = i;
    }
  });
  return best;
}

// --- the service's math, for the page's preview --------------------------------------------

const sub = (a, b) => a.map((v, k) => v - b[k]);
const add = (a, b) => a.map((v, k) => v + b[k]);
const scale = (a, s) => a.map((v) => v * s);
const norm = (a) => Math.hypot(...a);
const unit = (a) => {
  const n = norm(a);
  if (!(n > 1e-9)) throw new RangeError('zero-length forearm: no direction');
  return scale(a, 1 / n);
};

/** p_robot = R p + t. */
export function applyCalibration(cal, p) {
  const R = cal.rotation, t = cal.translation;
  return [0, 1, 2].map((i) => R[i][0] * p[0] + R[i][1] * p[1] + R[i][2] * p[2] + t[i]);
}

/** Eq. 18, 20: the right hand pushes, d_R = unit(wrist - elbow), o_R = wrist + xi d_R. */
export function pushGesture(hand, xi) {
  const d = unit(sub(hand.wrist, hand.elbow));
  return { o: add(hand.wrist, scale(d, xi)), d };
}

/** Eq. 19, 21: the left hand pulls, d_L = unit(elbow - wrist), o_L = wrist - xi d_L. */
export function pullGesture(hand, xi) {
  const d = unit(sub(hand.elbow, hand.wrist));
  return { o: sub(hand.wrist, scale(d, xi)), d };
}

/**
 * A skeleton gesture read as the service reads it (eq. 18-21): mapped to the robot frame, the
 * hand whose wrist is nearer the end-effector active (the right one on a tie; a 2-D
 * end-effector compares x-y only).
 *
 * @returns {{hand: 'left'|'right', o: number[], d: number[], wrists: {left?: number[], right?: number[]}}|null}
 */
export function interpretSkeleton(g, ee, { xi = XI, calibration = DEFAULT_CALIBRATION } = {}) {
  if (!g || g.kind !== 'skeleton') return null;
  const robot = {};
  for (const side of ['left', 'right']) {
    if (g[side]) robot[side] = { wrist: applyCalibration(calibration, g[side].wrist), elbow: applyCalibration(calibration, g[side].elbow) };
  }
  if (!robot.left && !robot.right) return null;
  let hand = robot.right ? 'right' : 'left';
  if (robot.left && robot.right && ee) {
    const k = ee.length;
    const dist = (w) => norm(sub(w.slice(0, k), ee));
    hand = dist(robot.left.wrist) < dist(robot.right.wrist) ? 'left' : 'right';
  }
  const { o, d } = hand === 'right' ? pushGesture(robot.right, xi.push) : pullGesture(robot.left, xi.pull);
  const wrists = {};
  for (const side of ['left', 'right']) if (robot[side]) wrists[side] = robot[side].wrist;
  return { hand, o, d, wrists };
}
