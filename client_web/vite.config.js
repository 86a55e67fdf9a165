import { copyFileSync, createReadStream, existsSync, mkdirSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';
import { defineConfig } from 'vite';

// `npm run build` writes dist/, which the API serves at /. `npm run build:test` (mode "test")
// writes dist-test/, the same page with the test hook (src/testhook.js: window.dmpCoach) that
// the browser tests drive; `__DMP_COACH_TEST_HOOK__` is true only there and in the dev server,
// so the production bundle has no hook (test/testhook.test.js checks both). `npm run dev`
// proxies /api (REST and WebSocket) to a running API (default http://127.0.0.1:8000).
const api = process.env.DMP_COACH_API || 'http://127.0.0.1:8000';

// MediaPipe Pose (src/pose/tracker.js) loads its script, wasm and models at run time from
// mediapipe/pose/ next to the page: they are copied there from the npm package, so the page
// needs nothing from another origin. Only the lite landmark model is copied
// (POSE_OPTIONS.modelComplexity = 0); the full and heavy ones are left out of the bundle.
const here = dirname(fileURLToPath(import.meta.url));
const POSE_DIR = join(here, 'node_modules', '@mediapipe', 'pose');
const POSE_FILES = [
  'pose.js',
  'pose_solution_packed_assets_loader.js',
  'pose_solution_packed_assets.data',
  'pose_solution_simd_wasm_bin.js',
  'pose_solution_simd_wasm_bin.wasm',
  'pose_solution_simd_wasm_bin.data',
  'pose_solution_wasm_bin.js',
  'pose_solution_wasm_bin.wasm',
  'pose_web.binarypb',
  'pose_landmark_lite.tflite',
];
const POSE_URL = 'mediapipe/pose/';

function mediapipeAssets() {
  let outDir = 'dist';
  return {
    name: 'dmp-coach-mediapipe-assets',
    configResolved(config) {
      outDir = config.build.outDir;
    },
    writeBundle() {
      const dest = join(here, outDir, POSE_URL);
      mkdirSync(dest, { recursive: true });
      for (const f of POSE_FILES) {
        const src = join(POSE_DIR, f);
        if (!existsSync(src)) throw new Error(`@mediapipe/pose has no ${f}: run npm ci`);
        copyFileSync(src, join(dest, f));
      }
    },
    configureServer(server) {
      server.middlewares.use((req, res, next) => {
        const path = (req.url || '').split('?')[0];
        const i = path.indexOf(`/${POSE_URL}`);
        const f = i >= 0 ? path.slice(i + POSE_URL.length + 1) : null;
        if (!f || !POSE_FILES.includes(f)) return next();
        if (f.endsWith('.wasm')) res.setHeader('Content-Type', 'application/wasm');
        else if (f.endsWith('.js')) res.setHeader('Content-Type', 'text/javascript');
        createReadStream(join(POSE_DIR, f)).pipe(res);
      });
    },
  };
}

/** The test build's mode (`vite build --mode test`) and where it goes. */
const TEST_MODE = 'test';
const TEST_OUT_DIR = 'dist-test';

export default defineConfig(({ command, mode }) => ({
  base: './',
  build: { outDir: mode === TEST_MODE ? TEST_OUT_DIR : 'dist', emptyOutDir: true, target: 'es2020', sourcemap: false },
  define: { __DMP_COACH_TEST_HOOK__: JSON.stringify(command === 'serve' || mode === TEST_MODE) },
  server: { proxy: { '/api': { target: api, ws: true, changeOrigin: true } } },
  plugins: [mediapipeAssets()],
}));
