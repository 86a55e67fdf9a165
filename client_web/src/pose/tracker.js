// The webcam and MediaPipe Pose (legacy solution, npm @mediapipe/pose). Its script, wasm and
// models are copied by vite.config.js into dist/mediapipe/pose/ and loaded from the API's own
// origin: nothing comes from elsewhere. pose.js is a classic script that defines window.Pose,
// so it is loaded with a <script> element (only when the camera is started).
//
// MediaPipe Pose (legacy) tracks one person: its detector picks the most confident person and
// the tracker follows them. The panel still passes the result through nearestPerson().

/** Where the MediaPipe files are, relative to the page. */
export const ASSET_DIR = 'mediapipe/pose/';

/** MediaPipe Pose options: the lite model (fastest; arms need no more), MediaPipe's own
 * smoothing off (the page filters with One Euro), no segmentation, unmirrored input. */
export const POSE_OPTIONS = Object.freeze({
  modelComplexity: 0,
  smoothLandmarks: false,
  enableSegmentation: false,
  minDetectionConfidence: 0.5,
  minTrackingConfidence: 0.5,
  selfieMode: false,
});

/** Loading the model (script, wasm, first frame) may take this long before it counts as failed. */
export const MODEL_TIMEOUT_MS = 120000;

export class TrackerError extends Error {
  /** @param {'no-camera'|'refused'|'busy'|'camera'|'model'} kind */
  constructor(kind, message) {
    super(message);
    this.kind = kind;
  }
}

/** A getUserMedia failure as the message the page shows. */
export function cameraError(err) {
  const name = err && err.name;
  if (name === 'NotAllowedError' || name === 'SecurityError' || name === 'PermissionDeniedError') {
    return new TrackerError('refused', 'Camera permission refused: allow the camera for this page, then start it again. Pointer coaching still works.');
  }
  if (name === 'NotFoundError' || name === 'DevicesNotFoundError' || name === 'OverconstrainedError') {
    return new TrackerError('no-camera', 'No camera found: connect one and start it again. Pointer coaching still works.');
  }
  if (name === 'NotReadableError' || name === 'TrackStartError' || name === 'AbortError') {
    return new TrackerError('busy', 'The camera could not be started (in use by another program?). Pointer coaching still works.');
  }
  return new TrackerError('camera', `The camera could not be opened (${(err && err.message) || err}). Pointer coaching still works.`);
}

const withTimeout = (promise, ms, what) =>
  Promise.race([promise, new Promise((_, reject) => setTimeout(() => reject(new Error(`${what} took longer than ${ms / 1000} s`)), ms))]);

let scriptPromise = null;
function loadPoseScript() {
  if (window.Pose) return Promise.resolve();
  if (!scriptPromise) {
    scriptPromise = new Promise((resolve, reject) => {
      const s = document.createElement('script');
      s.src = new URL(`${ASSET_DIR}pose.js`, document.baseURI).href;
      s.onload = () => (window.Pose ? resolve() : reject(new Error('pose.js defines no Pose')));
      s.onerror = () => reject(new Error(`${ASSET_DIR}pose.js could not be loaded`));
      document.head.appendChild(s);
    }).catch((err) => {
      scriptPromise = null;
      throw err;
    });
  }
  return scriptPromise;
}

/**
 * Camera -> MediaPipe Pose, one frame at a time at the camera's rate (or slower, when a frame
 * takes longer to process than the camera's period).
 */
export class PoseTracker {
  /**
   * @param {HTMLVideoElement} video
   * @param {{ onResults: (results: object, captureT: number) => void, onError: (e: TrackerError) => void }} opts
   */
  constructor(video, { onResults, onError }) {
    this.video = video;
    this.onResults = onResults;
    this.onError = onError;
    this.stream = null;
    this.pose = null;
    this.running = false;
    this.frames = 0; // frames processed
  }

  async openCamera() {
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      throw new TrackerError('no-camera', 'This page has no camera access (it needs https or localhost). Pointer coaching still works.');
    }
    try {
      this.stream = await navigator.mediaDevices.getUserMedia({ video: { width: { ideal: 640 }, height: { ideal: 480 } }, audio: false });
    } catch (err) {
      throw cameraError(err);
    }
    // The camera going away by itself (unplugged, taken by another program, the permission
    // revoked) ends its track: the panel says so, as for any failure while running.
    for (const track of this.stream.getVideoTracks()) {
      track.addEventListener('ended', () => {
        if (!this.running || !this.stream || !this.stream.getVideoTracks().includes(track)) return;
        this.stop();
        this.onError(new TrackerError('camera', 'The camera stopped (unplugged, or taken by another program?): start it again. Pointer coaching still works.'));
      });
    }
    this.video.srcObject = this.stream;
    this.video.muted = true;
    this.video.playsInline = true;
    await this.video.play();
  }

  async loadModel() {
    try {
      await withTimeout(loadPoseScript(), MODEL_TIMEOUT_MS, 'loading pose.js');
      const pose = new window.Pose({ locateFile: (file) => new URL(`${ASSET_DIR}${file}`, document.baseURI).href });
      pose.setOptions(POSE_OPTIONS);
      pose.onResults((r) => this.handle(r));
      await withTimeout(pose.initialize(), MODEL_TIMEOUT_MS, 'starting the pose model');
      this.pose = pose;
    } catch (err) {
      throw new TrackerError('model', `The pose model failed to load (${(err && err.message) || err}). Pointer coaching still works.`);
    }
  }

  handle(results) {
    this.frames++;
    this.onResults(results, this.captureT);
  }

  /** Open the camera, load the model, then process frames until stop(). Rejects with a
   * TrackerError; a failure while running goes to onError. */
  async start() {
    this.running = true;
    try {
      await this.openCamera();
      await this.loadModel();
      if (!this.running) return this.stop();
      // the first frame loads the models proper (tflite): a failure there is the model's too
      await this.processFrame(MODEL_TIMEOUT_MS).catch((err) => {
        throw new TrackerError('model', `The pose model failed to load (${(err && err.message) || err}). Pointer coaching still works.`);
      });
    } catch (err) {
      this.stop();
      throw err;
    }
    this.loop();
  }

  nextFrame() {
    const v = this.video;
    if (v.requestVideoFrameCallback) {
      return new Promise((resolve) => v.requestVideoFrameCallback((now, meta) => resolve(meta && Number.isFinite(meta.captureTime) ? meta.captureTime : now)));
    }
    return new Promise((resolve) => requestAnimationFrame(resolve));
  }

  async processFrame(timeoutMs = 0) {
    this.captureT = await this.nextFrame();
    if (!this.running || !this.pose) return;
    const sent = this.pose.send({ image: this.video });
    await (timeoutMs ? withTimeout(sent, timeoutMs, 'the first frame') : sent);
  }

  async loop() {
    while (this.running) {
      try {
        await this.processFrame();
      } catch (err) {
        if (!this.running) return;
        this.stop();
        this.onError(new TrackerError('model', `Pose tracking stopped (${(err && err.message) || err}). Pointer coaching still works.`));
        return;
      }
    }
  }

  stop() {
    this.running = false;
    if (this.stream) for (const t of this.stream.getTracks()) t.stop();
    this.stream = null;
    this.video.srcObject = null;
    if (this.pose) {
      const p = this.pose;
      this.pose = null;
      Promise.resolve(p.close()).catch(() => {});
    }
  }
}
