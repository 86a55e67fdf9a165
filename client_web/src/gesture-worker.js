// The gesture stream, in a dedicated Worker: its own WebSocket to the session (first message
// the coach token), and its own 50 Hz timer sending the latest gesture while one is held. The
// page's main thread only posts pointer updates here, so a starved main thread (a busy Meshcat
// view, a loaded laptop) does not stop the stream. Each held gesture asks for a lease (the
// service's default is 200 ms) of LEASE_MS, or of LEASE_GAPS times the longest gap between this
// worker's recent sends when the machine delays its timer (at most MAX_LEASE_MS, the
// protocol's bound): a renewal that a loaded machine delays does not switch the field off. Letting go sends a release (it ends the lease at
// once), and so does the API when this socket closes while a gesture holds.
//
// main -> worker: {type: 'open', url, restUrl, token} | {type: 'hold', gesture}
//                 | {type: 'release'} | {type: 'close'}
// worker -> main: {type: 'status', ws, role} | {type: 'counts', ...counts, held}
//                 | {type: 'refused', status, detail}

const PERIOD_MS = 20; // 50 Hz, the telemetry rate
const MIN_GAP_MS = 15; // a pointer update sends at once unless the last send was this recent
const REST_GAP_MS = 100; // over REST (socket down) at 10 Hz, one request in flight
const COUNTS_EVERY_MS = 100;
const LEASE_MS = 500; // how long a held gesture lasts without a renewal (protocol: 10-1000 ms)
const MAX_LEASE_MS = 1000; // the protocol's bound: a page that dies leaves the field on at most this long
const LEASE_GAPS = 3; // the lease outlasts this many of the longest recent gap between sends
const GAP_MEMORY_MS = 2000; // how long a long gap keeps the lease long

let conf = null; // {url, restUrl, token}
let ws = null;
let wsState = 'closed';
let role = null;
let attempt = 0;
let retryTimer = 0;
let held = null; // the latest point gesture, while held
let timer = 0;
let lastSend = -Infinity;
let holdStart = -Infinity; // when the current hold began (its first send has no gap before it)
let longGap = { ms: 0, at: -Infinity }; // the longest recent gap between two sends while held
let restBusy = false;
let countsAt = -Infinity;
const counts = { sent: 0, points: 0, releases: 0, viaRest: 0, accepted: 0, dropped: 0, refused: 0 };

function status() {
  postMessage({ type: 'status', ws: wsState, role });
}

let countsTimer = 0;
/** Post the counters at most every COUNTS_EVERY_MS; a change inside that window is posted at
 * its end (the page always ends up with the last counts). */
function postCounts(force = false) {
  const now = performance.now();
  if (!force && now - countsAt < COUNTS_EVERY_MS) {
    if (!countsTimer) countsTimer = setTimeout(() => postCounts(true), COUNTS_EVERY_MS - (now - countsAt));
    return;
  }
  clearTimeout(countsTimer);
  countsTimer = 0;
  countsAt = now;
  postMessage({ type: 'counts', ...counts, held: !!held });
}

function connect() {
  clearTimeout(retryTimer);
  if (!conf) return;
  const sock = new WebSocket(conf.url);
  ws = sock;
  wsState = 'connecting';
  status();
  sock.onopen = () => {
    sock.send(JSON.stringify({ token: conf.token || null }));
  };
  sock.onmessage = (ev) => {
    const text = typeof ev.data === 'string' ? ev.data : '';
    if (text.startsWith('{"type":"telemetry"')) return; // the page's own socket plots it
    let msg;
    try {
      msg = JSON.parse(text);
    } catch {
      return;
    }
    if (msg.type === 'state') {
      const first = wsState !== 'open';
      attempt = 0;
      wsState = 'open';
      if (msg.role !== role || first) {
        role = msg.role;
        status();
      }
      if (first && held) send(held);
    } else if (msg.type === 'gestures') {
      counts.accepted += Number(msg.accepted) || 0;
      counts.dropped += Number(msg.dropped) || 0;
      postCounts();
    } else if (msg.type === 'error') {
      // before the first state: the hello (token) was refused; the page's own socket says so
      if (wsState !== 'open') return;
      counts.refused++;
      postMessage({ type: 'refused', status: msg.status, detail: msg.detail });
      postCounts();
    }
  };
  sock.onclose = () => {
    if (ws !== sock) return;
    ws = null;
    wsState = 'closed';
    status();
    if (!conf) return;
    const delay = Math.min(10000, 500 * 2 ** attempt++) * (0.8 + 0.4 * Math.random());
    retryTimer = setTimeout(connect, delay);
  };
}

function disconnect() {
  clearTimeout(retryTimer);
  const old = ws;
  ws = null;
  wsState = 'closed';
  role = null;
  if (old) old.close();
}

/** One gesture to the service: over the socket when it is open (and authenticated), else
 * over REST at most at 10 Hz (a release at once). */
function send(gesture) {
  if (!conf) return;
  const now = performance.now();
  const g = gesture.kind === 'release' ? gesture : { ...gesture, lease_ms: leaseMs(now) };
  lastSend = now;
  if (ws && wsState === 'open' && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify({ type: 'gesture', gesture: g }));
    count(g);
    return;
  }
  if (g.kind !== 'release' && (restBusy || performance.now() - restAt < REST_GAP_MS)) return;
  restPost(g);
}

/** The lease for a renewal sent at ``now``: LEASE_MS, longer while the timer has lately been
 * delayed (LEASE_GAPS times the longest gap of the last GAP_MEMORY_MS, up to MAX_LEASE_MS). */
function leaseMs(now) {
  const gap = held && lastSend >= holdStart ? now - lastSend : 0;
  if (gap >= longGap.ms || now - longGap.at > GAP_MEMORY_MS) longGap = { ms: gap, at: now };
  return Math.round(Math.min(MAX_LEASE_MS, Math.max(LEASE_MS, LEASE_GAPS * longGap.ms)));
}

let restAt = -Infinity;
async function restPost(g) {
  restBusy = true;
  restAt = performance.now();
  count(g);
  counts.viaRest++;
  try {
    const res = await fetch(conf.restUrl, {
      method: 'POST',
      headers: { 'Content-Type': 'application/json', ...(conf.token ? { Authorization: `Bearer ${conf.token}` } : {}) },
      body: JSON.stringify({ gestures: [g] }),
    });
    const body = await res.json().catch(() => ({}));
    if (res.ok) counts.accepted += Number(body.accepted) || 1;
    else {
      counts.refused++;
      postMessage({ type: 'refused', status: res.status, detail: typeof body.detail === 'string' ? body.detail : `HTTP ${res.status}` });
    }
  } catch {
    counts.refused++;
    postMessage({ type: 'refused', status: 0, detail: 'the API is unreachable' });
  } finally {
    restBusy = false;
    postCounts();
  }
}

function count(g) {
  counts.sent++;
  if (g.kind === 'release') counts.releases++;
  else counts.points++;
  postCounts();
}

function tick() {
  if (!held) return;
  if (performance.now() - lastSend >= MIN_GAP_MS) send(held);
}

onmessage = (e) => {
  const m = e.data || {};
  if (m.type === 'open') {
    disconnect();
    conf = { url: m.url, restUrl: m.restUrl, token: m.token };
    attempt = 0;
    connect();
  } else if (m.type === 'hold') {
    const first = !held;
    held = m.gesture;
    if (first) holdStart = performance.now();
    if (!timer) timer = setInterval(tick, PERIOD_MS);
    if (first || performance.now() - lastSend >= MIN_GAP_MS) send(held);
  } else if (m.type === 'release') {
    const was = held;
    held = null;
    clearInterval(timer);
    timer = 0;
    if (was || m.force) send({ kind: 'release' });
    postCounts(true);
  } else if (m.type === 'close') {
    held = null;
    clearInterval(timer);
    timer = 0;
    conf = null;
    disconnect();
    status();
  }
};
