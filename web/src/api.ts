// REST helpers for the review pages (the page's HttpOnly cookie carries the token; the
// operator's name goes as x-client-name, so an edit says who made it).

function headers(): Record<string, string> {
  const h: Record<string, string> = { "content-type": "application/json" };
  const name = localStorage.getItem("stageact.name") ?? "";
  // A header value must be printable ASCII; another name is left out (the server says "rest").
  if (/^[\x20-\x7e]{1,64}$/.test(name)) h["x-client-name"] = name;
  return h;
}

export async function getJson<T>(path: string): Promise<T> {
  const r = await fetch(path, { headers: headers() });
  const body = (await r.json()) as unknown;
  if (!r.ok) throw new Error(`${path}: ${(body as { error?: string }).error ?? r.status}`);
  return body as T;
}

export async function patchJson<T>(path: string, value: unknown): Promise<T> {
  const r = await fetch(path, { method: "PATCH", headers: headers(), body: JSON.stringify(value) });
  const body = (await r.json()) as unknown;
  if (!r.ok) throw new Error(`${path}: ${(body as { error?: string }).error ?? r.status}`);
  return body as T;
}

export async function putJson<T>(path: string, value: unknown): Promise<T> {
  const r = await fetch(path, { method: "PUT", headers: headers(), body: JSON.stringify(value) });
  const body = (await r.json()) as unknown;
  if (!r.ok) throw new Error(`${path}: ${(body as { error?: string }).error ?? r.status}`);
  return body as T;
}

export async function deleteJson<T>(path: string): Promise<T> {
  const r = await fetch(path, { method: "DELETE", headers: headers() });
  const body = (await r.json()) as unknown;
  if (!r.ok) throw new Error(`${path}: ${(body as { error?: string }).error ?? r.status}`);
  return body as T;
}

/** `GET /api/runs/{id}/stages`: the operator's annotation (null if none) and the recorded stages. */
export interface StagesAnswer {
  annotation: { format: number; saved_at: string; by: string; segments: { stage: string; t: number; tick: number }[] } | null;
  recorded: { stage: string; t: number; tick: number }[];
}

export interface StageResult {
  entered: boolean;
  succeeded: boolean;
}

export interface Percentiles {
  p50: number;
  p99: number;
  max: number;
}

export interface RunMetrics {
  success: boolean | null;
  completion_s: number | null;
  stages: StageResult[];
  e_upper: number | null;
  e_root: number | null;
  inference_ms: Percentiles;
  lateness_ms: Percentiles;
  ticks: number;
  frames: number;
  frames_dropped: number;
}

export interface RunSummary {
  id: number;
  status: string;
  started_at: string;
  ended_at: string | null;
  duration_s: number | null;
  model: { name: string; path: string; sha256: string };
  robot: string;
  stage_source: string;
  sequence: string[] | null;
  episode_seed: number | null;
  end: { result: string; reason?: string; success?: boolean; failed_stage?: string | null } | null;
  outcome: { success: boolean; failed_stage: string | null; note: string; by: string } | null;
  truth: Record<string, unknown> | null;
  events?: { kind: string; t: number; stage: string | null; previous: string | null; source: string; detail: string }[];
  metrics: RunMetrics | null;
  tags: string[];
  notes: string;
  result?: string;
  recording: { bytes: number; error: string | null; recovered: string | null; messages: Record<string, number> };
}

export interface Series {
  ticks: number;
  t: number[];
  stage: (string | null)[];
  state: (string | null)[];
  lateness_ms: number[];
  inference_ms: number[];
  velocity: { vx: number[]; vy: number[]; yaw_rate: number[] };
  q: Record<string, (number | null)[]>;
  /** The arm joints' estimated torque (N·m), per joint. */
  tau?: Record<string, (number | null)[]>;
  model_state: Record<string, (number | null)[]>;
  action: Record<string, (number | null)[]>;
  events: { kind: string; t: number; stage: string | null; source: string; detail: string }[];
  frames: number[];
  /** The stage estimator's probability of each stage per row (null where it did not run). */
  estimate?: Record<string, (number | null)[]>;
  /** The suggestion per row (suggest and auto runs). */
  suggestion?: (string | null)[];
}

/** Whether a run's series holds stage estimates (the viewer then draws their band). */
export function hasEstimates(s: Series): boolean {
  return Object.values(s.estimate ?? {}).some((col) => col.some((p) => p !== null));
}
