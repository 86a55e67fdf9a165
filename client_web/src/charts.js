// Live plots of the session's telemetry, drawn with uPlot. Each chart reads its data from a
// fixed-size ring buffer (ring.js) as zero-copy typed-array views, so the page's memory stays
// flat however long the stream runs. Redraws happen in an animation frame at most every
// DRAW_MS (~25 fps) and only after new samples (frames.js); samples arrive at ~50 Hz.

import uPlot from 'uplot';
import 'uplot/dist/uPlot.min.css';
import { throttledDraw } from './frames.js';
import { RingSeries } from './ring.js';
import { unitsText } from './demomodel.js';

export const WINDOW_S = 10;
// 50 Hz x 10 s = 500 samples; room for a faster stream or jitter without growing.
export const CAPACITY = 1024;
// Shortest time between two redraws of the charts, ms.
const DRAW_MS = 40;

// A pause in the stream longer than this is drawn as a gap, not a straight line across it.
const GAP_S = 0.5;

/** uPlot gap refiner: break the line where consecutive samples are more than GAP_S apart. */
function timeGaps(u, sidx, idx0, idx1, nullGaps) {
  const t = u.data[0];
  const out = nullGaps ? nullGaps.slice() : [];
  for (let i = idx0 + 1; i <= idx1; i++) {
    if (t[i] - t[i - 1] > GAP_S) {
      out.push([Math.round(u.valToPos(t[i - 1], 'x', true)) + 1, Math.round(u.valToPos(t[i], 'x', true)) - 1]);
    }
  }
  out.sort((a, b) => a[0] - b[0]);
  return out;
}

/** |C|: the norm of the coupling term C_y. */
export function couplingNorm(c) {
  let c2 = 0;
  for (const v of c) c2 += v * v;
  return Math.sqrt(c2);
}

const JOINT_COLOURS = ['#2563eb', '#dc2626', '#16a34a', '#9333ea', '#ea580c', '#0891b2', '#ca8a04', '#db2777'];

function baseOptions(el, title, series, extra = {}) {
  const width = Math.max(200, el.clientWidth || 400);
  return {
    title,
    width,
    height: 170,
    legend: { show: true, live: false },
    cursor: { drag: { x: false, y: false }, points: { show: false } },
    scales: {
      x: {
        time: false,
        // Always the last WINDOW_S seconds, ending at the newest sample.
        range: (u, min, max) =>
          min == null || max == null || !(max > min)
            ? [Math.max(0, (max ?? 0) - WINDOW_S), Math.max(0, (max ?? 0) - WINDOW_S) + WINDOW_S]
            : [Math.max(min, max - WINDOW_S), max],
      },
      ...(extra.scales || {}),
    },
    axes: [
      { label: 't (s)', size: 36, labelSize: 14, grid: { stroke: '#e5e7eb' }, ticks: { stroke: '#e5e7eb' } },
      ...(extra.axes || [{ grid: { stroke: '#e5e7eb' }, ticks: { stroke: '#e5e7eb' }, size: 52 }]),
    ],
    series: [{ label: 't' }, ...series.map((x) => ({ gaps: timeGaps, ...x }))],
  };
}

const padded = (least) => (u, min, max) => {
  const pad = Math.max(least, (max - min) * 0.08);
  return [min - pad, max + pad];
};

/** uPlot series, scales and axes of joint positions with their units: one axis for "rad"
 * (left) and one for "m" (right) when a robot has both (a Panda's fingers), each joint's
 * legend label carrying its unit. Shared by the live chart and the demonstration preview. */
export function jointPlot(names, units) {
  const u = names.map((_, i) => (units && units[i] === 'm' ? 'm' : 'rad'));
  const kinds = [...new Set(u)].sort((a, b) => (a === 'rad' ? -1 : b === 'rad' ? 1 : 0));
  const series = names.map((n, i) => ({
    label: `${n} (${u[i]})`, stroke: JOINT_COLOURS[i % JOINT_COLOURS.length], width: 1.5, scale: u[i],
  }));
  const scales = Object.fromEntries(kinds.map((k) => [k, { range: padded(k === 'm' ? 0.005 : 0.05) }]));
  const axes = kinds.map((k, i) => ({
    scale: k, side: i === 0 ? 3 : 1, label: `q (${k})`, labelSize: 14, size: i === 0 ? 52 : 48,
    grid: { show: i === 0, stroke: '#e5e7eb' }, ticks: { stroke: '#e5e7eb' },
  }));
  return { series, scales, axes };
}

class LiveChart {
  constructor(el, makeOptions, columns) {
    this.el = el;
    this.makeOptions = makeOptions;
    this.ring = new RingSeries(CAPACITY, columns);
    this.dirty = false;
    this.plot = new uPlot(makeOptions(el), this.ring.views(), el);
  }

  /** uPlot's data (what the chart holds), for tests: [t[], series1[], ...] */
  get data() {
    return this.plot.data;
  }

  push(values) {
    this.ring.push(values);
    this.dirty = true;
  }

  clear() {
    this.ring.clear();
    this.dirty = true;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    this.plot.setData(this.ring.views());
  }

  resize() {
    const w = Math.max(200, this.el.clientWidth);
    if (w !== this.plot.width) this.plot.setSize({ width: w, height: this.plot.height });
  }

  destroy() {
    this.plot.destroy();
  }
}

export class Charts {
  /** @param {{joints: HTMLElement, coupling: HTMLElement, omega: HTMLElement}} els */
  constructor(els) {
    this.els = els;
    this.jointNames = [];
    this.jointUnits = [];
    this.lastT = -Infinity;
    this.joints = this.makeJoints(['q1'], ['rad']);
    this.coupling = new LiveChart(
      els.coupling,
      (el) =>
        baseOptions(
          el,
          'Coupling |C| and gate s',
          [
            { label: '|C|', stroke: '#dc2626', width: 1.5, scale: 'c' },
            { label: 's', stroke: '#16a34a', width: 1.5, scale: 's' },
          ],
          {
            scales: { c: { range: (u, min, max) => [0, Math.max(1, max * 1.1)] }, s: { range: [0, 1.05] } },
            axes: [
              { scale: 'c', label: '|C|', labelSize: 14, size: 52, stroke: '#dc2626', grid: { stroke: '#e5e7eb' } },
              { scale: 's', side: 1, label: 's', labelSize: 14, size: 40, stroke: '#16a34a', grid: { show: false } },
            ],
          },
        ),
      3,
    );
    this.omega = new LiveChart(
      els.omega,
      (el) =>
        baseOptions(el, 'Oscillator frequency Ω', [{ label: 'Ω (rad/s)', stroke: '#9333ea', width: 1.5 }], {
          scales: {
            y: {
              range: (u, min, max) => {
                const pad = Math.max(0.05, (max - min) * 0.2);
                return [min - pad, max + pad];
              },
            },
          },
        }),
      2,
    );
    this.ro = new ResizeObserver(() => this.resize());
    for (const el of Object.values(els)) this.ro.observe(el);
    this.requestDraw = throttledDraw(() => this.draw(), DRAW_MS);
    // Background tabs get no animation frames: keep the buffers drawn at a low rate anyway.
    this.fallback = setInterval(() => {
      if (document.hidden) this.draw();
    }, 1000);
  }

  makeJoints(names, units) {
    const { series, scales, axes } = jointPlot(names, units);
    return new LiveChart(
      this.els.joints,
      (el) => baseOptions(el, `Joint positions q (${unitsText(units)})`, series, { scales, axes }),
      1 + names.length,
    );
  }

  /** Configure for a robot's joints and their units ("rad" / "m"; rebuilds the joint chart
   * when either changes). */
  setJoints(names, units) {
    const list = names && names.length ? names : ['q1'];
    const u = list.map((_, i) => (units && units[i] === 'm' ? 'm' : 'rad'));
    if (list.length === this.jointNames.length && list.every((n, i) => n === this.jointNames[i]) &&
        u.every((x, i) => x === this.jointUnits[i])) return;
    this.jointNames = list.slice();
    this.jointUnits = u;
    this.joints.destroy();
    this.joints = this.makeJoints(list, u);
  }

  clear() {
    this.joints.clear();
    this.coupling.clear();
    this.omega.clear();
    this.lastT = -Infinity;
    this.requestDraw();
  }

  /** One telemetry message (TelemetryPayload): {t, q, c_y, s, omega, ...}. */
  push(msg) {
    const { t, q } = msg;
    if (t < this.lastT - 1e-9) this.clear(); // the session restarted: its clock began again
    if (t === this.lastT) return;
    this.lastT = t;
    // Telemetry can come before the session state that names the joints.
    if (q.length !== this.jointNames.length) this.setJoints(q.map((_, i) => `q${i + 1}`), this.jointUnits);
    const row = new Array(1 + q.length);
    row[0] = t;
    for (let i = 0; i < q.length; i++) row[i + 1] = q[i];
    this.joints.push(row);
    this.coupling.push([t, couplingNorm(msg.c_y), msg.s]);
    this.omega.push([t, msg.omega]);
    this.requestDraw();
  }

  draw() {
    this.joints.draw();
    this.coupling.draw();
    this.omega.draw();
  }

  resize() {
    this.joints.resize();
    this.coupling.resize();
    this.omega.resize();
  }
}
