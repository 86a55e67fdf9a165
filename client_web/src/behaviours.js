// Saved behaviours: save the open session's weights under a name, load one into the session,
// export one as JSON (a download) and import such a document (POST /api/behaviours).

import { api } from './api.js';
import { act, feedback } from './feedback.js';
import { refreshBehaviours } from './polling.js';
import { renderControls } from './role.js';
import { applySession, refreshPath } from './session.js';
import { $, state, token } from './state.js';

async function save(e) {
  e.preventDefault();
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const name = $('#save-name').value.trim();
  if (!name) return;
  const res = await act('Save behaviour', $('#save-form button'), () => api.saveBehaviour(sid, name, token()), {
    ok: (r) => `Saved “${r.name}”`, done: renderControls,
  });
  if (res !== undefined) {
    $('#save-name').value = '';
    refreshBehaviours();
  }
}

async function load(bid, name, button) {
  const sid = state.sid;
  if (!sid) return feedback('Select or start a session first', 'warn');
  const res = await act(`Load “${name}”`, button, () => api.loadBehaviour(sid, bid, token()), { ok: `Loaded “${name}”`, done: renderControls });
  if (res !== undefined) {
    state.undone = 0;
    applySession(res.session); // {step, session}
    refreshPath();
  }
}

async function exportBehaviour(bid, name, button) {
  const data = await act(`Export “${name}”`, button, () => api.exportBehaviour(bid), { ok: `Exported “${name}”` });
  if (data === undefined) return;
  const blob = new Blob([JSON.stringify(data, null, 2)], { type: 'application/json' });
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = `behaviour-${name.replace(/[^A-Za-z0-9_-]+/g, '_')}-${bid}.json`;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

/** Import: an exported behaviour document (file picker) -> POST /api/behaviours. */
async function importFile(e) {
  const file = e.target.files && e.target.files[0];
  e.target.value = '';
  if (!file) return;
  let doc;
  try {
    doc = JSON.parse(await file.text());
  } catch (err) {
    return feedback(`Import refused: ${file.name} is not JSON (${err.message})`, 'error');
  }
  const res = await act(`Import ${file.name}`, $('#import-btn'), () => api.importBehaviour(doc), {
    ok: (r) => `Imported “${r.name}” (${r.robot_model})`,
  });
  if (res !== undefined) refreshBehaviours();
}

export function initBehaviours() {
  $('#save-form').addEventListener('submit', save);
  $('#behaviour-list').addEventListener('click', (e) => {
    const b = e.target.closest('button[data-bact]');
    if (!b) return;
    const li = b.closest('li[data-bid]');
    if (b.dataset.bact === 'load') load(li.dataset.bid, li.dataset.name, b);
    else exportBehaviour(li.dataset.bid, li.dataset.name, b);
  });
  $('#import-btn').addEventListener('click', () => $('#import-file').click());
  $('#import-file').addEventListener('change', importFile);
}
