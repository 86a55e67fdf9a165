// Calibration as the paper does it (Sec. IV), in the page: the page marks N >= 4 points on the
// robot's path (robot frame); at each the coach holds a hand still, the page averages the
// wrist over HOLD_S and moves on; the pairs go to POST /api/sessions/{sid}/calibration, which
// fits the rigid transform and answers its residual. Pure logic (no DOM): unit-tested.

/** Points marked on the path (the API needs at least 4). */
export const N_TARGETS = 5;
/** The wrist is averaged over this long at each point (s). */
export const HOLD_S = 1.0;
/** Held still: every wrist sample of the hold within this distance of their mean (m). */
export const STILL_M = 0.05;
/** After a point is taken the next hold starts this much later (s): time to move on. */
export const MOVE_S = 1.0;

/**
 * N points spread evenly (by index) along a path of [x, y] or [x, y, z] points, as 3-D robot
 * points (z = 0 for a planar robot).
 */
export function calibrationTargets(path, n = N_TARGETS) {
  const pts = (path || []).filter((p) => Array.isArray(p) && p.length >= 2 && p.every(Number.isFinite));
  if (pts.length < n) return [];
  const out = [];
  for (let k = 0; k < n; k++) {
    const p = pts[Math.floor((k * pts.length) / n)];
    out.push([p[0], p[1], p.length > 2 ? p[2] : 0]);
  }
  return out;
}

/** Mean of 3-D points. */
export function meanPoint(points) {
  const m = [0, 0, 0];
  for (const p of points) for (let k = 0; k < 3; k++) m[k] += p[k] / points.length;
  return m;
}

/** The wrist the coach calibrates with: of the tracked ones, the one held highest (sensor y). */
export function calibrationWrist(joints) {
  const l = joints && joints.left_wrist, r = joints && joints.right_wrist;
  if (l && r) return l[1] > r[1] ? l : r;
  return l || r || null;
}

/**
 * One calibration run: feed it wrist samples; it takes a point when the wrist has been still
 * for HOLD_S, then (after MOVE_S) waits for the next hold, until every target has its point.
 */
export class CalibrationRun {
  constructor(targets, { holdS = HOLD_S, stillM = STILL_M, moveS = MOVE_S } = {}) {
    if (!Array.isArray(targets) || targets.length < 4) throw new RangeError('calibration needs at least 4 target points');
    this.targets = targets.map((p) => p.slice());
    this.holdS = holdS;
    this.stillM = stillM;
    this.moveS = moveS;
    this.sensor = []; // the averaged wrist of each target taken so far
    this.window = []; // [{t, p}] of the current hold
    this.notBefore = -Infinity;
  }

  get index() {
    return this.sensor.length;
  }

  get done() {
    return this.sensor.length === this.targets.length;
  }

  /** Progress of the current hold, 0..1 (for the page). */
  get progress() {
    if (this.done || this.window.length < 2) return this.done ? 1 : 0;
    return Math.min(1, (this.window[this.window.length - 1].t - this.window[0].t) / this.holdS);
  }

  /**
   * One wrist sample (sensor frame, m) at t (s); null when the hand is not tracked (the hold
   * restarts). Returns the index of the target just taken, else -1.
   */
  feed(t, wrist) {
    if (this.done || t < this.notBefore) return -1;
    if (!wrist) {
      this.window = [];
      return -1;
    }
    this.window.push({ t, p: wrist.slice() });
    // keep the samples of the last holdS (and the one just before, so the span can reach it)
    while (this.window.length > 2 && t - this.window[1].t >= this.holdS) this.window.shift();
    const m = meanPoint(this.window.map((s) => s.p));
    const still = this.window.every((s) => Math.hypot(s.p[0] - m[0], s.p[1] - m[1], s.p[2] - m[2]) <= this.stillM);
    if (!still) {
      this.window = [{ t, p: wrist.slice() }];
      return -1;
    }
    if (t - this.window[0].t < this.holdS) return -1;
    this.sensor.push(m);
    this.window = [];
    this.notBefore = t + this.moveS;
    return this.sensor.length - 1;
  }

  /** The body of POST /calibration once done. */
  request() {
    if (!this.done) throw new Error('calibration is not finished');
    return { sensor_points: this.sensor.map((p) => p.slice()), robot_points: this.targets.map((p) => p.slice()) };
  }
}

/**
 * Why Calibrate cannot start now, as the line the panel shows beside the button; null when it
 * can. The first missing step wins, in the order the coach takes them.
 * @param {{ session: boolean, coach: boolean,
 *           camera: 'off'|'error'|'starting'|'loading'|'lost'|'tracking',
 *           seen?: 'nobody'|'arms', path: boolean }} s
 *   camera: off or failed, starting (opening the camera), loading (the camera is on, the pose
 *   model loads), lost (the model runs but sees no arm: seen says why), tracking (an arm seen).
 */
export function calibrateBlocker({ session, coach, camera, seen = 'nobody', path }) {
  if (!session) return 'Calibrate needs a session: open or start one (its points are marked on its path).';
  if (!coach) return 'Only the coach calibrates: you are watching (take control with the coach token).';
  if (camera === 'off' || camera === 'error') return 'Calibrate needs the camera: start it first.';
  if (camera === 'starting') return 'Calibrate waits for the camera to start…';
  if (camera === 'loading') return 'Calibrate waits for the pose model to load…';
  if (camera !== 'tracking') {
    return seen === 'arms'
      ? 'Calibrate needs an arm in view: keep your elbows and wrists in the picture.'
      : 'Calibrate needs you in view: nobody is seen. Stand facing the camera, shoulders, elbows and wrists in the picture.';
  }
  if (!path) return "Calibrate waits for the session's path.";
  return null;
}
