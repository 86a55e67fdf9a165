// What the webcam adds to the path view (an SVG layer on top of it, not catching the
// pointer): the field o and d the service applies (telemetry gesture_o / gesture_d, for a
// skeleton's hand), the coach's wrists mapped to the robot frame (preview), and the
// calibration targets.

import { PLANES } from '../pathview.js';

const SVG_NS = 'http://www.w3.org/2000/svg';

function el(name, attrs, parent) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

export class PathOverlay {
  /** @param {import('../pathview.js').PathView} pathView */
  constructor(pathView) {
    this.view = pathView;
    this.g = el('g', { class: 'pose-overlay', 'data-testid': 'pose-overlay', 'pointer-events': 'none' }, pathView.svg);
    this.gTargets = el('g', { class: 'cal-targets' }, this.g);
    this.gWrists = el('g', { class: 'wrists' }, this.g);
    this.gField = el('g', { class: 'skeleton-field' }, this.g);
    this.cField = el('circle', { class: 'field', r: 0 }, this.gField);
    this.lArrow = el('line', { class: 'arrow', 'marker-end': 'url(#arrowhead)' }, this.gField);
    this.cOrigin = el('circle', { class: 'origin', r: 5 }, this.gField);
    this.wrists = {};
    for (const side of ['left', 'right']) this.wrists[side] = el('circle', { class: `wrist ${side}`, r: 5 }, this.gWrists);
    this.gField.style.display = 'none';
  }

  px(p) {
    const [a, b] = PLANES[this.view.plane].axes;
    return this.view.toPixel(p[a] ?? 0, p[b] ?? 0);
  }

  /** The applied field (o, d) of a skeleton hand, or none (hand null / no gesture). */
  drawField(o, d, hand, radius) {
    if (!o || !d || !(hand === 'left' || hand === 'right')) {
      this.gField.style.display = 'none';
      return;
    }
    this.view.svg.appendChild(this.g); // stay on top of what the view redraws
    this.gField.style.display = '';
    this.gField.setAttribute('class', `skeleton-field gesture ${hand === 'left' ? 'pull' : 'push'}`);
    const [ox, oy] = this.px(o);
    const [a, b] = PLANES[this.view.plane].axes;
    const r = Math.max(4, (radius || 0.1) * this.view.transform().scale);
    for (const c of [this.cField, this.cOrigin]) {
      c.setAttribute('cx', ox);
      c.setAttribute('cy', oy);
    }
    this.cField.setAttribute('r', r);
    this.lArrow.setAttribute('x1', ox);
    this.lArrow.setAttribute('y1', oy);
    this.lArrow.setAttribute('x2', ox + (d[a] ?? 0) * r);
    this.lArrow.setAttribute('y2', oy - (d[b] ?? 0) * r);
  }

  /** The coach's wrists in the robot frame ({left?, right?}), the active one marked. */
  drawWrists(wrists, active) {
    for (const side of ['left', 'right']) {
      const c = this.wrists[side];
      const p = wrists && wrists[side];
      if (!p) {
        c.style.display = 'none';
        continue;
      }
      const [x, y] = this.px(p);
      c.style.display = '';
      c.setAttribute('cx', x);
      c.setAttribute('cy', y);
      c.setAttribute('class', `wrist ${side}${side === active ? ' active' : ''}`);
    }
  }

  /** Calibration targets (robot frame), the current one highlighted, taken ones ticked. */
  drawTargets(targets, current) {
    const g = this.gTargets;
    while (g.firstChild) g.removeChild(g.firstChild);
    (targets || []).forEach((p, i) => {
      const [x, y] = this.px(p);
      const cls = i < current ? 'taken' : i === current ? 'current' : 'next';
      el('circle', { cx: x, cy: y, r: i === current ? 11 : 8, class: `target ${cls}`, 'data-index': i }, g);
      el('text', { x: x + 12, y: y - 8, class: `target-label ${cls}` }, g).textContent = String(i + 1);
    });
  }
}
