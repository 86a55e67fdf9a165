// Fixed-size ring buffers whose window is always one contiguous typed-array view.
//
// Every sample is written twice, at i and i + capacity, into a buffer of 2 * capacity, so
// the last `length` samples are buf.subarray(head - length, head) with no copy. Memory is
// allocated once: an hour of a 50 Hz stream costs exactly as much as ten seconds of it.

export class RingSeries {
  /** @param {number} capacity samples kept; @param {number} columns values per sample */
  constructor(capacity, columns) {
    this.capacity = capacity;
    this.columns = columns;
    this.buffers = Array.from({ length: columns }, () => new Float64Array(2 * capacity));
    this.head = 0; // next write index in [0, capacity)
    this.length = 0;
    this.total = 0; // samples ever pushed (for tests and stats)
  }

  clear() {
    this.head = 0;
    this.length = 0;
  }

  /** @param {ArrayLike<number>} values one value per column (non-finite becomes NaN) */
  push(values) {
    const { head, capacity } = this;
    for (let c = 0; c < this.columns; c++) {
      const raw = values[c];
      const v = Number.isFinite(raw) ? raw : NaN;
      const b = this.buffers[c];
      b[head] = v;
      b[head + capacity] = v;
    }
    this.head = (head + 1) % capacity;
    if (this.length < capacity) this.length++;
    this.total++;
  }

  /** Contiguous views (oldest first) of every column: uPlot's data layout, zero copy. */
  views() {
    const end = this.head + this.capacity;
    const start = end - this.length;
    return this.buffers.map((b) => b.subarray(start, end));
  }
}
