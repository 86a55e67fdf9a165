// REST client for /api: JSON in and out, the coach token as a bearer header, and the API's
// own error text ({"detail": "..."}) surfaced as the Error message.

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
    this.detail = detail;
  }
}

function detailText(body, status) {
  if (body && typeof body === 'object' && 'detail' in body) {
    const d = body.detail;
    if (typeof d === 'string') return d;
    if (Array.isArray(d)) {
      // FastAPI validation errors: [{loc, msg, type}, ...]
      return d
        .map((e) => (e && e.msg ? `${(e.loc || []).slice(1).join('.') || 'body'}: ${e.msg}` : JSON.stringify(e)))
        .join('; ');
    }
    return JSON.stringify(d);
  }
  return `HTTP ${status}`;
}

export async function request(method, path, { body, token, timeoutMs = 8000 } = {}) {
  const headers = { Accept: 'application/json' };
  const form = typeof FormData !== 'undefined' && body instanceof FormData; // multipart: the browser sets its type
  if (body !== undefined && !form) headers['Content-Type'] = 'application/json';
  if (token) headers.Authorization = `Bearer ${token}`;
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(), timeoutMs);
  let res;
  try {
    res = await fetch(path, {
      method,
      headers,
      body: body === undefined || form ? body : JSON.stringify(body),
      signal: ctrl.signal,
      cache: 'no-store',
    });
  } catch (err) {
    throw new ApiError(0, err && err.name === 'AbortError' ? 'the API did not answer in time' : 'the API is unreachable');
  } finally {
    clearTimeout(timer);
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = text;
    }
  }
  if (!res.ok) throw new ApiError(res.status, detailText(data, res.status));
  return data;
}

export const api = {
  robots: () => request('GET', '/api/robots', { timeoutMs: 4000 }),
  sessions: () => request('GET', '/api/sessions', { timeoutMs: 4000 }),
  session: (sid) => request('GET', `/api/sessions/${encodeURIComponent(sid)}`),
  // creating a session learns its demonstration first: as long as the service may take (gateway: 60 s)
  createSession: (body) => request('POST', '/api/sessions', { body, timeoutMs: 60000 }),
  deleteSession: (sid, token) => request('DELETE', `/api/sessions/${encodeURIComponent(sid)}`, { token }),
  coaching: (sid, action, token) =>
    request('POST', `/api/sessions/${encodeURIComponent(sid)}/coaching/${action}`, { token }),
  gestures: (sid, gestures, token) =>
    request('POST', `/api/sessions/${encodeURIComponent(sid)}/gestures`, { body: { gestures }, token }),
  pattern: (sid, pattern, token) =>
    request('POST', `/api/sessions/${encodeURIComponent(sid)}/pattern`, { body: { pattern }, token }),
  undo: (sid, token) => request('POST', `/api/sessions/${encodeURIComponent(sid)}/undo`, { token }),
  redo: (sid, token) => request('POST', `/api/sessions/${encodeURIComponent(sid)}/redo`, { token }),
  // {role: 'coach' | 'watcher'}; 403 for a wrong token
  role: (sid, token) => request('GET', `/api/sessions/${encodeURIComponent(sid)}/role`, { token }),
  path: (sid) => request('GET', `/api/sessions/${encodeURIComponent(sid)}/path`, { timeoutMs: 4000 }),
  saveBehaviour: (sid, name, token) =>
    request('POST', `/api/sessions/${encodeURIComponent(sid)}/behaviours`, { body: { name }, token }),
  loadBehaviour: (sid, bid, token) =>
    request('POST', `/api/sessions/${encodeURIComponent(sid)}/behaviours/${encodeURIComponent(bid)}/load`, { token, timeoutMs: 20000 }),
  behaviours: () => request('GET', '/api/behaviours', { timeoutMs: 4000 }),
  // an exported behaviour document (GET .../export) saved again: 201 the saved behaviour
  importBehaviour: (doc) => request('POST', '/api/behaviours', { body: doc, timeoutMs: 20000 }),
  exportBehaviour: (bid) => request('GET', `/api/behaviours/${encodeURIComponent(bid)}/export`),
  // issue 18: a robot's demonstrations (DemonstrationOut; one of them adds time, positions)
  demonstrations: (rid) => request('GET', `${demos(rid)}`, { timeoutMs: 4000 }),
  demonstration: (rid, did) => request('GET', `${demos(rid)}/${encodeURIComponent(did)}`),
  // a CSV or NPZ file, multipart (field "file"; "joints": the ones that take part, the others
  // may stay still): the frequency and periods are extracted
  uploadDemonstration: (rid, file, joints) => {
    const form = new FormData();
    form.append('file', file, file.name);
    if (joints) form.append('joints', joints.join(','));
    return request('POST', demos(rid), { body: form, timeoutMs: 60000 });
  },
  // the request returns when the recording is done: its duration plus the extraction's time
  recordDemonstration: (rid, seconds, joints) =>
    request('POST', `${demos(rid)}/record`, {
      body: joints ? { duration_s: seconds, joints } : { duration_s: seconds }, timeoutMs: seconds * 1000 + 60000,
    }),
  deleteDemonstration: (rid, did) => request('DELETE', `${demos(rid)}/${encodeURIComponent(did)}`),
};

function demos(rid) {
  return `/api/robots/${encodeURIComponent(rid)}/demonstrations`;
}
