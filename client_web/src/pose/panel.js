// "Coach with your body": the webcam panel. The camera with the coach's arms drawn, MediaPipe
// Pose world landmarks -> One Euro filter -> skeleton gestures streamed at camera rate over the
// session's WebSocket (the service applies eq. 18-21 and the active-hand rule), a release the
// moment tracking is lost, the active hand from telemetry, o and d on the path view, and the
// calibration procedure. The page's pointer keeps working: while a pointer drag is held the
// webcam sends nothing (the pointer wins), and without a camera the panel only says why.

import './panel.css';
import { ApiError, request } from '../api.js';
import { CalibrationRun, calibrateBlocker, calibrationTargets, calibrationWrist, HOLD_S, N_TARGETS } from './calibration.js';
import { ONE_EURO, PointsFilter } from './filter.js';
import { BONES, DEFAULT_CALIBRATION, JOINTS, MIN_VISIBILITY, interpretSkeleton, nearestPerson, skeletonGesture, trackedArms } from './landmarks.js';
import { PathOverlay } from './overlay.js';
import { PoseTracker } from './tracker.js';

const LATENCY_KEEP = 200; // latency samples kept (frame -> applied, ms)
const PREVIEW_STALE_MS = 500;
const IDLE_UPDATE_MS = 100; // the panel's refresh while the webcam is off

const fmt3 = (p) => p.map((v) => v.toFixed(2)).join(', ');

/** Over the camera view while no image is live (camera off, starting, stopped). */
export const HINT = 'Start the camera, stand facing it with both arms in view: your right hand pushes the path, your left hand pulls it.';
const CALIBRATE_TITLE = `Hold a hand still at ${N_TARGETS} points marked on the path`;

const HTML = `
  <div class="card-head">
    <h2>Coach with your body</h2>
    <div class="tools">
      <button type="button" data-testid="webcam-start">Start camera</button>
      <button type="button" data-testid="webcam-calibrate" disabled title="${CALIBRATE_TITLE}" aria-describedby="webcam-calibrate-reason">Calibrate</button>
    </div>
    <p class="calibrate-reason" id="webcam-calibrate-reason" data-testid="webcam-calibrate-reason" aria-live="polite"></p>
  </div>
  <div class="webcam-view" data-testid="webcam-view" data-live="">
    <video muted playsinline></video>
    <canvas data-testid="webcam-canvas" width="640" height="480"></canvas>
    <div class="webcam-placeholder" data-testid="webcam-placeholder">${HINT}</div>
  </div>
  <div class="webcam-info">
    <span data-testid="webcam-status" data-state="off">Camera off.</span>
    <span class="hand" data-testid="webcam-hand" data-hand="">active hand: —</span>
    <span class="muted" data-testid="webcam-rate"></span>
  </div>
  <div class="calibration" data-testid="calibration">
    <span class="muted" data-testid="calibration-state">Not calibrated: the default transform (you facing the robot, 2 m away) is used.</span>
    <ol data-testid="calibration-targets"></ol>
    <div data-testid="calibration-result" data-state=""></div>
  </div>`;

export class WebcamPanel {
  /**
   * @param {HTMLElement} container
   * @param {{ sessionId: () => string|null, token: () => string|null,
   *           hold: (g: object) => void, release: () => void, busy: () => boolean,
   *           path: () => number[][]|null, session: () => object|null, telemetry: () => object|null,
   *           pathView: import('../pathview.js').PathView }} opts
   *   hold streams a skeleton gesture (renewed until the next one or release), release switches
   *   the field off, busy is true while the pointer (or a typed gesture) holds the field.
   */
  constructor(container, opts) {
    this.opts = opts;
    this.root = container;
    container.classList.add('card', 'webcam-card');
    container.dataset.testid = container.dataset.testid || 'webcam';
    container.innerHTML = HTML;
    const q = (id) => container.querySelector(`[data-testid="${id}"]`);
    this.el = {
      start: q('webcam-start'), calibrate: q('webcam-calibrate'), canvas: q('webcam-canvas'),
      placeholder: q('webcam-placeholder'), status: q('webcam-status'), hand: q('webcam-hand'),
      rate: q('webcam-rate'), calState: q('calibration-state'), targets: q('calibration-targets'),
      calResult: q('calibration-result'), video: container.querySelector('video'),
      view: q('webcam-view'), calReason: q('webcam-calibrate-reason'),
    };
    // The camera's own picture is shown as soon as it plays (the hint goes), until the pose
    // model draws its first frame on the canvas above it.
    this.el.video.addEventListener('playing', () => {
      if (!this.tracker || !this.el.video.srcObject) return;
      if (!this.el.view.dataset.live) this.el.view.dataset.live = 'video';
      this.el.placeholder.hidden = true;
      if (this.state === 'starting') this.setStatus('starting', 'Camera on: loading the pose model…');
    });
    this.ctx = this.el.canvas.getContext('2d');
    this.overlay = new PathOverlay(opts.pathView);
    this.filter = new PointsFilter(ONE_EURO);
    this.tracker = null;
    this.state = 'off';
    this.seen = 'nobody'; // while lost: 'nobody' seen, or a person but no 'arms' seen well enough
    this.sending = false; // the last gesture sent was a skeleton (a release is due on loss)
    this.sid = null;
    this.seq = 0;
    this.sentAt = new Map(); // seq -> capture time (performance.now() ms)
    this.seenSeq = null;
    this.preview = null; // {at, hand, o, d, wrists} in the robot frame (page's own eq. 18-21)
    this.calibration = null; // a CalibrationRun while calibrating
    this.calTargets = null;
    this.stats = { frames: 0, poses: 0, skeletons: 0, releases: 0, latencyMs: [], lastError: null, calibrations: 0, lastHand: null };
    this.el.start.addEventListener('click', () => (this.tracker ? this.stop() : this.start()));
    this.el.calibrate.addEventListener('click', () => (this.calibration ? this.cancelCalibration() : this.startCalibration()));
    // Every animation frame while the webcam runs (the preview follows the camera), else ten
    // times a second: a loop that asks for every frame makes the browser run a frame at each
    // display refresh for nothing, on the main thread the coach's pointer events wait for.
    const tick = () => {
      this.update();
      if (this.tracker) requestAnimationFrame(tick);
      else setTimeout(tick, IDLE_UPDATE_MS);
    };
    tick();
  }

  setStatus(state, text) {
    this.state = state;
    this.el.status.dataset.state = state;
    this.el.status.textContent = text;
  }

  async start() {
    if (this.tracker) return;
    this.stats.lastError = null;
    this.showHint(HINT);
    this.setStatus('starting', 'Starting the camera and the pose model…');
    this.el.start.textContent = 'Stop camera';
    const tracker = new PoseTracker(this.el.video, {
      onResults: (r, t) => this.onResults(r, t),
      onError: (err) => this.fail(err),
    });
    this.tracker = tracker;
    try {
      await tracker.start();
      if (this.tracker === tracker && this.state === 'starting') this.setStatus('lost', 'Camera on: looking for you…');
    } catch (err) {
      if (this.tracker === tracker) this.fail(err);
    }
  }

  fail(err) {
    this.stats.lastError = { kind: err.kind || 'camera', message: err.message };
    this.stop(false);
    this.setStatus('error', err.message);
    this.showHint(err.message);
  }

  /** No live picture: the view is emptied and the text (the hint, or what failed) covers it. */
  showHint(text) {
    this.el.view.dataset.live = '';
    this.ctx.clearRect(0, 0, this.el.canvas.width, this.el.canvas.height);
    this.el.placeholder.textContent = text;
    this.el.placeholder.hidden = false;
  }

  stop(reset = true) {
    if (this.tracker) this.tracker.stop();
    this.tracker = null;
    this.el.start.textContent = 'Start camera';
    this.cancelCalibration();
    this.lose();
    if (reset) {
      this.setStatus('off', 'Camera off.');
      this.showHint(HINT);
    }
  }

  /** Tracking lost (or stopped): the field goes off at once, the filter starts afresh. */
  lose() {
    this.filter.reset();
    this.preview = null;
    if (this.sending) {
      this.sending = false;
      this.stats.releases++;
      this.opts.release();
    }
  }

  onResults(results, captureT) {
    if (!this.tracker) return; // a frame still in the model when the camera stopped
    this.stats.frames++;
    const sid = this.opts.sessionId();
    if (sid !== this.sid) {
      this.sid = sid;
      this.sending = false; // a new session has no field of ours to release
      this.sentAt.clear();
    }
    const person = nearestPerson(results.poseLandmarks ? [results.poseLandmarks] : []);
    const arms = person === 0 ? trackedArms(results.poseWorldLandmarks, MIN_VISIBILITY) : null;
    if (arms) this.stats.poses++;
    this.draw(results, arms);
    const tracked = arms && (arms.left || arms.right);
    if (!tracked) {
      this.lose();
      if (this.calibration) this.calibration.feed(captureT / 1000, null);
      this.seen = arms ? 'arms' : 'nobody';
      this.setStatus('lost', arms ? 'Arms not seen well enough: the field is off.' : 'Nobody seen: the field is off.');
      return;
    }
    const joints = this.filter.filter(arms.joints, captureT / 1000);
    if (this.calibration) return this.calibrate(captureT / 1000, joints);
    const g = skeletonGesture(joints);
    const sess = this.opts.session();
    this.preview = { at: performance.now(), ...interpretSkeleton(g, this.eePosition(), { calibration: (sess && sess.calibration) || DEFAULT_CALIBRATION }) };
    const hands = [arms.right && 'right', arms.left && 'left'].filter(Boolean).join(' and ');
    if (this.opts.busy()) {
      this.sending = false; // the pointer holds the field now: its release is its own
      this.setStatus('tracking', `Tracking your ${hands} hand; the pointer has the field.`);
      return;
    }
    if (!sid || !this.opts.token()) {
      this.setStatus('tracking', `Tracking your ${hands} hand; ${sid ? 'watching (no coach token): it does not coach' : 'select or start a session to coach'}.`);
      return;
    }
    g.seq = ++this.seq;
    this.sentAt.set(g.seq, captureT);
    if (this.sentAt.size > 256) this.sentAt.delete(this.sentAt.keys().next().value);
    this.opts.hold(g);
    this.sending = true;
    this.stats.skeletons++;
    this.setStatus('tracking', `Tracking your ${hands} hand: streaming skeleton gestures.`);
  }

  eePosition() {
    const t = this.opts.telemetry();
    return t && Array.isArray(t.x) ? t.x : null;
  }

  /** The camera image and the tracked joints (shoulders, elbows, wrists), active arm thicker. */
  draw(results, arms) {
    const img = results.image;
    const c = this.el.canvas;
    if (img && img.width && (c.width !== img.width || c.height !== img.height)) {
      c.width = img.width;
      c.height = img.height;
    }
    const ctx = this.ctx;
    ctx.clearRect(0, 0, c.width, c.height);
    if (img) ctx.drawImage(img, 0, 0, c.width, c.height);
    if (img && this.tracker && this.el.view.dataset.live !== 'canvas') {
      this.el.view.dataset.live = 'canvas'; // the processed frames from now on
      this.el.placeholder.hidden = true;
    }
    const lms = results.poseLandmarks;
    if (!lms) return;
    const tel = this.opts.telemetry();
    const active = tel && tel.active_hand;
    const seen = (name) => (lms[JOINTS[name]].visibility ?? 0) >= MIN_VISIBILITY;
    const at = (name) => [lms[JOINTS[name]].x * c.width, lms[JOINTS[name]].y * c.height];
    ctx.lineCap = 'round';
    for (const [a, b] of BONES) {
      const side = a.startsWith('left') && b.startsWith('left') ? 'left' : a.startsWith('right') && b.startsWith('right') ? 'right' : null;
      const ok = seen(a) && seen(b) && (!side || (arms && arms[side]));
      ctx.strokeStyle = !ok ? 'rgba(156,163,175,0.7)' : side === 'right' ? '#2563eb' : side === 'left' ? '#9333ea' : '#f9fafb';
      ctx.lineWidth = ok && side && side === active ? 7 : 4;
      ctx.setLineDash(ok ? [] : [6, 6]);
      ctx.beginPath();
      ctx.moveTo(...at(a));
      ctx.lineTo(...at(b));
      ctx.stroke();
    }
    ctx.setLineDash([]);
    for (const name of Object.keys(JOINTS)) {
      ctx.fillStyle = seen(name) ? '#f59e0b' : 'rgba(156,163,175,0.7)';
      ctx.beginPath();
      ctx.arc(...at(name), 5, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  /** Once a display frame: what comes back from the service (telemetry) and the overlay. */
  update() {
    const tel = this.opts.telemetry();
    const hand = tel && tel.active_hand;
    if (hand === 'left' || hand === 'right') this.stats.lastHand = hand; // a skeleton's hand applied
    const label = hand === 'right' ? 'right (pushes)' : hand === 'left' ? 'left (pulls)' : hand === 'point' ? 'pointer' : '—';
    if (this.el.hand.dataset.hand !== (hand || '')) {
      this.el.hand.dataset.hand = hand || '';
      this.el.hand.textContent = `active hand: ${label}`;
    }
    if (tel && tel.gesture_seq != null && tel.gesture_seq !== this.seenSeq) {
      this.seenSeq = tel.gesture_seq;
      const captured = this.sentAt.get(tel.gesture_seq);
      if (captured !== undefined) {
        this.sentAt.delete(tel.gesture_seq);
        const lat = this.stats.latencyMs;
        lat.push(performance.now() - captured);
        if (lat.length > LATENCY_KEEP) lat.shift();
        const sorted = [...lat].sort((a, b) => a - b);
        this.el.rate.textContent = `frame → field applied: ${sorted[Math.floor(sorted.length / 2)].toFixed(0)} ms (median of ${lat.length})`;
      }
    }
    const sess = this.opts.session();
    const radius = sess ? sess.parameters.coupling.r_m : 0.1;
    this.overlay.drawField(tel && tel.gesture_active ? tel.gesture_o : null, tel && tel.gesture_d, hand, radius);
    const p = this.preview && performance.now() - this.preview.at < PREVIEW_STALE_MS ? this.preview : null;
    this.overlay.drawWrists(p && p.wrists, p && p.hand);
    this.overlay.drawTargets(this.calTargets, this.calibration ? this.calibration.index : Infinity);
    this.renderCalibrate();
    if (sess && sess.calibration && !this.calibration && this.el.calState.dataset.n !== String(sess.calibration.n_points)) {
      this.el.calState.dataset.n = String(sess.calibration.n_points);
      this.el.calState.textContent = `Calibrated from ${sess.calibration.n_points} points (RMS residual ${(100 * sess.calibration.rms_residual).toFixed(1)} cm).`;
    }
  }

  // --- calibration ---------------------------------------------------------------------------

  /** Calibrate on or off; when off, why, as a line beside the button (and its tooltip). */
  renderCalibrate() {
    const camera = this.state === 'starting' && this.el.view.dataset.live ? 'loading' : this.state;
    const why = this.calibration ? null : calibrateBlocker({
      session: !!this.opts.sessionId(), coach: !!this.opts.token(), camera, seen: this.seen,
      path: calibrationTargets(this.opts.path(), N_TARGETS).length > 0,
    });
    const b = this.el.calibrate;
    if (b.disabled !== !!why) b.disabled = !!why;
    const title = why || (this.calibration ? 'Stop calibrating; the transform in use stays' : CALIBRATE_TITLE);
    if (b.title !== title) b.title = title;
    const r = this.el.calReason;
    if (r.textContent !== (why || '')) r.textContent = why || '';
    if (r.hidden !== !why) r.hidden = !why;
  }

  startCalibration() {
    const targets = calibrationTargets(this.opts.path(), N_TARGETS);
    if (!targets.length || !this.opts.sessionId()) return;
    this.lose(); // no coaching while calibrating
    this.calibration = new CalibrationRun(targets);
    this.calTargets = targets;
    this.el.calibrate.textContent = 'Cancel calibration';
    this.el.calResult.dataset.state = '';
    this.el.calResult.textContent = '';
    this.renderTargets();
  }

  cancelCalibration() {
    if (!this.calibration) return;
    this.calibration = null;
    this.calTargets = null;
    this.el.calibrate.textContent = 'Calibrate';
    this.el.targets.innerHTML = '';
    this.el.calState.textContent = 'Calibration cancelled.';
  }

  renderTargets() {
    const run = this.calibration;
    if (!run) return;
    this.el.targets.innerHTML = run.targets
      .map((p, i) => `<li class="${i < run.index ? 'taken' : i === run.index ? 'current' : ''}" data-index="${i}">point ${i + 1}: (${fmt3(p)}) m${
        i < run.index ? ' ✓' : i === run.index ? ' <progress max="1" value="0"></progress>' : ''}</li>`)
      .join('');
    this.el.calState.textContent = run.done
      ? 'All points taken: fitting…'
      : `Put your raised hand where point ${run.index + 1} of the path is (marked on the path view) and hold it still for ${HOLD_S} s.`;
  }

  calibrate(t, joints) {
    const run = this.calibration;
    this.setStatus('tracking', `Calibrating: point ${run.index + 1} of ${run.targets.length}.`);
    const taken = run.feed(t, calibrationWrist(joints));
    const bar = this.el.targets.querySelector('li.current progress');
    if (bar) bar.value = run.progress;
    if (taken < 0) return;
    this.renderTargets();
    if (run.done) this.postCalibration(run);
  }

  async postCalibration(run) {
    const sid = this.opts.sessionId();
    const out = this.el.calResult;
    try {
      const cal = await request('POST', `/api/sessions/${encodeURIComponent(sid)}/calibration`, { body: run.request(), token: this.opts.token() });
      this.stats.calibrations++;
      out.dataset.state = 'ok';
      out.textContent = `Calibrated from ${cal.n_points} points: residual RMS ${(100 * cal.rms_residual).toFixed(1)} cm, max ${(100 * cal.max_residual).toFixed(1)} cm.`;
    } catch (err) {
      out.dataset.state = 'error';
      out.textContent = `Calibration refused: ${err instanceof ApiError ? `${err.detail}${err.status ? ` (HTTP ${err.status})` : ''}` : err}`;
    } finally {
      if (this.calibration === run) {
        this.calibration = null;
        this.el.calibrate.textContent = 'Calibrate';
        this.el.calState.textContent = out.dataset.state === 'ok' ? 'Calibrated.' : 'Not calibrated: the previous transform stays.';
        delete this.el.calState.dataset.n;
      }
    }
  }
}

/** The main.js hook: builds the panel in container and returns it (the test build exposes it
 * as window.dmpCoachWebcam, src/testhook.js). */
export function initWebcam(container, opts) {
  return new WebcamPanel(container, opts);
}
