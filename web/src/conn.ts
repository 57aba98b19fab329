// The WebSocket to the console: reconnects with backoff and says so, marks itself stale when
// nothing arrives for a while (never shown as live then), heartbeats while this page holds
// control, and sends abort on every path it has (the socket and REST), so abort always goes out.

import { CameraFrame, ClientMessage, Hello, ServerMessage, Status, decodeCamera, parseServerMessage } from "./protocol";

export type LinkState = "connecting" | "live" | "stale" | "reconnecting";

export interface Handlers {
  message(m: ServerMessage): void;
  camera(f: CameraFrame): void;
  link(state: LinkState, detail: string): void;
}

/** Nothing for this long (status comes at 5 Hz) means the link is stale. */
export const STALE_MS = 1500;

export function operatorName(): string {
  const fromUrl = new URLSearchParams(location.search).get("name");
  if (fromUrl) {
    localStorage.setItem("stageact.name", fromUrl);
    return fromUrl;
  }
  let n = localStorage.getItem("stageact.name");
  if (!n) {
    n = `operator-${Math.floor(Math.random() * 9000 + 1000)}`;
    localStorage.setItem("stageact.name", n);
  }
  return n;
}

/**
 * POSTs a client message over REST (the fallback path). The page's HttpOnly cookie carries the
 * token: the server took it out of the URL when the page was opened with `?token=`.
 */
export async function postCommand(msg: ClientMessage, name: string): Promise<{ ok: boolean; error?: string }> {
  const headers: Record<string, string> = { "content-type": "application/json", "x-client-name": name };
  const r = await fetch("/api/commands", { method: "POST", headers, body: JSON.stringify(msg) });
  return (await r.json()) as { ok: boolean; error?: string };
}

export class Connection {
  private ws: WebSocket | null = null;
  private attempt = 0;
  private lastMessage = 0;
  private retryTimer: number | undefined;
  private staleTimer: number | undefined;
  private heartbeatTimer: number | undefined;
  private state: LinkState = "connecting";
  hello: Hello | null = null;
  status: Status | null = null;
  /** Per-message main-thread time, for the page's own budget (ms, summed). */
  handlerMs = 0;
  messages = 0;

  constructor(
    private readonly name: string,
    private readonly handlers: Handlers,
  ) {}

  start(): void {
    this.open();
    this.staleTimer = window.setInterval(() => this.checkStale(), 250);
    this.heartbeatTimer = window.setInterval(() => {
      if (this.status?.control.you) this.send({ type: "heartbeat" });
    }, 250);
  }

  get link(): LinkState {
    return this.state;
  }

  private setLink(s: LinkState, detail: string): void {
    this.state = s;
    this.handlers.link(s, detail);
  }

  private open(): void {
    const q = new URLSearchParams({ name: this.name });
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${proto}://${location.host}/ws?${q}`);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.setLink(this.attempt === 0 ? "connecting" : "reconnecting", `attempt ${this.attempt + 1}`);
    ws.onopen = () => {
      this.attempt = 0;
      this.lastMessage = performance.now();
    };
    ws.onmessage = (ev: MessageEvent) => {
      const t0 = performance.now();
      this.lastMessage = t0;
      if (this.state !== "live") this.setLink("live", "");
      try {
        if (typeof ev.data === "string") {
          const m = parseServerMessage(ev.data);
          if (m.type === "hello") this.hello = m;
          if (m.type === "status") this.status = m;
          this.handlers.message(m);
        } else {
          this.handlers.camera(decodeCamera(ev.data as ArrayBuffer));
        }
      } catch (e) {
        console.warn("stageact: dropped a message:", (e as Error).message);
      }
      this.handlerMs += performance.now() - t0;
      this.messages++;
    };
    ws.onclose = () => {
      this.ws = null;
      this.status = null;
      const delay = Math.min(8000, 500 * 2 ** this.attempt);
      this.attempt++;
      this.setLink("reconnecting", `connection lost; retrying in ${(delay / 1000).toFixed(1)} s (attempt ${this.attempt})`);
      window.clearTimeout(this.retryTimer);
      this.retryTimer = window.setTimeout(() => this.open(), delay);
    };
  }

  private checkStale(): void {
    if (this.state === "live" && performance.now() - this.lastMessage > STALE_MS) {
      this.setLink("stale", `nothing from the server for ${((performance.now() - this.lastMessage) / 1000).toFixed(1)} s`);
    }
  }

  /** Sends over the socket; false when it is not open. */
  send(msg: ClientMessage): boolean {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(JSON.stringify(msg));
      return true;
    }
    return false;
  }

  /** Abort on both paths: the socket (fast) and REST (works when the socket is down). */
  abort(): void {
    this.send({ type: "abort" });
    void postCommand({ type: "abort" }, this.name).catch(() => undefined);
  }
}
