import { defineConfig } from 'vite';

// `npm run build` writes dist/, which the API serves at /. `npm run dev` proxies /api
// (REST and WebSocket) to a running API (default http://127.0.0.1:8000).
const api = process.env.DMP_COACH_API || 'http://127.0.0.1:8000';

export default defineConfig({
  base: './',
  build: { outDir: 'dist', emptyOutDir: true, target: 'es2020', sourcemap: false },
  server: { proxy: { '/api': { target: api, ws: true, changeOrigin: true } } },
});
