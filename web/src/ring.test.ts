import { describe, expect, it } from "vitest";
import { RateMeter, SeriesRing } from "./ring";

describe("SeriesRing", () => {
  it("keeps rows in order before it wraps", () => {
    const r = new SeriesRing(4, 2);
    r.push(1, [10, 20]);
    r.push(2, [11, 21]);
    const [t, a, b] = r.ordered();
    expect(Array.from(t!)).toEqual([1, 2]);
    expect(Array.from(a!)).toEqual([10, 11]);
    expect(Array.from(b!)).toEqual([20, 21]);
    expect(r.lastTime()).toBe(2);
  });

  it("drops the oldest rows once full and stays ordered across the wrap", () => {
    const r = new SeriesRing(3, 1);
    for (let i = 1; i <= 7; i++) r.push(i, [i * 10]);
    expect(r.length).toBe(3);
    const [t, v] = r.ordered();
    expect(Array.from(t!)).toEqual([5, 6, 7]);
    expect(Array.from(v!)).toEqual([50, 60, 70]);
  });

  it("turns missing values into gaps (NaN)", () => {
    const r = new SeriesRing(2, 3);
    r.push(1, [1]);
    const cols = r.ordered();
    expect(cols[1]![0]).toBe(1);
    expect(Number.isNaN(cols[2]![0])).toBe(true);
  });

  it("refuses a capacity below 2", () => {
    expect(() => new SeriesRing(1, 1)).toThrow(/capacity/);
  });

  it("clears", () => {
    const r = new SeriesRing(3, 1);
    r.push(1, [1]);
    r.clear();
    expect(r.length).toBe(0);
    expect(Number.isNaN(r.lastTime())).toBe(true);
  });
});

describe("RateMeter", () => {
  it("counts events per second over its window", () => {
    const m = new RateMeter(1000);
    for (let i = 0; i < 30; i++) m.mark(i * 33);
    expect(m.rate(990)).toBeCloseTo(30, 0);
    expect(m.rate(5000)).toBe(0);
  });
});
