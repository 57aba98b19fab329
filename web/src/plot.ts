// What the pages' uPlot charts share: a width that follows their panel (uPlot draws at a fixed
// pixel size), and a y range that stays readable for constant data (all zeros would read 0–100).

import uPlot from "uplot";

/** Keeps `u` as wide as `holder`, now and whenever the panel's width changes. */
export function fillWidth(u: uPlot, holder: HTMLElement, height: number): ResizeObserver {
  const fit = (): void => {
    const w = Math.floor(holder.clientWidth);
    if (w > 0 && w !== u.width) u.setSize({ width: w, height });
  };
  const ro = new ResizeObserver(fit);
  ro.observe(holder);
  fit();
  return ro;
}

/** uPlot's padded range, but ±1 around constant data and [-1, 1] without any. */
export function yRange(_u: uPlot, min: number | null, max: number | null): uPlot.Range.MinMax {
  if (min === null || max === null || !Number.isFinite(min) || !Number.isFinite(max)) return [-1, 1];
  if (max - min < 1e-9) return [min - 1, max + 1];
  return uPlot.rangeNum(min, max, 0.1, true);
}
