// What the coach did that must survive a reconnection or a reload: the coach token of each
// session this browser started or whose token the service accepted (localStorage, so a reload
// keeps control; a token the service refused is never stored), the view state (selected
// session, plane, push/pull) in sessionStorage, per tab, and the browser's preferences (the
// 3-D view on or off) in localStorage.

const TOKENS_KEY = 'dmpCoach.tokens';
const VIEW_KEY = 'dmpCoach.view';
const PREFS_KEY = 'dmpCoach.prefs';

function readJSON(storage, key, fallback) {
  try {
    const raw = storage.getItem(key);
    return raw ? JSON.parse(raw) : fallback;
  } catch {
    return fallback;
  }
}

function writeJSON(storage, key, value) {
  try {
    storage.setItem(key, JSON.stringify(value));
  } catch {
    /* storage full or disabled: the in-memory copy still works for this page */
  }
}

const tokens = readJSON(localStorage, TOKENS_KEY, {});
const stamps = readJSON(localStorage, TOKENS_KEY + '.at', {});
const PRUNE_AFTER_MS = 60_000;

// Another tab of this browser started a session or took control: its token counts here too.
window.addEventListener('storage', (e) => {
  if (e.key === TOKENS_KEY) {
    const fresh = readJSON(localStorage, TOKENS_KEY, {});
    for (const k of Object.keys(tokens)) if (!(k in fresh)) delete tokens[k];
    Object.assign(tokens, fresh);
  } else if (e.key === TOKENS_KEY + '.at') {
    Object.assign(stamps, readJSON(localStorage, TOKENS_KEY + '.at', {}));
  }
});

function saveTokens() {
  writeJSON(localStorage, TOKENS_KEY, tokens);
  writeJSON(localStorage, TOKENS_KEY + '.at', stamps);
}

export function getToken(sid) {
  return sid ? tokens[sid] || null : null;
}

export function setToken(sid, token) {
  if (!sid) return;
  if (token) {
    tokens[sid] = token;
    stamps[sid] = Date.now();
  } else {
    delete tokens[sid];
    delete stamps[sid];
  }
  saveTokens();
}

/** Forget tokens of sessions that no longer exist (keeps storage from growing); a token
 * stored less than a minute ago is kept whatever the list says (another tab's fresh session). */
export function pruneTokens(liveIds) {
  const live = new Set(liveIds);
  const now = Date.now();
  let changed = false;
  for (const sid of Object.keys(tokens)) {
    if (!live.has(sid) && now - (stamps[sid] || 0) > PRUNE_AFTER_MS) {
      delete tokens[sid];
      delete stamps[sid];
      changed = true;
    }
  }
  if (changed) saveTokens();
}

const defaults = { sessionId: null, plane: null, mode: 'push' };
const view = { ...defaults, ...readJSON(sessionStorage, VIEW_KEY, {}) };

export function getView() {
  return view;
}

export function updateView(patch) {
  Object.assign(view, patch);
  writeJSON(sessionStorage, VIEW_KEY, view);
}

const prefs = readJSON(localStorage, PREFS_KEY, {});

/** A preference of this browser (kept across reloads and tabs). */
export function getPref(name, fallback) {
  return name in prefs ? prefs[name] : fallback;
}

export function setPref(name, value) {
  prefs[name] = value;
  writeJSON(localStorage, PREFS_KEY, prefs);
}
