// The live page: the head camera (drawn as frames arrive, with their age), the stage bar (click or
// 1–5 to prompt; with a stage estimator, each stage's estimated probability and the suggestion,
// Enter or N to accept it), run controls (sequence presets, next, pause/resume, release), outcome marking,
// uPlot plots redrawn on animation frames, link health and the event log. A stale connection greys
// the whole page and says so.

import uPlot from "uplot";
import { Connection, LinkState } from "./conn";
import { RateMeter, SeriesRing } from "./ring";
import { CameraFrame, ClientMessage, ModelEntry, STAGES, ServerEvent, ServerMessage, Stage, Tick, describeCameraImage, describeLocomotion, describeModel, episodeChoice, parseSequence } from "./protocol";
import { el } from "./dom";
import { fillWidth, yRange } from "./plot";

const STAGE_TEXT: Record<Stage, string> = {
  S1: "search for the handle",
  S2: "approach the handle",
  S3: "press the handle",
  S4: "push the door",
  S5: "stop, lower arms",
};

/** Seconds of history the plots keep. */
const WINDOW_S = 20;


export class LivePage {
  visible = true;
  private readonly canvas: HTMLCanvasElement;
  private readonly ctx: CanvasRenderingContext2D;
  private readonly cameraInfo: HTMLElement;
  private readonly stageButtons = new Map<Stage, HTMLButtonElement>();
  private readonly stageNote: HTMLElement;
  private readonly stageMeters = new Map<Stage, HTMLElement>();
  private readonly preset: HTMLSelectElement;
  private readonly modelLine: HTMLElement;
  private readonly modelSelect: HTMLSelectElement;
  private readonly modelContract: HTMLElement;
  private models: ModelEntry[] = [];
  private readonly episodeRow: HTMLElement;
  private readonly runLine: HTMLElement;
  private readonly errorLine: HTMLElement;
  private readonly health: HTMLElement;
  private readonly log: HTMLOListElement;
  private readonly outcome: HTMLElement;
  private readonly controls: HTMLElement;
  private readonly pauseButton: HTMLButtonElement;
  private readonly jointSelect: HTMLSelectElement;
  private readonly plots: uPlot[] = [];
  private readonly rings: SeriesRing[] = [];
  private dirty = false;
  private lastPlot = 0;
  private decoding = false;
  private pending: CameraFrame | null = null;
  private lastFrame: CameraFrame | null = null;
  private lastFrameShownAt = 0;
  private framesDropped = 0;
  private readonly fps = new RateMeter(2000);
  private readonly tickRate = new RateMeter(2000);
  private lastTick: Tick | null = null;
  private lastChange: ServerEvent | null = null;
  private statusAt = 0;
  /** Main-thread time spent drawing (camera + plots), ms, and how many draws. */
  drawMs = 0;
  draws = 0;
  framesDrawn = 0;

  constructor(
    private readonly root: HTMLElement,
    private readonly conn: Connection,
    private readonly name: string,
  ) {
    root.innerHTML = "";
    const grid = el("div", { class: "live-grid" });
    root.append(grid);

    // Camera.
    const camBox = el("div", { class: "panel camera" });
    this.canvas = el("canvas", { width: "640", height: "480", id: "camera" });
    const ctx = this.canvas.getContext("2d");
    if (!ctx) throw new Error("no 2D canvas");
    this.ctx = ctx;
    this.cameraInfo = el("div", { class: "camera-info", id: "camera-info" }, "no frame yet");
    camBox.append(this.canvas, this.cameraInfo);

    // Stage bar.
    const stages = el("div", { class: "panel stages" });
    const bar = el("div", { class: "stage-bar", id: "stage-bar" });
    for (const [i, s] of STAGES.entries()) {
      const b = el("button", { class: "stage", "data-stage": s, title: `Prompt ${s} (${i + 1})` });
      const meter = el("span", { class: "stage-p", title: "the estimator's probability" });
      b.append(el("span", { class: "stage-name" }, `${s}`), el("span", { class: "stage-text" }, STAGE_TEXT[s]), el("kbd", {}, `${i + 1}`), meter);
      this.stageMeters.set(s, meter);
      b.addEventListener("click", () => this.command({ type: "prompt_stage", stage: s }));
      this.stageButtons.set(s, b);
      bar.append(b);
    }
    this.stageNote = el("div", { class: "stage-note", id: "stage-note" }, "no run");
    this.modelLine = el("div", { class: "model-line muted", id: "model-line" }, "model: —");
    stages.append(this.modelLine, bar, this.stageNote);

    // Run controls.
    this.controls = el("div", { class: "panel run-panel" });
    this.runLine = el("div", { class: "run-line", id: "run-state" }, "idle");
    const preset = el("select", { id: "preset", title: "Where the stages come from" });
    for (const [v, label] of [
      ["operator", "Operator prompts"],
      ["canonical", "Sequence S1→S2→S3→S4→S5"],
      ["skip", "Skip latch S1→S4→S5"],
      ["custom", "Custom sequence…"],
      ["oracle", "Simulator oracle"],
      ["suggest", "Estimator suggests, Enter accepts"],
      ["auto", "Estimator decides (auto)"],
      ["auto-latched", "Estimator decides along S1→S5 (latched door)"],
      ["auto-free", "Estimator decides along S1→S4→S5 (latch-free)"],
      ["constant", "Constant stage (ablation)"],
      ["random", "Random stages (ablation)"],
    ] as const) {
      preset.append(el("option", { value: v }, label));
    }
    const custom = el("input", { id: "custom-seq", placeholder: "S1 S3 S4 S5", size: "14", hidden: "" });
    const advance = el("select", { id: "advance", title: "What advances a sequence" });
    advance.append(el("option", { value: "operator" }, "advance on Next"), el("option", { value: "oracle" }, "advance on the oracle"));
    this.preset = preset;
    preset.addEventListener("change", () => {
      custom.hidden = preset.value !== "custom";
    });
    // The simulator's episode: which door, which seed (shown only when the robot is simulated).
    this.episodeRow = el("div", { class: "row", id: "episode", hidden: "" });
    const door = el("select", { id: "door", title: "The simulated door of the next run" });
    door.append(
      el("option", { value: "" }, "door: as served"),
      el("option", { value: "latched" }, "door: latched"),
      el("option", { value: "no_latch" }, "door: latch-free"),
    );
    const seed = el("input", { id: "episode-seed", placeholder: "episode seed (blank = next)", size: "22", inputmode: "numeric" });
    this.episodeRow.append(door, seed);
    const start = el("button", { id: "start", class: "primary" }, "Start");
    start.addEventListener("click", () => {
      try {
        const msg = this.startMessage(preset.value, custom.value, advance.value as "operator" | "oracle");
        const episode = this.conn.hello?.simulator ? episodeChoice(door.value, seed.value) : {};
        this.command(msg.type === "start" ? { ...msg, ...episode } : msg);
      } catch (e) {
        this.error((e as Error).message);
      }
    });
    const next = el("button", { id: "next", title: "Next stage (N)" }, "Next ");
    next.append(el("kbd", {}, "N"));
    next.addEventListener("click", () => this.command({ type: "next_stage" }));
    this.pauseButton = el("button", { id: "pause", title: "Pause / resume (Space)" }, "Pause ");
    this.pauseButton.append(el("kbd", {}, "Space"));
    this.pauseButton.addEventListener("click", () => this.togglePause());
    const release = el("button", { id: "release", title: "Ramp the arm weight down and hand the arms back" }, "Release arms");
    release.addEventListener("click", () => this.command({ type: "release" }));
    const take = el("button", { id: "take" }, "Take control");
    take.addEventListener("click", () => this.conn.send({ type: this.conn.status?.control.holder ? "take_control" : "acquire_control" }));
    const give = el("button", { id: "give" }, "Release control");
    give.addEventListener("click", () => this.conn.send({ type: "release_control" }));
    this.errorLine = el("div", { class: "error", id: "live-error", role: "alert" });
    // The policy, from the models the server offers; switched only while no run is in progress.
    this.modelSelect = el("select", { id: "model", title: "The policy (switch while no run is in progress)" });
    this.modelSelect.addEventListener("change", () => this.command({ type: "select_model", name: this.modelSelect.value }));
    this.modelContract = el("div", { class: "model-contract muted", id: "model-contract" });
    const row0 = el("div", { class: "row model-row" });
    row0.append(el("label", { for: "model", class: "muted" }, "policy"), this.modelSelect);
    const row1 = el("div", { class: "row" });
    row1.append(preset, custom, advance, start);
    const row2 = el("div", { class: "row" });
    row2.append(next, this.pauseButton, release, take, give);

    // Outcome marking (shown when a run has finished).
    this.outcome = el("div", { class: "outcome", id: "outcome", hidden: "" });
    const failedAt = el("select", { id: "failed-stage" });
    for (const s of STAGES) failedAt.append(el("option", { value: s }, `failed at ${s}`));
    const note = el("input", { id: "outcome-note", placeholder: "note", size: "24" });
    const ok = el("button", { id: "mark-success", class: "ok" }, "Success");
    ok.addEventListener("click", () => this.command({ type: "mark_outcome", success: true, failed_stage: null, note: note.value }));
    const bad = el("button", { id: "mark-failed", class: "bad" }, "Failed");
    bad.addEventListener("click", () =>
      this.command({ type: "mark_outcome", success: false, failed_stage: failedAt.value as Stage, note: note.value }),
    );
    this.outcome.append(el("span", {}, "Outcome: "), ok, failedAt, bad, note);
    const keys = el("div", { class: "keys muted" });
    keys.innerHTML =
      "Keys: <kbd>1</kbd>–<kbd>5</kbd> prompt stage · <kbd>N</kbd> next (accept, in a suggest run) · <kbd>Enter</kbd> accept the suggestion · <kbd>Space</kbd> pause/resume · <kbd>Esc</kbd> abort (any page)";
    this.controls.append(this.runLine, row0, this.modelContract, row1, this.episodeRow, row2, this.outcome, this.errorLine, keys);

    // Plots.
    const plotBox = el("div", { class: "panel plots" });
    this.jointSelect = el("select", { id: "joint" });
    this.jointSelect.addEventListener("change", () => this.rings[0]?.clear());
    const jointRow = el("div", { class: "row" });
    jointRow.append(el("span", {}, "Joint: "), this.jointSelect);
    plotBox.append(jointRow);
    const mk = (title: string, series: { label: string; stroke: string }[]) => {
      const holder = el("div", { class: "plot" });
      plotBox.append(holder);
      const ring = new SeriesRing(WINDOW_S * 30, series.length);
      const u = new uPlot(
        {
          title,
          width: 460,
          height: 150,
          scales: { x: { time: false }, y: { range: yRange } },
          legend: { live: false },
          series: [{ label: "t (s)" }, ...series.map((s) => ({ ...s, width: 1.5, spanGaps: false }))],
          axes: [{ stroke: "#aab" }, { stroke: "#aab", size: 50 }],
        },
        [[], ...series.map(() => [])],
        holder,
      );
      fillWidth(u, holder, 150);
      this.plots.push(u);
      this.rings.push(ring);
    };
    mk("Joint target vs measured (rad)", [
      { label: "target", stroke: "#f0b429" },
      { label: "measured", stroke: "#4fc3f7" },
    ]);
    mk("Velocity command (as sent)", [
      { label: "vx m/s", stroke: "#81c784" },
      { label: "vy m/s", stroke: "#ba68c8" },
      { label: "yaw rad/s", stroke: "#ff8a65" },
    ]);
    mk("Timing (ms)", [
      { label: "inference", stroke: "#4db6ac" },
      { label: "tick lateness", stroke: "#e57373" },
    ]);

    // Health and events.
    const side = el("div", { class: "panel side" });
    this.health = el("dl", { class: "health", id: "health" });
    this.log = el("ol", { class: "log", id: "events", reversed: "" });
    side.append(el("h3", {}, "Link health"), this.health, el("h3", {}, "Events"), this.log);

    grid.append(camBox, stages, this.controls, plotBox, side);
    this.render();
    const loop = () => {
      this.frame();
      requestAnimationFrame(loop);
    };
    requestAnimationFrame(loop);
  }

  private startMessage(preset: string, custom: string, advance: "operator" | "oracle"): ClientMessage {
    switch (preset) {
      case "canonical":
        return { type: "start", stage_source: "sequence", sequence: ["S1", "S2", "S3", "S4", "S5"], advance };
      case "skip":
        return { type: "start", stage_source: "sequence", sequence: ["S1", "S4", "S5"], advance };
      case "custom":
        return { type: "start", stage_source: "sequence", sequence: parseSequence(custom), advance };
      case "oracle":
        return { type: "start", stage_source: "oracle" };
      case "suggest":
      case "auto":
        return { type: "start", stage_source: preset };
      case "auto-latched":
        return { type: "start", stage_source: "auto", sequence: ["S1", "S2", "S3", "S4", "S5"] };
      case "auto-free":
        return { type: "start", stage_source: "auto", sequence: ["S1", "S4", "S5"] };
      case "constant":
        return { type: "start", stage_source: "constant", stage: this.lastTick?.stage ?? "S1" };
      case "random":
        return { type: "start", stage_source: "random" };
      default:
        return { type: "start", stage_source: "operator" };
    }
  }

  private command(msg: ClientMessage): void {
    if (!this.conn.send(msg)) this.error(`not connected: ${msg.type} not sent`);
  }

  private togglePause(): void {
    const state = this.conn.status?.run?.state;
    this.command({ type: state === "paused" ? "resume" : "pause" });
  }

  private error(text: string): void {
    this.errorLine.textContent = text;
    this.errorLine.dataset.at = String(Date.now());
  }

  key(e: KeyboardEvent): void {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const n = Number(e.key);
    if (Number.isInteger(n) && n >= 1 && n <= 5) {
      e.preventDefault();
      this.command({ type: "prompt_stage", stage: STAGES[n - 1]! });
    } else if (e.key === "Enter" && this.suggesting()) {
      e.preventDefault();
      this.command({ type: "accept_suggestion" });
    } else if (e.key === "n" || e.key === "N") {
      e.preventDefault();
      this.command({ type: this.suggesting() ? "accept_suggestion" : "next_stage" });
    } else if (e.key === " ") {
      e.preventDefault();
      this.togglePause();
    }
  }

  /** Whether the run is a `suggest` run (Enter and N accept its suggestion). */
  private suggesting(): boolean {
    return this.conn.status?.run?.stage_source === "suggest";
  }

  link(s: LinkState): void {
    this.root.classList.toggle("stale", s !== "live");
    this.root.dataset.link = s;
  }

  message(m: ServerMessage): void {
    switch (m.type) {
      case "hello": {
        const stages = Number(m.model.num_stages ?? 0);
        const file = m.model.path.split("/").pop() ?? m.model.path;
        this.modelLine.textContent =
          stages > 0
            ? `model: ${file} · takes the stage (${stages} stages) · chunk ${m.model.chunk_size}`
            : `model: ${file} · a baseline without a stage input: prompts change the run's stage label, not what the policy does`;
        this.modelLine.classList.toggle("no-stage", stages === 0);
        this.models = m.models ?? [];
        this.modelSelect.innerHTML = "";
        for (const e of this.models) {
          const o = el("option", { value: e.name }, e.error ? `${e.name} (cannot be used)` : e.name);
          if (e.error) o.disabled = true;
          this.modelSelect.append(o);
        }
        const current = this.models.find((e) => e.current);
        if (current) this.modelSelect.value = current.name;
        this.modelContract.textContent = current ? describeModel(current) : "";
        this.episodeRow.hidden = m.simulator !== true;
        for (const o of this.preset.querySelectorAll<HTMLOptionElement>('option[value^="suggest"], option[value^="auto"]')) {
          o.disabled = !m.estimator;
          o.title = m.estimator ? `stage estimator: ${m.estimator}` : "this console has no stage estimator (serve --estimator FILE)";
        }
        this.jointSelect.innerHTML = "";
        const joints = m.action_names.filter((a) => !a.startsWith("base_"));
        for (const a of joints) this.jointSelect.append(el("option", { value: a }, a));
        if (joints.includes("left_elbow")) this.jointSelect.value = "left_elbow";
        for (const r of this.rings) r.clear();
        break;
      }
      case "tick":
        this.tick(m);
        break;
      case "status":
        this.statusAt = performance.now();
        this.render();
        break;
      case "event":
        this.event(m);
        break;
      case "error": {
        this.error(m.message);
        // A refused switch leaves the running model selected.
        const current = this.models.find((e) => e.current);
        if (current) this.modelSelect.value = current.name;
        break;
      }
    }
  }

  private tick(t: Tick): void {
    this.tickRate.mark(performance.now());
    this.lastTick = t;
    const hello = this.conn.hello;
    const joint = this.jointSelect.value;
    const ai = hello ? hello.action_names.indexOf(joint) : -1;
    const qi = hello ? hello.joint_names.indexOf(joint) : -1;
    this.rings[0]!.push(t.t, [ai >= 0 && t.action.length > ai ? t.action[ai]! : NaN, qi >= 0 ? t.q[qi]! : NaN]);
    this.rings[1]!.push(t.t, t.velocity);
    this.rings[2]!.push(t.t, [t.inference_ms, t.lateness_ms]);
    this.dirty = true;
    // The stage bar follows ticks (30 Hz) so a prompt shows on the next tick.
    for (const [i, s] of STAGES.entries()) {
      const b = this.stageButtons.get(s)!;
      b.classList.toggle("current", s === t.stage);
      // The suggestion stands out only while it differs from the stage (it is what Enter takes).
      b.classList.toggle("suggested", t.suggestion === s && s !== t.stage);
      const p = t.estimate?.[i];
      this.stageMeters.get(s)!.style.width = p === undefined ? "0" : `${Math.round(100 * p)}%`;
    }
    this.root.dataset.stage = t.stage ?? "";
  }

  private event(e: ServerEvent): void {
    if (e.kind === "stage_change") this.lastChange = e;
    if (e.kind === "run_started") this.lastChange = null;
    const li = el("li", { class: `ev ${e.kind}` });
    const stage = e.previous ? `${e.previous}→${e.stage}` : (e.stage ?? "");
    li.textContent = `${e.t.toFixed(1)} s  ${e.kind}  ${stage}  ${e.source}${e.detail ? ` — ${e.detail}` : ""}`;
    this.log.prepend(li);
    while (this.log.children.length > 100) this.log.lastElementChild?.remove();
    this.render();
  }

  camera(f: CameraFrame): void {
    this.fps.mark(performance.now());
    if (this.lastFrame && f.frameId > this.lastFrame.frameId + 1) this.framesDropped += f.frameId - this.lastFrame.frameId - 1;
    this.lastFrame = f;
    // Latest wins: decode one at a time (off the main thread), keep only the newest waiting.
    if (this.decoding) {
      this.pending = f;
      return;
    }
    this.decode(f);
  }

  private decode(f: CameraFrame): void {
    this.decoding = true;
    createImageBitmap(new Blob([f.jpeg as BlobPart], { type: "image/jpeg" }))
      .then((bmp) => {
        const t0 = performance.now();
        this.ctx.drawImage(bmp, 0, 0, this.canvas.width, this.canvas.height);
        bmp.close();
        this.drawMs += performance.now() - t0;
        this.framesDrawn++;
        this.lastFrameShownAt = performance.now();
        this.canvas.dataset.frame = String(f.frameId);
      })
      .catch(() => undefined)
      .finally(() => {
        this.decoding = false;
        const p = this.pending;
        this.pending = null;
        if (p) this.decode(p);
      });
  }

  /** One animation frame: redraw dirty plots and the frame-age label. */
  private frame(): void {
    if (!this.visible) return;
    const t0 = performance.now();
    // Plots at 10 Hz: a human reads trends, not 30 Hz flicker, and every redraw is canvas work.
    if (this.dirty && t0 - this.lastPlot >= 100) {
      this.dirty = false;
      this.lastPlot = t0;
      for (const [i, u] of this.plots.entries()) {
        // uPlot draws gaps for null, not NaN (NaN would poison the scale's range).
        const cols = this.rings[i]!.ordered().map((c, k) => (k === 0 ? c : Array.from(c, (v) => (Number.isNaN(v) ? null : v))));
        u.setData(cols as unknown as uPlot.AlignedData);
      }
      this.draws++;
    }
    const f = this.lastFrame;
    if (f) {
      const age = Date.now() / 1000 - f.captureTime;
      this.cameraInfo.textContent = `frame ${f.frameId} · ${(age * 1000).toFixed(0)} ms old · ${this.fps.rate(t0).toFixed(1)} fps · ${this.framesDropped} skipped`;
      this.cameraInfo.classList.toggle("old", age > 0.5 || t0 - this.lastFrameShownAt > 500);
    }
    this.drawMs += performance.now() - t0;
  }

  private render(): void {
    const s = this.conn.status;
    const run = s?.run ?? null;
    const you = s?.control.you ?? false;
    const active = run && ["arming", "running", "paused"].includes(run.state);
    this.root.dataset.run = run?.state ?? "idle";
    const since = (performance.now() - this.statusAt) / 1000;
    this.runLine.textContent = run
      ? `${run.state.toUpperCase()} · ${run.stage} · ${(run.elapsed_s + (active ? since : 0)).toFixed(1)} s · run #${run.id} · ${run.stage_source}` +
        (run.end ? ` · ${run.end.result}${run.end.reason ? `: ${run.end.reason}` : ""}` : "")
      : "IDLE · no run";
    this.runLine.className = `run-line ${run?.state ?? "idle"}`;
    if (this.lastChange && run) {
      const c = this.lastChange;
      this.stageNote.textContent = `${c.previous ?? "—"} → ${c.stage} by ${c.source} at ${c.t.toFixed(1)} s`;
    } else {
      this.stageNote.textContent = run ? `${run.stage} (initial)` : "no run";
    }
    for (const b of this.controls.querySelectorAll<HTMLButtonElement>("#next, #pause")) b.disabled = !you || !active;
    (this.controls.querySelector("#start") as HTMLButtonElement).disabled = !you || !!active;
    this.modelSelect.disabled = !you || !!active || this.models.length < 2;
    (this.controls.querySelector("#release") as HTMLButtonElement).disabled = !you || run?.state !== "finished";
    for (const b of this.stageButtons.values()) {
      b.disabled = !you || !active;
      b.title = you ? b.title : "take control to prompt";
    }
    this.pauseButton.firstChild!.textContent = run?.state === "paused" ? "Resume " : "Pause ";
    (this.controls.querySelector("#give") as HTMLButtonElement).hidden = !you;
    (this.controls.querySelector("#take") as HTMLButtonElement).textContent = s?.control.holder && !you ? `Take control from ${s.control.holder.name}` : "Take control";
    (this.controls.querySelector("#take") as HTMLButtonElement).hidden = you;
    this.outcome.hidden = !(run && run.state === "finished" && you);
    if (run?.outcome) this.outcome.dataset.marked = run.outcome.success ? "success" : `failed at ${run.outcome.failed_stage ?? "?"}`;
    if (!s) return;
    const fmt = (v: number | null | undefined, unit: string) => (v === null || v === undefined ? "—" : `${v.toFixed(1)} ${unit}`);
    const rows: [string, string][] = [
      ["robot state age", fmt(s.streams.lowstate_age_ms, "ms")],
      ["camera age (server)", fmt(s.streams.camera_age_ms, "ms")],
      ["camera image", describeCameraImage(s.streams)],
      ["ticks here", `${this.tickRate.rate(performance.now()).toFixed(1)} Hz (loop ${s.loop.hz} Hz)`],
      ["tick work p99", fmt(s.loop.tick_p99_ms, "ms")],
      ["overruns / starved", `${s.loop.overruns} / ${s.loop.starved}`],
      ["inference", fmt(s.loop.inference_ms, "ms")],
      ["stage estimator", this.conn.hello?.estimator ? `${fmt(s.loop.estimator_ms as number | undefined, "ms")} · ${s.loop.estimator_errors ?? 0} failed` : "none"],
      ["arms", `${s.streams.arm_phase} (weight ${s.streams.arm_weight.toFixed(2)})`],
      ["locomotion", describeLocomotion(s.streams)],
      ["frames skipped here", String(this.framesDropped)],
      ["recorder", s.recorder ? (s.recorder.error ? `FAULT: ${s.recorder.error}` : s.recorder.recording ? `recording run #${s.recorder.recording}` : "idle") : "off"],
    ];
    this.health.innerHTML = "";
    for (const [k, v] of rows) this.health.append(el("dt", {}, k), el("dd", {}, v));
  }

  /** Main-thread budget numbers for the browser test. */
  perf(): { drawMs: number; draws: number; framesDrawn: number } {
    return { drawMs: this.drawMs, draws: this.draws, framesDrawn: this.framesDrawn };
  }

  operator(): string {
    return this.name;
  }
}

