// One Euro filter: the formula by hand, a still signal smoothed, a fast one followed.
import assert from 'node:assert/strict';
import { test } from 'node:test';

import { ONE_EURO, OneEuroFilter, PointsFilter, smoothingFactor } from '../src/pose/filter.js';

test('the stated parameters', () => {
  assert.deepEqual({ ...ONE_EURO }, { minCutoff: 1.5, beta: 2.0, dCutoff: 1.0 });
});

test('first sample passes; with beta = 0 it is a first-order low-pass of cutoff minCutoff', () => {
  const f = new OneEuroFilter({ minCutoff: 1.5, beta: 0, dCutoff: 1.0 });
  assert.equal(f.filter(0, 0), 0);
  const T = 1 / 30;
  const alpha = 1 / (1 + 1 / (2 * Math.PI * 1.5 * T)); // 0.2390572
  assert.ok(Math.abs(alpha - 0.2390572) < 1e-6);
  assert.ok(Math.abs(smoothingFactor(1.5, T) - alpha) < 1e-15);
  const y1 = f.filter(1, T);
  assert.ok(Math.abs(y1 - alpha) < 1e-12);
  const y2 = f.filter(1, 2 * T);
  assert.ok(Math.abs(y2 - (alpha + alpha * (1 - alpha))) < 1e-12);
});

test('the speed term: fc = minCutoff + beta |dx_hat| (one step by hand)', () => {
  const f = new OneEuroFilter({ minCutoff: 1.0, beta: 2.0, dCutoff: 1.0 });
  f.filter(0, 0);
  const T = 0.1;
  const dx = 0.5 / T; // 5 m/s
  const dxHat = smoothingFactor(1.0, T) * dx;
  const fc = 1.0 + 2.0 * Math.abs(dxHat);
  assert.ok(Math.abs(f.filter(0.5, T) - smoothingFactor(fc, T) * 0.5) < 1e-12);
});

test('a still, noisy hand is smoothed; a fast one lags less than with beta = 0', () => {
  let seed = 1;
  const rand = () => ((seed = (seed * 16807) % 2147483647) / 2147483647 - 0.5) * 0.02; // +-1 cm
  const f = new OneEuroFilter();
  const raw = [], out = [];
  for (let k = 0; k < 300; k++) {
    const x = 0.3 + rand();
    raw.push(x);
    out.push(f.filter(x, k / 30));
  }
  const sd = (v) => {
    const m = v.reduce((a, b) => a + b, 0) / v.length;
    return Math.sqrt(v.reduce((a, b) => a + (b - m) ** 2, 0) / v.length);
  };
  assert.ok(sd(out.slice(60)) < 0.5 * sd(raw.slice(60)), `${sd(out)} vs ${sd(raw)}`);
  // a 1 m/s sweep: the adaptive cutoff lags behind less than the fixed one
  const fast = new OneEuroFilter(), fixed = new OneEuroFilter({ ...ONE_EURO, beta: 0 });
  let a = 0, b = 0;
  for (let k = 0; k <= 30; k++) {
    a = fast.filter(k / 30, k / 30);
    b = fixed.filter(k / 30, k / 30);
  }
  assert.ok(1 - a < 0.5 * (1 - b), `lag ${1 - a} vs ${1 - b}`);
});

test('a repeated time stamp adds nothing; bad parameters are refused', () => {
  const f = new OneEuroFilter();
  f.filter(1, 0);
  assert.equal(f.filter(5, 0), 1);
  assert.throws(() => new OneEuroFilter({ minCutoff: 0, beta: 1, dCutoff: 1 }), RangeError);
});

test('points filter: per joint and coordinate; a joint that disappears starts afresh', () => {
  const f = new PointsFilter();
  f.filter({ w: [0, 0, 0] }, 0);
  const moved = f.filter({ w: [1, 1, 1] }, 1 / 30);
  assert.ok(moved.w.every((v) => v > 0 && v < 1));
  f.filter({}, 2 / 30); // lost
  assert.deepEqual(f.filter({ w: [1, 1, 1] }, 3 / 30).w, [1, 1, 1]);
});
