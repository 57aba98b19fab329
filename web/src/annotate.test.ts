import { describe, expect, it } from "vitest";
import { boundaryNear, fromRecorded, moveBoundary, normalise, setStageAt, stageAt, sumAbs, torqueSpikes } from "./annotate";

describe("stage segments", () => {
  const base = [
    { stage: "S1", t: 0 },
    { stage: "S2", t: 2 },
    { stage: "S4", t: 5 },
  ];

  it("a key at the scrubber's time starts that stage there, up to the next boundary", () => {
    expect(setStageAt(base, 3, "S3")).toEqual([
      { stage: "S1", t: 0 },
      { stage: "S2", t: 2 },
      { stage: "S3", t: 3 },
      { stage: "S4", t: 5 },
    ]);
    expect(stageAt(setStageAt(base, 3, "S3"), 4.9)).toBe("S3");
    expect(stageAt(setStageAt(base, 3, "S3"), 5)).toBe("S4");
  });

  it("a key on a boundary relabels that segment, and equal neighbours merge", () => {
    expect(setStageAt(base, 2, "S1")).toEqual([
      { stage: "S1", t: 0 },
      { stage: "S4", t: 5 },
    ]);
    expect(setStageAt(base, 0, "S2")).toEqual([
      { stage: "S2", t: 0 },
      { stage: "S4", t: 5 },
    ]);
    expect(setStageAt(base, 6, "S4")).toEqual(base);
    expect(setStageAt([], 3, "S2")).toEqual([{ stage: "S2", t: 0 }]);
  });

  it("a dragged boundary stays between its neighbours and the first never moves", () => {
    expect(moveBoundary(base, 1, 3, 10)[1]!.t).toBe(3);
    expect(moveBoundary(base, 1, 9, 10)[1]!.t).toBeCloseTo(5 - 1 / 30);
    expect(moveBoundary(base, 1, -1, 10)[1]!.t).toBeCloseTo(1 / 30);
    expect(moveBoundary(base, 2, 20, 10)[2]!.t).toBeCloseTo(10 - 1 / 30);
    expect(moveBoundary(base, 0, 3, 10)).toBe(base);
    expect(boundaryNear(base, 2.1, 0.2)).toBe(1);
    expect(boundaryNear(base, 0.05, 0.2)).toBe(-1);
    expect(boundaryNear(base, 3.5, 0.2)).toBe(-1);
  });

  it("the recorded stages become segments at their first tick; unsorted input is normalised", () => {
    expect(fromRecorded([0.03, 0.07, 0.1, 0.13], ["S1", "S1", "S4", "S4"])).toEqual([
      { stage: "S1", t: 0 },
      { stage: "S4", t: 0.1 },
    ]);
    expect(fromRecorded([0, 1], [null, null])).toEqual([]);
    expect(normalise([{ stage: "S2", t: 3 }, { stage: "S1", t: 0.2 }, { stage: "S2", t: 4 }])).toEqual([
      { stage: "S1", t: 0 },
      { stage: "S2", t: 3 },
    ]);
  });
});

describe("torque spikes", () => {
  it("finds the jumps well above the usual change, one per contact", () => {
    const t = Array.from({ length: 100 }, (_, i) => i / 30);
    const v = t.map((x, i) => 2 + 0.01 * Math.sin(i) + (x >= 1 ? 3 : 0) + (i === 60 || i === 61 ? 4 : 0));
    const s = torqueSpikes(t, v);
    expect(s.length).toBe(2);
    expect(s[0]).toBeCloseTo(1, 5);
    expect(s[1]).toBeCloseTo(60 / 30, 5);
  });

  it("a flat or noisy-but-small series has none", () => {
    const t = Array.from({ length: 50 }, (_, i) => i / 30);
    expect(torqueSpikes(t, t.map(() => 1))).toEqual([]);
    expect(torqueSpikes(t, t.map((_, i) => 1 + 0.05 * (i % 2)))).toEqual([]);
    expect(torqueSpikes([], [])).toEqual([]);
  });

  it("sums |τ| over joints, skipping rows where none has a value", () => {
    expect(sumAbs([[1, -2, null], [-3, null, null]], 3)).toEqual([4, 2, null]);
  });
});
