// The runs page: the list with filters (model, outcome, date, tag), and the run viewer — a
// timeline with stage bands and events, a scrubber that keeps the camera frame and the plot
// cursors on the same time, the metrics, outcome/notes/tags editing, the MCAP download, and
// stage annotation: an editable stage band under the timeline (keys 1–5 start a stage at the
// scrubber's time, band edges drag), the arm torques and their spikes as the cue, saved beside
// the recording with PUT /api/runs/{id}/stages.
// Deep links: #/runs/<id>?t=<seconds>.

import uPlot from "uplot";
import { RunSummary, Series, StagesAnswer, deleteJson, getJson, hasEstimates, patchJson, putJson } from "./api";
import { Segment, boundaryNear, fromRecorded, moveBoundary, normalise, setStageAt, sumAbs, torqueSpikes } from "./annotate";
import { STAGES } from "./protocol";
import { fillWidth, yRange } from "./plot";
import { el, fmt } from "./dom";

const STAGE_COLOURS: Record<string, string> = { S1: "#5c6bc0", S2: "#26a69a", S3: "#ffa726", S4: "#ef5350", S5: "#8d6e63" };



export function stageLadder(s: RunSummary): string {
  if (!s.metrics) return "";
  return STAGES.map((st, i) => {
    const r = s.metrics!.stages[i];
    return r?.entered ? `${st}${r.succeeded ? "✓" : "✗"}` : "";
  })
    .filter((x) => x)
    .join(" ");
}

export class RunsPage {
  private plots: uPlot[] = [];
  private frameBusy = false;
  private frameWanted: number | null = null;
  /** Listeners of the run shown (keys), removed when another page is shown. */
  private listeners: AbortController | null = null;

  constructor(private readonly root: HTMLElement) {}

  async show(id: number | null, query: URLSearchParams): Promise<void> {
    for (const p of this.plots) p.destroy();
    this.plots = [];
    this.listeners?.abort();
    this.listeners = null;
    this.root.innerHTML = "";
    try {
      if (id === null || Number.isNaN(id)) await this.list();
      else await this.viewer(id, Number(query.get("t") ?? "0"));
    } catch (e) {
      this.root.append(el("p", { class: "error", role: "alert" }, (e as Error).message));
    }
  }

  private async list(): Promise<void> {
    const form = el("form", { class: "filters", id: "run-filters" });
    const fields: [string, string][] = [
      ["model", "model"],
      ["outcome", "outcome"],
      ["since", "since (2026-12-13)"],
      ["until", "until"],
      ["tag", "tag"],
    ];
    const saved = new URLSearchParams(sessionStorage.getItem("stageact.filters") ?? "");
    for (const [k, ph] of fields) {
      if (k === "outcome") {
        const sel = el("select", { name: k });
        for (const o of ["", "success", "failed", "aborted", "faulted", "interrupted", "unmarked"]) sel.append(el("option", { value: o }, o || "any outcome"));
        sel.value = saved.get(k) ?? "";
        form.append(sel);
      } else {
        const inp = el("input", { name: k, placeholder: ph, size: "14" });
        inp.value = saved.get(k) ?? "";
        form.append(inp);
      }
    }
    form.append(el("button", { type: "submit" }, "Filter"));
    const table = el("table", { class: "runs", id: "runs-table" });
    this.root.append(el("h2", {}, "Runs"), form, table);
    const load = async () => {
      const q = new URLSearchParams();
      for (const [k, v] of new FormData(form).entries()) if (typeof v === "string" && v.trim()) q.set(k, v.trim());
      sessionStorage.setItem("stageact.filters", q.toString());
      const runs = await getJson<RunSummary[]>(`/api/runs?${q}`);
      table.innerHTML = "";
      const head = el("tr");
      for (const h of ["id", "started", "model", "source", "result", "time (s)", "stages", "status", "tags"]) head.append(el("th", {}, h));
      table.append(head);
      for (const r of runs) {
        const tr = el("tr", { class: `run ${r.result ?? ""}`, "data-id": String(r.id) });
        const cells = [
          String(r.id),
          r.started_at.replace("T", " ").slice(0, 19),
          r.model?.name ?? "",
          r.stage_source ?? "",
          r.result ?? "",
          fmt(r.duration_s),
          stageLadder(r),
          r.status ?? "",
          (r.tags ?? []).join(", "),
        ];
        for (const c of cells) tr.append(el("td", {}, c));
        tr.addEventListener("click", () => (location.hash = `#/runs/${r.id}`));
        table.append(tr);
      }
      if (runs.length === 0) table.append(el("tr", {}, "no runs match"));
    };
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      void load();
    });
    await load();
  }

  private async viewer(id: number, t0: number): Promise<void> {
    const [s, series, stages] = await Promise.all([
      getJson<RunSummary>(`/api/runs/${id}`),
      getJson<Series>(`/api/runs/${id}/series?width=1500`),
      getJson<StagesAnswer>(`/api/runs/${id}/stages`),
    ]);
    const duration = Math.max(s.duration_s ?? 0, series.t[series.t.length - 1] ?? 0, 0.1);
    const head = el("div", { class: "viewer-head" });
    const result = s.outcome ? (s.outcome.success ? "success" : `failed at ${s.outcome.failed_stage ?? "?"}`) : s.end?.result ?? s.status;
    head.append(
      el("a", { href: "#/runs" }, "← runs"),
      el("h2", {}, `Run #${s.id} · ${result}`),
      el("span", { class: "muted" }, `${s.started_at} · ${s.model.name} (${s.model.sha256.slice(0, 12)}) · ${s.stage_source} · ${fmt(s.duration_s)} s${s.episode_seed !== null ? ` · seed ${s.episode_seed}` : ""} · ${s.status}`),
      el("a", { href: `/api/runs/${id}/mcap`, download: `stageact-run-${id}.mcap`, id: "download" }, "Download MCAP"),
    );
    this.root.append(head);
    if (s.recording.error) this.root.append(el("p", { class: "error" }, `Recording: ${s.recording.error}`));
    if (s.recording.recovered) this.root.append(el("p", { class: "muted" }, `Recovery: ${s.recording.recovered}`));

    const grid = el("div", { class: "viewer-grid" });
    const img = el("img", { id: "run-frame", width: "640", height: "480", alt: "camera frame" });
    const frameInfo = el("div", { class: "camera-info", id: "frame-info" }, "");
    const left = el("div", { class: "panel" });
    left.append(img, frameInfo);

    // Timeline: stage bands and events on the run's time axis, and the scrubber under it.
    // With stage estimates, a band under the stages shows them (each column stacks P(S1)…P(S5)
    // in the stages' colours), so an operator sees where the estimate and the run disagreed.
    const timeline = el("canvas", { id: "timeline", width: "900", height: hasEstimates(series) ? "96" : "60" });
    timeline.classList.toggle("with-estimate", hasEstimates(series));
    const scrub = el("input", { id: "scrub", type: "range", min: "0", max: String(duration), step: "any", value: String(t0) });
    const timeLabel = el("span", { id: "scrub-time" }, "");
    const tl = el("div", { class: "panel timeline" });
    const tlRow = el("div", { class: "row" });
    tlRow.append(scrub, timeLabel);
    tl.append(timeline, tlRow);
    this.drawTimeline(timeline, series, duration);
    const ann = this.annotator(id, series, stages, duration, () => Number(scrub.value));
    tl.append(ann.box);

    // Plots: velocity, one joint's target vs measured, timing; cursors follow the scrubber.
    const plotBox = el("div", { class: "panel plots" });
    const joint = Object.keys(series.action).includes("left_elbow") ? "left_elbow" : (Object.keys(series.action)[0] ?? "");
    const mk = (title: string, data: (number | null)[][], labels: [string, string][]) => {
      const holder = el("div", { class: "plot" });
      plotBox.append(holder);
      const u = new uPlot(
        {
          title,
          width: 560,
          height: 150,
          scales: { x: { time: false, min: 0, max: duration }, y: { range: yRange } },
          series: [{ label: "t (s)" }, ...labels.map(([label, stroke]) => ({ label, stroke, width: 1.5 }))],
          axes: [{ stroke: "#aab" }, { stroke: "#aab", size: 50 }],
          cursor: { drag: { x: false, y: false } },
        },
        [series.t, ...data] as uPlot.AlignedData,
        holder,
      );
      fillWidth(u, holder, 150);
      this.plots.push(u);
    };
    mk("Velocity command (as sent)", [series.velocity.vx, series.velocity.vy, series.velocity.yaw_rate], [
      ["vx", "#81c784"],
      ["vy", "#ba68c8"],
      ["yaw", "#ff8a65"],
    ]);
    mk(`${joint}: target vs measured`, [series.action[joint] ?? [], series.q[joint] ?? series.model_state[joint] ?? []], [
      ["target", "#f0b429"],
      ["measured", "#4fc3f7"],
    ]);
    if (Object.keys(series.tau ?? {}).length) {
      mk("Arm torque Σ|τ_est| (N·m); spikes on the annotation band", [ann.left, ann.right], [
        ["left arm", "#4fc3f7"],
        ["right arm", "#f06292"],
      ]);
    }
    mk("Timing (ms)", [series.inference_ms, series.lateness_ms], [
      ["inference", "#4db6ac"],
      ["lateness", "#e57373"],
    ]);

    const right = el("div", { class: "panel" });
    right.append(this.metrics(s), this.editor(s));
    grid.append(left, right);
    this.root.append(tl, grid, plotBox);

    const seek = (t: number) => {
      timeLabel.textContent = `${t.toFixed(2)} s`;
      const stage = this.stageAt(series, t);
      timeLabel.dataset.stage = stage ?? "";
      for (const u of this.plots) {
        const left = u.valToPos(t, "x");
        u.setCursor({ left, top: 10 });
      }
      this.drawTimeline(timeline, series, duration, t);
      ann.draw(t);
      this.loadFrame(id, t, img, frameInfo);
      history.replaceState(null, "", `#/runs/${id}?t=${t.toFixed(2)}`);
    };
    scrub.addEventListener("input", () => seek(Number(scrub.value)));
    ann.onSeek((t) => {
      scrub.value = String(t);
      seek(t);
    });
    timeline.addEventListener("click", (e) => {
      const r = timeline.getBoundingClientRect();
      const t = ((e.clientX - r.left) / r.width) * duration;
      scrub.value = String(t);
      seek(t);
    });
    seek(t0);
  }

  /**
   * The annotation band: the working segments (the saved annotation, else the recorded stages),
   * edited with keys 1–5 at the scrubber's time and by dragging band edges; the arm torques'
   * spikes as ticks under it; Save / Revert / From recorded / Delete.
   */
  private annotator(id: number, series: Series, answer: StagesAnswer, duration: number, now: () => number) {
    const recorded = normalise(answer.recorded.map((s) => ({ stage: s.stage, t: s.t })));
    const fromSaved = () => (answer.annotation ? normalise(answer.annotation.segments.map((s) => ({ stage: s.stage, t: s.t }))) : null);
    let segs: Segment[] = fromSaved() ?? (recorded.length ? recorded : fromRecorded(series.t, series.stage));
    let dirty = false;
    const canvas = el("canvas", { id: "annotation", width: "900", height: "48" });
    const status = el("span", { class: "muted", id: "annotation-status" });
    const buttons = el("div", { class: "row annotation-tools" });
    const button = (label: string, id: string, run: () => void) => {
      const b = el("button", { type: "button", id }, label);
      b.addEventListener("click", run);
      buttons.append(b);
      return b;
    };
    const box = el("div", { class: "annotation" });
    box.append(
      el("div", { class: "muted annotation-help" }, "Stage annotation — keys 1–5 start that stage at the cursor; drag an edge to move it. Ticks under the band: arm torque spikes."),
      canvas,
      buttons,
    );
    const arms = Object.entries(series.tau ?? {});
    const left = sumAbs(arms.filter(([k]) => k.startsWith("left")).map(([, v]) => v), series.t.length);
    const right = sumAbs(arms.filter(([k]) => k.startsWith("right")).map(([, v]) => v), series.t.length);
    const spikes = arms.length ? [...torqueSpikes(series.t, left), ...torqueSpikes(series.t, right)].sort((a, b) => a - b) : [];
    let cursor = now();
    const say = () => {
      status.textContent = dirty
        ? "unsaved changes"
        : answer.annotation
          ? `saved ${answer.annotation.saved_at.replace("T", " ").slice(0, 19)} by ${answer.annotation.by}`
          : "not annotated (showing the recorded stages)";
      canvas.dataset.segments = segs.map((s) => `${s.stage}@${s.t.toFixed(3)}`).join(" ");
      canvas.dataset.spikes = String(spikes.length);
    };
    const x = (t: number) => (t / duration) * canvas.width;
    const draw = (t?: number) => {
      if (t !== undefined) cursor = t;
      const ctx = canvas.getContext("2d");
      if (!ctx) return;
      ctx.fillStyle = "#1b1f2a";
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      segs.forEach((s, i) => {
        const t1 = segs[i + 1]?.t ?? duration;
        ctx.fillStyle = STAGE_COLOURS[s.stage] ?? "#333";
        ctx.fillRect(x(s.t), 4, Math.max(1, x(t1) - x(s.t)), 26);
        if (x(t1) - x(s.t) > 22) {
          ctx.fillStyle = "#fff";
          ctx.font = "12px sans-serif";
          ctx.fillText(s.stage, x(s.t) + 4, 22);
        }
        if (i > 0) {
          ctx.fillStyle = "#fff";
          ctx.fillRect(x(s.t) - 1, 2, 3, 30);
        }
      });
      ctx.fillStyle = "#ffb74d";
      for (const sp of spikes) ctx.fillRect(x(sp) - 1, 34, 2, 12);
      ctx.fillStyle = "#ffeb3b";
      ctx.fillRect(x(cursor) - 1, 0, 2, canvas.height);
      say();
    };
    const changed = (next: Segment[]) => {
      segs = next;
      dirty = true;
      draw();
    };
    button("Save annotation", "annotation-save", () => {
      putJson<{ annotation: NonNullable<StagesAnswer["annotation"]> }>(`/api/runs/${id}/stages`, { segments: segs })
        .then((r) => {
          answer.annotation = r.annotation;
          segs = normalise(r.annotation.segments.map((s) => ({ stage: s.stage, t: s.t })));
          dirty = false;
          draw();
        })
        .catch((e: Error) => (status.textContent = e.message));
    });
    button("Revert", "annotation-revert", () => {
      segs = fromSaved() ?? recorded;
      dirty = false;
      draw();
    });
    button("From recorded", "annotation-recorded", () => changed(recorded));
    button("Delete annotation", "annotation-delete", () => {
      deleteJson(`/api/runs/${id}/stages`)
        .then(() => {
          answer.annotation = null;
          segs = recorded;
          dirty = false;
          draw();
        })
        .catch((e: Error) => (status.textContent = e.message));
    });
    buttons.append(status);

    // Keys 1–5 set the stage from the scrubber's time on (not while typing in a field).
    this.listeners = new AbortController();
    document.addEventListener(
      "keydown",
      (e) => {
        const tgt = e.target as HTMLElement | null;
        const typing = tgt && (tgt.tagName === "TEXTAREA" || tgt.tagName === "SELECT" || (tgt instanceof HTMLInputElement && tgt.type !== "range"));
        if (typing || e.ctrlKey || e.metaKey || e.altKey || !/^[1-5]$/.test(e.key)) return;
        e.preventDefault();
        changed(setStageAt(segs, now(), `S${e.key}`));
      },
      { signal: this.listeners.signal },
    );
    // Dragging an edge moves it; a click elsewhere seeks.
    let seekTo: (t: number) => void = () => {};
    let dragging = -1;
    const timeOf = (ev: MouseEvent) => {
      const r = canvas.getBoundingClientRect();
      return Math.min(duration, Math.max(0, ((ev.clientX - r.left) / r.width) * duration));
    };
    const tolerance = () => (8 / Math.max(1, canvas.getBoundingClientRect().width)) * duration;
    canvas.addEventListener("mousedown", (ev) => {
      dragging = boundaryNear(segs, timeOf(ev), tolerance());
      if (dragging < 0) seekTo(timeOf(ev));
    });
    canvas.addEventListener("mousemove", (ev) => {
      canvas.style.cursor = dragging >= 0 || boundaryNear(segs, timeOf(ev), tolerance()) >= 0 ? "ew-resize" : "pointer";
      if (dragging >= 0) changed(moveBoundary(segs, dragging, timeOf(ev), duration));
    });
    window.addEventListener("mouseup", () => (dragging = -1), { signal: this.listeners.signal });
    draw();
    return { box, draw, left, right, onSeek: (f: (t: number) => void) => (seekTo = f) };
  }

  private stageAt(series: Series, t: number): string | null {
    let lo = 0;
    let hi = series.t.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if ((series.t[mid] ?? 0) <= t) lo = mid;
      else hi = mid - 1;
    }
    return series.stage[lo] ?? null;
  }

  /** Latest wins: one frame request in flight, the newest wanted time next. */
  private loadFrame(id: number, t: number, img: HTMLImageElement, info: HTMLElement): void {
    if (this.frameBusy) {
      this.frameWanted = t;
      return;
    }
    this.frameBusy = true;
    fetch(`/api/runs/${id}/frame?t=${t.toFixed(3)}`)
      .then(async (r) => {
        if (!r.ok) throw new Error(`frame: ${r.status}`);
        const at = r.headers.get("x-frame-time") ?? "?";
        const blob = await r.blob();
        const old = img.src;
        img.src = URL.createObjectURL(blob);
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
        img.dataset.t = at;
        info.textContent = `frame at ${at} s`;
      })
      .catch((e: Error) => (info.textContent = e.message))
      .finally(() => {
        this.frameBusy = false;
        const w = this.frameWanted;
        this.frameWanted = null;
        if (w !== null) this.loadFrame(id, w, img, info);
      });
  }

  private drawTimeline(c: HTMLCanvasElement, series: Series, duration: number, cursor?: number): void {
    const ctx = c.getContext("2d");
    if (!ctx) return;
    const w = c.width;
    const x = (t: number) => (t / duration) * w;
    ctx.fillStyle = "#1b1f2a";
    ctx.fillRect(0, 0, w, c.height);
    // Stage bands from the ticks' stage column.
    let start = 0;
    for (let i = 1; i <= series.t.length; i++) {
      const st = series.stage[start];
      if (i === series.t.length || series.stage[i] !== st) {
        const t0 = series.t[start] ?? 0;
        const t1 = series.t[i] ?? duration;
        ctx.fillStyle = STAGE_COLOURS[st ?? ""] ?? "#333";
        ctx.fillRect(x(t0), 8, Math.max(1, x(t1) - x(t0)), 28);
        if (st && x(t1) - x(t0) > 22) {
          ctx.fillStyle = "#fff";
          ctx.font = "12px sans-serif";
          ctx.fillText(st, x(t0) + 4, 27);
        }
        start = i;
      }
    }
    let eventsAt = 38;
    if (hasEstimates(series) && series.estimate) {
      const top = 40;
      const h = 30;
      for (let i = 0; i < series.t.length; i++) {
        const x0 = x(series.t[i] ?? 0);
        const x1 = i + 1 < series.t.length ? x(series.t[i + 1] ?? duration) : x0 + 1;
        let y = top + h;
        for (const st of ["S1", "S2", "S3", "S4", "S5"]) {
          const p = series.estimate[st]?.[i];
          if (p === null || p === undefined) continue;
          ctx.fillStyle = STAGE_COLOURS[st] ?? "#333";
          ctx.fillRect(x0, y - p * h, Math.max(1, x1 - x0), p * h);
          y -= p * h;
        }
      }
      ctx.fillStyle = "#aab";
      ctx.font = "10px sans-serif";
      ctx.fillText("estimate", 4, top + 10);
      eventsAt = top + h + 4;
    }
    // Events as ticks below the bands.
    for (const e of series.events) {
      ctx.fillStyle = e.kind === "abort" || e.kind === "fault" ? "#ff5252" : e.kind === "stage_change" ? "#fff" : "#90a4ae";
      ctx.fillRect(x(e.t) - 1, eventsAt, 2, 18);
    }
    if (cursor !== undefined) {
      ctx.fillStyle = "#ffeb3b";
      ctx.fillRect(x(cursor) - 1, 0, 2, c.height);
    }
    c.title = series.events.map((e) => `${e.t.toFixed(1)} s ${e.kind} ${e.stage ?? ""} ${e.source} ${e.detail}`).join("\n");
  }

  private metrics(s: RunSummary): HTMLElement {
    const box = el("div", { class: "metrics", id: "run-metrics" });
    box.append(el("h3", {}, "Metrics"));
    const m = s.metrics;
    if (!m) {
      box.append(el("p", { class: "muted" }, "no metrics (the recording could not be read back)"));
      return box;
    }
    const dl = el("dl", { class: "health" });
    const rows: [string, string][] = [
      ["success", m.success === null ? "unmarked" : m.success ? "yes" : "no"],
      ["completion time", m.completion_s === null ? "—" : `${fmt(m.completion_s)} s`],
      ["E_upper", fmt(m.e_upper, 3)],
      ["E_root", fmt(m.e_root, 3)],
      ["inference p50 / p99 / max", `${fmt(m.inference_ms.p50)} / ${fmt(m.inference_ms.p99)} / ${fmt(m.inference_ms.max)} ms`],
      ["tick lateness p50 / p99 / max", `${fmt(m.lateness_ms.p50, 2)} / ${fmt(m.lateness_ms.p99, 2)} / ${fmt(m.lateness_ms.max, 2)} ms`],
      ["running ticks", String(m.ticks)],
      ["camera frames (gaps)", `${m.frames} (${m.frames_dropped})`],
    ];
    for (const [k, v] of rows) dl.append(el("dt", {}, k), el("dd", {}, v));
    const ladder = el("table", { class: "ladder" });
    const h = el("tr");
    const r = el("tr");
    STAGES.forEach((st, i) => {
      h.append(el("th", {}, st));
      const res = m.stages[i];
      r.append(el("td", { class: res?.entered ? (res.succeeded ? "ok" : "bad") : "muted" }, res?.entered ? (res.succeeded ? "✓" : "✗") : "—"));
    });
    ladder.append(h, r);
    box.append(dl, ladder);
    return box;
  }

  private editor(s: RunSummary): HTMLElement {
    const form = el("form", { class: "editor", id: "run-edit" });
    const success = el("select", { name: "success" });
    for (const [v, label] of [
      ["", "outcome: keep"],
      ["true", "success"],
      ["false", "failed"],
    ]) {
      success.append(el("option", { value: v! }, label!));
    }
    const failed = el("select", { name: "failed_stage" });
    failed.append(el("option", { value: "" }, "failed stage: —"));
    for (const st of STAGES) failed.append(el("option", { value: st }, st));
    const note = el("input", { name: "note", placeholder: "outcome note", size: "20" });
    const notes = el("textarea", { name: "notes", rows: "3", cols: "40", placeholder: "notes" });
    notes.value = s.notes;
    const tags = el("input", { name: "tags", placeholder: "tags, comma separated", size: "30" });
    tags.value = s.tags.join(", ");
    const save = el("button", { type: "submit" }, "Save");
    const msg = el("span", { class: "muted", id: "edit-status" });
    form.append(el("h3", {}, "Outcome, notes, tags"), success, failed, note, notes, tags, save, msg);
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      const edit: Record<string, unknown> = {
        notes: notes.value,
        tags: tags.value
          .split(",")
          .map((t) => t.trim())
          .filter((t) => t),
      };
      if (success.value) edit.outcome = { success: success.value === "true", failed_stage: failed.value || null, note: note.value };
      patchJson<RunSummary>(`/api/runs/${s.id}`, edit)
        .then(() => (msg.textContent = "saved"))
        .catch((err: Error) => (msg.textContent = err.message));
    });
    return form;
  }
}
