// The page's side of the gesture stream: owns the Worker (gesture-worker.js) that holds its
// own WebSocket to the session and renews the held gesture at 50 Hz. The page hands it the
// latest gesture on every pointer event (hold) and a release; it reports the worker's
// socket state, role and counters.

export class GestureStream {
  /**
   * @param {{ onStatus: (s: {ws: string, role: string|null}) => void,
   *           onCounts: (c: object) => void,
   *           onRefused: (r: {status: number, detail: string}) => void }} handlers
   */
  constructor({ onStatus, onCounts, onRefused }) {
    this.ws = 'closed';
    this.role = null;
    this.counts = { sent: 0, points: 0, releases: 0, viaRest: 0, accepted: 0, dropped: 0, refused: 0, held: false };
    this.held = false;
    this.sid = null;
    this.worker = new Worker(new URL('./gesture-worker.js', import.meta.url), { type: 'module' });
    this.worker.onmessage = (e) => {
      const m = e.data;
      if (m.type === 'status') {
        this.ws = m.ws;
        this.role = m.role;
        onStatus(m);
      } else if (m.type === 'counts') {
        const { type, ...c } = m;
        this.counts = c;
        onCounts(c);
      } else if (m.type === 'refused') onRefused(m);
    };
  }

  /** (Re)open the stream of session sid with token (null: none, nothing can be sent). */
  open(sid, token) {
    this.sid = sid;
    const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
    const path = `/api/sessions/${encodeURIComponent(sid)}`;
    this.worker.postMessage({
      type: 'open',
      url: `${proto}//${location.host}${path}/ws?purpose=gestures`, // (the page's own socket has no query)
      restUrl: `${location.origin}${path}/gestures`,
      token,
    });
  }

  close() {
    this.sid = null;
    this.held = false;
    this.worker.postMessage({ type: 'close' });
  }

  /** The latest point gesture {kind: 'point', o, d}: sent now and renewed at 50 Hz until release(). */
  hold(gesture) {
    this.held = true;
    this.worker.postMessage({ type: 'hold', gesture });
  }

  release(force = false) {
    this.held = false;
    this.worker.postMessage({ type: 'release', force });
  }
}
