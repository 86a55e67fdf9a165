// The session's WebSocket: first message {token} (none: watcher), telemetry in, gestures out,
// reconnected with exponential backoff (0.5 s doubling to 10 s, with jitter) until closed on
// purpose. The token is read again at every (re)connection, so it is never lost.

export class SessionSocket {
  /**
   * @param {string} sid
   * @param {{ token: () => string|null, onMessage: (msg: object) => void,
   *           onStatus: (status: {state: string, attempt: number, retryInMs?: number}) => void }} opts
   */
  constructor(sid, { token, onMessage, onStatus }) {
    this.sid = sid;
    this.token = token;
    this.onMessage = onMessage;
    this.onStatus = onStatus;
    this.ws = null;
    this.attempt = 0;
    this.timer = null;
    this.closed = false;
    this.connect();
  }

  get url() {
    const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
    return `${proto}//${location.host}/api/sessions/${encodeURIComponent(this.sid)}/ws`;
  }

  get isOpen() {
    return !!this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  connect() {
    if (this.closed) return;
    this.onStatus({ state: this.attempt === 0 ? 'connecting' : 'reconnecting', attempt: this.attempt });
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch {
      this.scheduleReconnect();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      const token = this.token();
      ws.send(JSON.stringify(token ? { token } : {}));
      this.attempt = 0;
      this.onStatus({ state: 'open', attempt: 0, coach: !!token });
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch {
        return;
      }
      this.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.closed) return;
      // 4404-ish or 1008 codes with a reason: keep trying anyway, the session may come back.
      this.scheduleReconnect(ev.reason);
    };
    ws.onerror = () => {
      /* onclose follows and schedules the retry */
    };
  }

  scheduleReconnect(reason) {
    if (this.closed) return;
    const base = Math.min(10000, 500 * 2 ** this.attempt);
    const delay = Math.round(base * (0.8 + 0.4 * Math.random()));
    this.attempt++;
    this.onStatus({ state: 'closed', attempt: this.attempt, retryInMs: delay, reason });
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.connect(), delay);
  }

  /** Reconnect now (e.g. after the coach entered a token): the new first message carries it. */
  restart() {
    clearTimeout(this.timer);
    this.attempt = 0;
    const old = this.ws;
    this.ws = null;
    if (old) old.close();
    this.connect();
  }

  send(obj) {
    if (!this.isOpen) return false;
    this.ws.send(JSON.stringify(obj));
    return true;
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
    this.ws = null;
  }
}
