// One Euro filter (Casiez, Roussel & Vogel, CHI 2012): a first-order low-pass whose cutoff
// rises with the speed of the signal, so a hand held still is smoothed hard (little jitter)
// and a moving hand lags little. For each sample at time t (seconds):
//
//   alpha(fc) = 1 / (1 + 1 / (2 pi fc T)),   T = t - t_prev
//   dx_hat    = alpha(d_cutoff) dx + (1 - alpha(d_cutoff)) dx_hat_prev,   dx = (x - x_hat_prev) / T
//   fc        = min_cutoff + beta |dx_hat|
//   x_hat     = alpha(fc) x + (1 - alpha(fc)) x_hat_prev
//
// The parameters used on the coach's joints (metres, seconds): ONE_EURO below.

/** Filter parameters for the webcam joints: cutoffs in Hz, beta in 1/m. */
export const ONE_EURO = Object.freeze({ minCutoff: 1.5, beta: 2.0, dCutoff: 1.0 });

/** Smoothing factor of a first-order low-pass of cutoff fc (Hz) at sample period T (s). */
export function smoothingFactor(fc, T) {
  const tau = 1 / (2 * Math.PI * fc);
  return 1 / (1 + tau / T);
}

/** One Euro filter of a scalar signal. */
export class OneEuroFilter {
  constructor({ minCutoff, beta, dCutoff } = ONE_EURO) {
    if (!(minCutoff > 0 && dCutoff > 0 && beta >= 0)) throw new RangeError('One Euro: cutoffs must be > 0 and beta >= 0');
    this.minCutoff = minCutoff;
    this.beta = beta;
    this.dCutoff = dCutoff;
    this.reset();
  }

  reset() {
    this.x = null;
    this.dx = 0;
    this.t = null;
  }

  /** The filtered value of sample x taken at time t (s); a first sample passes unchanged. */
  filter(x, t) {
    if (this.x === null || !(t > this.t)) {
      // first sample, or a time that does not advance (same frame twice): no new information
      if (this.x === null) {
        this.x = x;
        this.t = t;
      }
      return this.x;
    }
    const T = t - this.t;
    const dx = (x - this.x) / T;
    this.dx += smoothingFactor(this.dCutoff, T) * (dx - this.dx);
    const fc = this.minCutoff + this.beta * Math.abs(this.dx);
    this.x += smoothingFactor(fc, T) * (x - this.x);
    this.t = t;
    return this.x;
  }
}

/** One Euro filters for named 3-D points (each coordinate filtered on its own). */
export class PointsFilter {
  constructor(params = ONE_EURO) {
    this.params = params;
    this.filters = new Map();
  }

  reset() {
    this.filters.clear();
  }

  /** Filter {name: [x, y, z]} sampled at t (s); a name not seen before starts fresh. */
  filter(points, t) {
    const out = {};
    for (const [name, p] of Object.entries(points)) {
      let f = this.filters.get(name);
      if (!f) {
        f = [0, 1, 2].map(() => new OneEuroFilter(this.params));
        this.filters.set(name, f);
      }
      out[name] = p.map((v, k) => f[k].filter(v, t));
    }
    for (const name of [...this.filters.keys()]) if (!(name in points)) this.filters.delete(name);
    return out;
  }
}
