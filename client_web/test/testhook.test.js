// The test hook (src/testhook.js: window.dmpCoach, window.dmpCoachWebcam) is in the test build
// only: Vite builds the page both ways here, in memory, with vite.config.js.
import assert from 'node:assert/strict';
import { dirname, join } from 'node:path';
import { test } from 'node:test';
import { fileURLToPath } from 'node:url';

import { build } from 'vite';

const root = join(dirname(fileURLToPath(import.meta.url)), '..');
// what testhook.js assigns; the bundle keeps `window.<name>=` (the store's keys "dmpCoach.*" are
// not the hook)
const HOOKS = [/\bdmpCoach\s*=/, /\bdmpCoachWebcam\s*=/];

/** The JavaScript of the page built in `mode`, every chunk (and the worker) joined. */
async function bundle(mode) {
  const out = await build({ root, mode, logLevel: 'silent', build: { write: false } });
  const outputs = (Array.isArray(out) ? out : [out]).flatMap((o) => o.output);
  const js = outputs.filter((f) => f.fileName.endsWith('.js'));
  assert.ok(js.length > 0, `the ${mode} build has no JavaScript`);
  return js.map((f) => (f.type === 'chunk' ? f.code : String(f.source))).join('\n');
}

test('the production build (npm run build) has no test hook', async () => {
  const code = await bundle('production');
  for (const hook of HOOKS) assert.doesNotMatch(code, hook);
  assert.ok(!code.includes('chartsHub'), 'the hook object is in the production bundle');
});

test('the test build (npm run build:test) has the test hook', async () => {
  const code = await bundle('test');
  for (const hook of HOOKS) assert.match(code, hook);
  assert.ok(code.includes('chartsHub'));
});
