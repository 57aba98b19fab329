// The v1 console protocol as the page speaks it (DESIGN §10): server messages are JSON text frames
// tagged by `type`; camera frames are binary (byte 0 = 1, bytes 1–3 zero, u32 LE frame id at 4,
// f64 LE capture time at 8, then the JPEG). Decoding checks shapes and says what was wrong.

export const STAGES = ["S1", "S2", "S3", "S4", "S5"] as const;
export type Stage = (typeof STAGES)[number];
export type RunState = "idle" | "arming" | "running" | "paused" | "finished" | "releasing";

export interface Hello {
  type: "hello";
  server: { name: string; version: string };
  client_id: number;
  name: string;
  role: "controller" | "viewer";
  robot: string;
  /** The robot is the built-in simulator: a start may choose the door and the episode seed. */
  simulator?: boolean;
  /** The stage estimator beside the policy, if any: the `suggest` and `auto` sources need it. */
  estimator?: string | null;
  model: { path: string; control_hz: number; chunk_size: number; [k: string]: unknown };
  state_names: string[];
  action_names: string[];
  stage_names: string[];
  /** The names of `tick.q` (body joints in slot order). */
  joint_names: string[];
  /** The models the operator may switch to (`select_model`), the running one `current`. */
  models?: ModelEntry[];
  [k: string]: unknown;
}

/** One model on offer: its contract's summary, or why it cannot be used. */
export interface ModelEntry {
  name: string;
  path: string;
  current: boolean;
  error?: string;
  num_stages?: number;
  stage_names?: string[];
  chunk_size?: number;
  history?: number;
  image?: string;
  views?: string[];
  control_hz?: number;
  source?: string | null;
}

/** One line about a model for the start form: stages, chunk, image, source (or its error). */
export function describeModel(m: ModelEntry): string {
  if (m.error) return `cannot be used: ${m.error}`;
  const stages = m.num_stages ? `takes the stage (${m.num_stages}: ${(m.stage_names ?? []).join(" ")})` : "no stage input (a baseline)";
  const views = m.views && m.views.length > 1 ? ` × ${m.views.length} views (${m.views.join(", ")})` : "";
  const history = m.history && m.history > 1 ? ` · history ${m.history}` : "";
  return `${stages} · chunk ${m.chunk_size} · image ${m.image}${views}${history}${m.source ? ` · ${m.source}` : ""}`;
}

export interface RunEnd {
  result: "marked" | "aborted" | "faulted";
  success?: boolean;
  failed_stage?: Stage | null;
  reason?: string;
}

export interface RunStatus {
  id: number;
  state: RunState;
  stage: Stage;
  elapsed_s: number;
  stage_source: string;
  end: RunEnd | null;
  outcome: { success: boolean; failed_stage: Stage | null; note: string; by: string } | null;
  episode_seed: number | null;
  truth: Record<string, unknown> | null;
}

export interface Status {
  type: "status";
  run: RunStatus | null;
  control: { holder: { id: number; name: string } | null; you: boolean };
  viewers: number;
  loop: {
    hz: number;
    ticks: number;
    overruns: number;
    tick_p99_ms: number;
    inference_ms: number;
    starved: number;
    [k: string]: unknown;
  };
  streams: {
    lowstate_age_ms: number | null;
    camera_age_ms: number | null;
    /** The head image the policy gets, [width, height], and the whole received frame. */
    camera_size?: [number, number] | null;
    camera_source_size?: [number, number] | null;
    arm_phase: string;
    arm_weight: number;
    /** The locomotion FSM (`rt/sportmodestate`); null before the first. */
    fsm_id?: number | null;
    fsm_mode?: number | null;
    sport_state_age_ms?: number | null;
    /** Why a run cannot start in this locomotion state (null: walking with arm control). */
    locomotion_refusal?: string | null;
  };
  recorder: { recording: number | null; error: string | null; dropped: number; bytes: number } | null;
  [k: string]: unknown;
}

export interface Tick {
  type: "tick";
  tick: number;
  t: number;
  run: number | null;
  state: RunState;
  stage: Stage | null;
  q: number[];
  action: number[];
  velocity: [number, number, number];
  inference_ms: number;
  lateness_ms: number;
  /** The stage estimator's latest P(S1) … P(S5) in this run (null without one). */
  estimate?: number[] | null;
  /** Where the estimate, followed with hysteresis, says the run is (suggest and auto runs). */
  suggestion?: Stage | null;
}

export interface ServerEvent {
  type: "event";
  kind: string;
  t: number;
  tick: number;
  run: number | null;
  stage: Stage | null;
  previous: Stage | null;
  source: string;
  detail: string;
}

export interface ErrorMessage {
  type: "error";
  message: string;
}

export type ServerMessage = Hello | Status | Tick | ServerEvent | ErrorMessage;

export class ProtocolError extends Error {}

function need(cond: boolean, what: string): void {
  if (!cond) throw new ProtocolError(what);
}

const isNum = (v: unknown): v is number => typeof v === "number" && Number.isFinite(v);
const isNumArray = (v: unknown): v is number[] => Array.isArray(v) && v.every((x) => typeof x === "number");

/** Parses one JSON text frame; throws ProtocolError naming the field that is wrong. */
export function parseServerMessage(text: string): ServerMessage {
  let v: unknown;
  try {
    v = JSON.parse(text);
  } catch (e) {
    throw new ProtocolError(`not JSON: ${(e as Error).message}`);
  }
  need(typeof v === "object" && v !== null && !Array.isArray(v), "expected a JSON object");
  const m = v as Record<string, unknown>;
  switch (m.type) {
    case "tick":
      need(isNum(m.tick), "tick.tick: expected a number");
      need(isNum(m.t), "tick.t: expected a number");
      need(isNumArray(m.q), "tick.q: expected an array of numbers");
      need(isNumArray(m.action), "tick.action: expected an array of numbers");
      need(isNumArray(m.velocity) && (m.velocity as number[]).length === 3, "tick.velocity: expected 3 numbers");
      need(typeof m.state === "string", "tick.state: expected a string");
      return m as unknown as Tick;
    case "status":
      need(typeof m.control === "object" && m.control !== null, "status.control: expected an object");
      need(typeof m.loop === "object" && m.loop !== null, "status.loop: expected an object");
      need(typeof m.streams === "object" && m.streams !== null, "status.streams: expected an object");
      return m as unknown as Status;
    case "event":
      need(typeof m.kind === "string", "event.kind: expected a string");
      need(isNum(m.t), "event.t: expected a number");
      return m as unknown as ServerEvent;
    case "hello":
      need(Array.isArray(m.stage_names), "hello.stage_names: expected an array");
      need(Array.isArray(m.state_names) && Array.isArray(m.action_names), "hello: expected state_names and action_names");
      return m as unknown as Hello;
    case "error":
      need(typeof m.message === "string", "error.message: expected a string");
      return m as unknown as ErrorMessage;
    default:
      throw new ProtocolError(`unknown message type ${JSON.stringify(m.type)}`);
  }
}

export interface CameraFrame {
  frameId: number;
  captureTime: number;
  jpeg: Uint8Array;
}

export const CAMERA_KIND = 1;
export const CAMERA_HEADER = 16;

/** Decodes a binary camera frame; throws ProtocolError for another kind or a short frame. */
export function decodeCamera(buf: ArrayBuffer): CameraFrame {
  need(buf.byteLength >= CAMERA_HEADER + 2, `camera frame: expected at least ${CAMERA_HEADER + 2} bytes, found ${buf.byteLength}`);
  const view = new DataView(buf);
  const kind = view.getUint8(0);
  need(kind === CAMERA_KIND, `binary frame: expected kind ${CAMERA_KIND} (camera JPEG), found ${kind}`);
  const jpeg = new Uint8Array(buf, CAMERA_HEADER);
  need(jpeg[0] === 0xff && jpeg[1] === 0xd8, "camera frame: the payload is not a JPEG (no FF D8)");
  return { frameId: view.getUint32(4, true), captureTime: view.getFloat64(8, true), jpeg };
}

/** Client messages (a subset of fields; the server checks the rest). */
export type ClientMessage =
  | { type: "acquire_control" | "release_control" | "take_control" | "heartbeat" }
  | { type: "next_stage" | "accept_suggestion" | "pause" | "resume" | "abort" | "release" }
  | { type: "prompt_stage"; stage: Stage }
  | {
      type: "start";
      stage_source: string;
      sequence?: Stage[];
      stage?: Stage;
      advance?: "operator" | "oracle";
      /** Simulator only: the episode's seed (default: the next one). */
      episode_seed?: number;
      /** Simulator only: the door (default: the one the server was started with). */
      door?: "latched" | "no_latch";
    }
  | { type: "mark_outcome"; success: boolean; failed_stage: Stage | null; note: string }
  | { type: "select_model"; name: string };

/** Parses "S1, S4 S5" into stages; throws naming the bad entry. */
export function parseSequence(text: string): Stage[] {
  const parts = text.split(/[\s,→>-]+/).filter((p) => p.length > 0);
  need(parts.length > 0, "sequence: expected stages like S1 S4 S5");
  return parts.map((p) => {
    const s = p.toUpperCase();
    need((STAGES as readonly string[]).includes(s), `sequence: ${JSON.stringify(p)} is not a stage (S1…S5)`);
    return s as Stage;
  });
}

/** The locomotion FSM as the health panel shows it: id, mode, and whether a run may start. */
export function describeLocomotion(st: Status["streams"]): string {
  if (st.fsm_id === undefined) return "—";
  const fsm = st.fsm_id === null ? "no rt/sportmodestate" : `FSM ${st.fsm_id} (mode ${st.fsm_mode ?? "?"})`;
  return st.locomotion_refusal ? `${fsm}: NOT READY — ${st.locomotion_refusal}` : `${fsm}: walking, arms accepted`;
}

/** The head image the policy gets, and the received frame when that is wider (wrist cameras). */
export function describeCameraImage(st: Status["streams"]): string {
  const size = st.camera_size;
  if (!size) return "—";
  const source = st.camera_source_size;
  const head = `${size[0]}×${size[1]}`;
  return source && (source[0] !== size[0] || source[1] !== size[1]) ? `${head} of ${source[0]}×${source[1]}` : head;
}

/** The episode part of a `start` from the page's door and seed fields (simulator only). */
export function episodeChoice(door: string, seed: string): { door?: "latched" | "no_latch"; episode_seed?: number } {
  const out: { door?: "latched" | "no_latch"; episode_seed?: number } = {};
  if (door === "latched" || door === "no_latch") out.door = door;
  else need(door === "", `door: expected latched or no_latch, found ${JSON.stringify(door)}`);
  const t = seed.trim();
  if (t !== "") {
    need(/^[0-9]+$/.test(t), `episode seed: expected a whole number ≥ 0 (blank = the next), found ${JSON.stringify(seed)}`);
    out.episode_seed = Number(t);
  }
  return out;
}
