// Stage annotation of a recorded run, as pure functions the run viewer calls: segments (each
// stage from its time to the next one's), set from a key at the scrubber's time, boundaries
// dragged between their neighbours, the recorded stages as a starting point, and the arm
// torques' spikes (the paper's annotators' cue for contact).

export interface Segment {
  stage: string;
  /** Seconds since the run started. */
  t: number;
}

/** Merges neighbours with the same stage and sorts; the first segment starts at 0. */
export function normalise(segs: Segment[]): Segment[] {
  const sorted = [...segs].sort((a, b) => a.t - b.t);
  const out: Segment[] = [];
  for (const s of sorted) {
    const last = out[out.length - 1];
    if (last && last.stage === s.stage) continue;
    if (last && s.t - last.t < 1e-6) out[out.length - 1] = { ...s, t: last.t };
    else out.push({ ...s });
  }
  const first = out[0];
  if (first) first.t = 0;
  // Replacing a segment's stage can make it equal its new neighbour.
  return out.filter((s, i) => i === 0 || s.stage !== out[i - 1]!.stage);
}

/** The stage from `t` on becomes `stage`, up to the next boundary after `t`. */
export function setStageAt(segs: Segment[], t: number, stage: string): Segment[] {
  if (segs.length === 0) return [{ stage, t: 0 }];
  const at = Math.max(0, t);
  const exact = segs.findIndex((s) => Math.abs(s.t - at) < 1e-6);
  if (exact >= 0) return normalise(segs.map((s, i) => (i === exact ? { ...s, stage } : s)));
  return normalise([...segs, { stage, t: at }]);
}

/** The stage in force at `t`. */
export function stageAt(segs: Segment[], t: number): string | null {
  let out: string | null = null;
  for (const s of segs) if (s.t <= t + 1e-9) out = s.stage;
  return out;
}

/** Moves boundary `i` (not the first) to `t`, kept `gap` seconds inside its neighbours. */
export function moveBoundary(segs: Segment[], i: number, t: number, duration: number, gap = 1 / 30): Segment[] {
  if (i <= 0 || i >= segs.length) return segs;
  const lo = segs[i - 1]!.t + gap;
  const hi = (i + 1 < segs.length ? segs[i + 1]!.t : duration) - gap;
  if (hi < lo) return segs;
  return segs.map((s, k) => (k === i ? { ...s, t: Math.min(hi, Math.max(lo, t)) } : s));
}

/** The boundary (index ≥ 1) within `tolerance` seconds of `t`, or -1. */
export function boundaryNear(segs: Segment[], t: number, tolerance: number): number {
  let best = -1;
  let dist = tolerance;
  for (let i = 1; i < segs.length; i++) {
    const d = Math.abs(segs[i]!.t - t);
    if (d <= dist) {
      best = i;
      dist = d;
    }
  }
  return best;
}

/** The recorded stages as segments (the first tick of each run of one stage). */
export function fromRecorded(t: number[], stage: (string | null)[]): Segment[] {
  const out: Segment[] = [];
  for (let i = 0; i < t.length; i++) {
    const st = stage[i];
    if (st && out[out.length - 1]?.stage !== st) out.push({ stage: st, t: out.length === 0 ? 0 : t[i]! });
  }
  return out;
}

/** Summed |τ| over the given joints' columns, per row (null where none has a value). */
export function sumAbs(cols: (number | null)[][], rows: number): (number | null)[] {
  const out: (number | null)[] = [];
  for (let i = 0; i < rows; i++) {
    let s = 0;
    let any = false;
    for (const c of cols) {
      const v = c[i];
      if (v !== null && v !== undefined) {
        s += Math.abs(v);
        any = true;
      }
    }
    out.push(any ? s : null);
  }
  return out;
}

/**
 * Times where a torque series jumps: a change from one row to the next larger than `k` times the
 * median change (and than `floor`); of jumps closer than `refractory` seconds only the first (the
 * contact's onset) is kept.
 */
export function torqueSpikes(t: number[], v: (number | null)[], k = 6, floor = 0.5, refractory = 0.3): number[] {
  const d: { t: number; d: number }[] = [];
  for (let i = 1; i < v.length; i++) {
    const a = v[i - 1];
    const b = v[i];
    if (a === null || a === undefined || b === null || b === undefined) continue;
    d.push({ t: t[i]!, d: Math.abs(b - a) });
  }
  if (d.length === 0) return [];
  const sorted = d.map((x) => x.d).sort((a, b) => a - b);
  const median = sorted[Math.floor(sorted.length / 2)]!;
  const threshold = Math.max(k * median, floor);
  const out: number[] = [];
  for (const x of d) {
    if (x.d <= threshold) continue;
    const last = out[out.length - 1];
    if (last === undefined || x.t - last >= refractory) out.push(x.t);
  }
  return out;
}
