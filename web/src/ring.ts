// Fixed-capacity ring buffers of time series for the live plots: preallocated columns, O(1)
// push, and an ordered copy into reused arrays for uPlot (no allocation per frame).

export class SeriesRing {
  readonly capacity: number;
  readonly columns: number;
  private readonly data: Float64Array[];
  private head = 0;
  private count = 0;
  private readonly out: Float64Array[];

  /** `columns` series besides time (column 0 is t). */
  constructor(capacity: number, columns: number) {
    if (!Number.isInteger(capacity) || capacity < 2) throw new RangeError(`capacity: expected an integer ≥ 2, found ${capacity}`);
    if (!Number.isInteger(columns) || columns < 1) throw new RangeError(`columns: expected an integer ≥ 1, found ${columns}`);
    this.capacity = capacity;
    this.columns = columns;
    this.data = Array.from({ length: columns + 1 }, () => new Float64Array(capacity));
    this.out = Array.from({ length: columns + 1 }, () => new Float64Array(capacity));
  }

  get length(): number {
    return this.count;
  }

  /** Appends one row: time then `columns` values (missing values become NaN → gaps). */
  push(t: number, values: ArrayLike<number>): void {
    const i = this.head;
    this.data[0]![i] = t;
    for (let c = 0; c < this.columns; c++) {
      const v = values[c];
      this.data[c + 1]![i] = v === undefined ? NaN : v;
    }
    this.head = (i + 1) % this.capacity;
    if (this.count < this.capacity) this.count++;
  }

  clear(): void {
    this.head = 0;
    this.count = 0;
  }

  /** The rows oldest first, as views of reused arrays (valid until the next call). */
  ordered(): Float64Array[] {
    const n = this.count;
    const start = (this.head - n + this.capacity) % this.capacity;
    for (let c = 0; c <= this.columns; c++) {
      const src = this.data[c]!;
      const dst = this.out[c]!;
      const first = Math.min(n, this.capacity - start);
      dst.set(src.subarray(start, start + first), 0);
      if (first < n) dst.set(src.subarray(0, n - first), first);
    }
    return this.out.map((a) => a.subarray(0, n));
  }

  /** The newest row's time, or NaN when empty. */
  lastTime(): number {
    if (this.count === 0) return NaN;
    return this.data[0]![(this.head - 1 + this.capacity) % this.capacity]!;
  }
}

/** A rate meter over a sliding window of event times (ms). */
export class RateMeter {
  private readonly times: number[] = [];
  constructor(private readonly windowMs: number) {}
  mark(nowMs: number): void {
    this.times.push(nowMs);
    this.trim(nowMs);
  }
  rate(nowMs: number): number {
    this.trim(nowMs);
    return (this.times.length * 1000) / this.windowMs;
  }
  private trim(nowMs: number): void {
    while (this.times.length > 0 && this.times[0]! < nowMs - this.windowMs) this.times.shift();
  }
}
