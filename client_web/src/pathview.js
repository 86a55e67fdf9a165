// The coaching view: the end-effector path of one period (a closed loop) projected on a plane
// (x-y, y-z or x-z), the original pattern in red (dashed, drawn on top so it stays visible
// where the current one still equals it) and the current one in green, the live end-effector,
// and the coach's gesture. While the pointer is held, the field origin o follows the pointer
// and the direction d is the drag's: from the press point to the pointer (reversed in Pull),
// once the pointer is 6 px away. Every pointer event hands the gesture to onGesture (the page
// streams it: gesturestream.js hands it to the Worker, which renews it at 50 Hz); on release
// onRelease fires.
// Pointer events with touch-action: none, so touch and pen work exactly like the mouse.

import { throttledDraw } from './frames.js';

const SVG_NS = 'http://www.w3.org/2000/svg';
const DRAG_THRESHOLD_PX = 6;
// Shortest time between two redraws of the end-effector marker, ms (the charts' rate).
const EE_DRAW_MS = 40;

export const PLANES = {
  xy: { axes: [0, 1], labels: ['x', 'y'] },
  yz: { axes: [1, 2], labels: ['y', 'z'] },
  xz: { axes: [0, 2], labels: ['x', 'z'] },
};

function el(name, attrs = {}, parent) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function niceStep(span, target = 6) {
  const raw = span / target;
  const mag = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 2.5, 5, 10]) if (raw <= m * mag) return m * mag;
  return 10 * mag;
}

function fmt(v) {
  return Math.abs(v) < 1e-9 ? '0' : Number(v.toPrecision(3)).toString();
}

export class PathView {
  /**
   * @param {HTMLElement} container
   * @param {{ onGesture: (g: {kind: 'point', o: number[], d: number[]}) => void,
   *           onRelease: () => void, mode: () => 'push'|'pull', radius: () => number,
   *           canGesture?: () => boolean, onRefused?: () => void }} opts
   */
  constructor(container, { onGesture, onRelease, mode, radius, canGesture = () => true, onRefused = () => {} }) {
    this.container = container;
    this.onGesture = onGesture;
    this.onRelease = onRelease;
    this.mode = mode;
    this.radius = radius;
    this.canGesture = canGesture;
    this.onRefused = onRefused;
    this.shown = null; // a gesture drawn without a pointer (typed o and d): {o, d, mode}
    this.plane = 'xy';
    this.original = [];
    this.current = [];
    this.ee = null;
    this.requestEE = throttledDraw(() => this.renderEE(), EE_DRAW_MS);
    this.bounds = null; // world bounds of the view [xmin, xmax, ymin, ymax] (in-plane)
    this.pointer = null; // {id, press: [px, py], at: [px, py], o: [3], d: [3] | null, mode}
    this.sent = 0; // gestures handed to onGesture (pointer events)

    this.svg = el('svg', { class: 'pathview', role: 'img', 'aria-label': 'end-effector path' }, container);
    this.gGrid = el('g', { class: 'grid' }, this.svg);
    this.pCurrent = el('polygon', { class: 'path current' }, this.svg);
    this.pOriginal = el('polygon', { class: 'path original' }, this.svg);
    this.gGesture = el('g', { class: 'gesture' }, this.svg);
    this.cField = el('circle', { class: 'field', r: 0 }, this.gGesture);
    this.lArrow = el('line', { class: 'arrow', 'marker-end': 'url(#arrowhead)' }, this.gGesture);
    this.cOrigin = el('circle', { class: 'origin', r: 5 }, this.gGesture);
    this.cEE = el('circle', { class: 'ee', r: 6 }, this.svg);
    const defs = el('defs', {}, this.svg);
    const marker = el(
      'marker',
      { id: 'arrowhead', viewBox: '0 0 10 10', refX: 8, refY: 5, markerWidth: 6, markerHeight: 6, orient: 'auto-start-reverse' },
      defs,
    );
    el('path', { d: 'M 0 0 L 10 5 L 0 10 z', class: 'arrowhead' }, marker);
    this.gGesture.style.display = 'none';

    this.svg.addEventListener('pointerdown', (e) => this.down(e));
    this.svg.addEventListener('pointermove', (e) => this.move(e));
    for (const type of ['pointerup', 'pointercancel', 'lostpointercapture']) {
      this.svg.addEventListener(type, (e) => this.up(e));
    }
    this.svg.addEventListener('contextmenu', (e) => e.preventDefault());
    this.measured = null; // [w, h] of the container, re-measured only when it resizes
    this.ro = new ResizeObserver(() => {
      this.measured = null;
      this.render();
    });
    this.ro.observe(container);
    this.render();
  }

  /** The container's size; cached between resizes, so drawing the end-effector at the
   * telemetry rate never forces a layout. */
  get size() {
    if (!this.measured) this.measured = [Math.max(100, this.container.clientWidth), Math.max(100, this.container.clientHeight)];
    return this.measured;
  }

  setPlane(plane) {
    if (!PLANES[plane] || plane === this.plane) return;
    this.plane = plane;
    this.bounds = null;
    this.render();
  }

  /** New paths (arrays of [x, y, z]); the view fits them once and then only grows. */
  setPaths(original, current) {
    this.original = original;
    this.current = current;
    this.fit(false);
    this.render();
  }

  /** The end-effector from the telemetry (~50 Hz): drawn at most every EE_DRAW_MS. */
  setEndEffector(x) {
    this.ee = x;
    this.requestEE();
  }

  reset() {
    this.original = [];
    this.current = [];
    this.ee = null;
    this.bounds = null;
    this.render();
  }

  /** Fit the view to the paths; with force false, only grow the bounds (no jumping view). */
  fit(force = true) {
    const [a, b] = PLANES[this.plane].axes;
    const pts = [...this.original, ...this.current];
    if (!pts.length) return;
    let xmin = Infinity, xmax = -Infinity, ymin = Infinity, ymax = -Infinity;
    for (const p of pts) {
      const u = p[a] ?? 0, v = p[b] ?? 0;
      if (u < xmin) xmin = u;
      if (u > xmax) xmax = u;
      if (v < ymin) ymin = v;
      if (v > ymax) ymax = v;
    }
    const span = Math.max(xmax - xmin, ymax - ymin, 0.05);
    const pad = 0.45 * span;
    const want = [xmin - pad, xmax + pad, ymin - pad, ymax + pad];
    if (force || !this.bounds) {
      this.bounds = want;
      return;
    }
    const inside = want[0] + pad * 0.5 >= this.bounds[0] && want[1] - pad * 0.5 <= this.bounds[1] &&
      want[2] + pad * 0.5 >= this.bounds[2] && want[3] - pad * 0.5 <= this.bounds[3];
    if (!inside) {
      this.bounds = [
        Math.min(this.bounds[0], want[0]), Math.max(this.bounds[1], want[1]),
        Math.min(this.bounds[2], want[2]), Math.max(this.bounds[3], want[3]),
      ];
    }
  }

  /** World-to-pixel transform with equal scales on both axes (a circle looks round). */
  transform() {
    const [w, h] = this.size;
    const [xmin, xmax, ymin, ymax] = this.bounds || [-1, 1, -1, 1];
    const scale = Math.min(w / (xmax - xmin), h / (ymax - ymin));
    const cx = (xmin + xmax) / 2, cy = (ymin + ymax) / 2;
    return { scale, cx, cy, w, h };
  }

  /** In-plane world (u, v) to pixel (px, py) within the SVG. */
  toPixel(u, v) {
    const { scale, cx, cy, w, h } = this.transform();
    return [w / 2 + (u - cx) * scale, h / 2 - (v - cy) * scale];
  }

  toWorld(px, py) {
    const { scale, cx, cy, w, h } = this.transform();
    return [cx + (px - w / 2) / scale, cy - (py - h / 2) / scale];
  }

  /** Page (client) coordinates of a 3-D world point, for tests driving a real pointer. */
  clientPoint(p) {
    const [a, b] = PLANES[this.plane].axes;
    const [px, py] = this.toPixel(p[a] ?? 0, p[b] ?? 0);
    const r = this.svg.getBoundingClientRect();
    return { x: r.left + px, y: r.top + py };
  }

  /** The out-of-plane coordinate of the current path point nearest (u, v) in the plane. */
  depthAt(u, v) {
    const [a, b] = PLANES[this.plane].axes;
    const c = 3 - a - b;
    const pts = this.current.length ? this.current : this.original;
    if (!pts.length) return this.ee ? this.ee[c] ?? 0 : 0;
    let best = Infinity, depth = 0;
    for (const p of pts) {
      const du = (p[a] ?? 0) - u, dv = (p[b] ?? 0) - v;
      const d2 = du * du + dv * dv;
      if (d2 < best) {
        best = d2;
        depth = p[c] ?? 0;
      }
    }
    return depth;
  }

  eventPixel(e) {
    const r = this.svg.getBoundingClientRect();
    return [e.clientX - r.left, e.clientY - r.top];
  }

  /** The 3-D world point under a pixel: in-plane from the pixel, the out-of-plane coordinate
   * from the nearest point of the current path (so o lies in the path's plane). */
  worldAt(px) {
    const [u, v] = this.toWorld(...px);
    const [a, b] = PLANES[this.plane].axes;
    const o = [0, 0, 0];
    o[a] = u;
    o[b] = v;
    o[3 - a - b] = this.depthAt(u, v);
    return o;
  }

  down(e) {
    if (this.pointer) return; // one gesture at a time (a second finger is ignored)
    if (e.pointerType === 'mouse' && e.button !== 0) return;
    e.preventDefault();
    if (!this.canGesture()) {
      this.onRefused();
      return;
    }
    try {
      this.svg.setPointerCapture(e.pointerId);
    } catch {
      /* synthetic events may not be capturable */
    }
    const px = this.eventPixel(e);
    // Shift (or the Pull toggle) pulls; holding Shift with Pull selected pushes.
    const base = this.mode();
    const mode = e.shiftKey ? (base === 'pull' ? 'push' : 'pull') : base;
    this.shown = null;
    this.pointer = { id: e.pointerId, press: px, at: px, o: this.worldAt(px), d: null, mode };
    this.container.classList.add('dragging', mode);
    this.renderGesture();
  }

  move(e) {
    const p = this.pointer;
    if (!p || e.pointerId !== p.id) return;
    p.at = this.eventPixel(e);
    p.o = this.worldAt(p.at);
    const dx = p.at[0] - p.press[0], dy = p.at[1] - p.press[1];
    const len = Math.hypot(dx, dy);
    if (len >= DRAG_THRESHOLD_PX) {
      // Pixel y grows downwards; world v grows upwards.
      let du = dx / len, dv = -dy / len;
      if (p.mode === 'pull') {
        du = -du;
        dv = -dv;
      }
      const [a, b] = PLANES[this.plane].axes;
      const d = [0, 0, 0];
      d[a] = du;
      d[b] = dv;
      p.d = d;
    }
    this.renderGesture();
    if (p.d) {
      this.sent++;
      this.onGesture({ kind: 'point', o: p.o.slice(), d: p.d.slice() });
    }
  }

  up(e) {
    const p = this.pointer;
    if (!p || e.pointerId !== p.id) return;
    this.pointer = null;
    this.container.classList.remove('dragging', 'push', 'pull');
    this.renderGesture();
    this.onRelease();
  }

  /** Draw a gesture that no pointer holds (typed o and d); null hides it. */
  showGesture(g) {
    this.shown = g;
    this.renderGesture();
  }

  /** Redraw everything (grid, paths, end-effector, gesture) at the current size. */
  render() {
    const [w, h] = this.size;
    this.svg.setAttribute('viewBox', `0 0 ${w} ${h}`);
    this.svg.setAttribute('width', w);
    this.svg.setAttribute('height', h);
    this.renderGrid();
    const [a, b] = PLANES[this.plane].axes;
    const pts = (list) => list.map((p) => this.toPixel(p[a] ?? 0, p[b] ?? 0).map((v) => v.toFixed(1)).join(',')).join(' ');
    this.pOriginal.setAttribute('points', pts(this.original));
    this.pCurrent.setAttribute('points', pts(this.current));
    this.renderEE();
    this.renderGesture();
  }

  renderGrid() {
    const g = this.gGrid;
    while (g.firstChild) g.removeChild(g.firstChild);
    const [w, h] = this.size;
    const [u0, v1] = this.toWorld(0, 0);
    const [u1, v0] = this.toWorld(w, h);
    const step = niceStep(Math.max(u1 - u0, v1 - v0));
    const [la, lb] = PLANES[this.plane].labels;
    for (let u = Math.ceil(u0 / step) * step; u <= u1; u += step) {
      const [px] = this.toPixel(u, 0);
      el('line', { x1: px, y1: 0, x2: px, y2: h, class: Math.abs(u) < step / 1e3 ? 'axis' : '' }, g);
      if (px < w - 60) el('text', { x: px + 3, y: h - 4, class: 'tick' }, g).textContent = fmt(u);
    }
    for (let v = Math.ceil(v0 / step) * step; v <= v1; v += step) {
      const [, py] = this.toPixel(0, v);
      el('line', { x1: 0, y1: py, x2: w, y2: py, class: Math.abs(v) < step / 1e3 ? 'axis' : '' }, g);
      if (py > 28 && py < h - 20) el('text', { x: 3, y: py - 3, class: 'tick' }, g).textContent = fmt(v);
    }
    el('text', { x: w - 14, y: h - 18, class: 'axis-label' }, g).textContent = `${la} (m)`;
    el('text', { x: 8, y: 16, class: 'axis-label' }, g).textContent = `${lb} (m)`;
  }

  renderEE() {
    if (!this.ee) {
      this.cEE.style.display = 'none';
      return;
    }
    const [a, b] = PLANES[this.plane].axes;
    const [px, py] = this.toPixel(this.ee[a] ?? 0, this.ee[b] ?? 0);
    this.cEE.style.display = '';
    this.cEE.setAttribute('cx', px);
    this.cEE.setAttribute('cy', py);
  }

  renderGesture() {
    const p = this.pointer || this.shown;
    if (!p) {
      this.gGesture.style.display = 'none';
      return;
    }
    this.gGesture.style.display = '';
    this.gGesture.setAttribute('class', `gesture ${p.mode}`);
    const [a, b] = PLANES[this.plane].axes;
    const [ox, oy] = this.toPixel(p.o[a], p.o[b]);
    const { scale } = this.transform();
    const r = Math.max(4, (this.radius() || 0.1) * scale);
    this.cField.setAttribute('cx', ox);
    this.cField.setAttribute('cy', oy);
    this.cField.setAttribute('r', r);
    this.cOrigin.setAttribute('cx', ox);
    this.cOrigin.setAttribute('cy', oy);
    if (p.d) {
      this.lArrow.style.display = '';
      this.lArrow.setAttribute('x1', ox);
      this.lArrow.setAttribute('y1', oy);
      this.lArrow.setAttribute('x2', ox + p.d[a] * r);
      this.lArrow.setAttribute('y2', oy - p.d[b] * r);
    } else {
      this.lArrow.style.display = 'none';
    }
  }
}
