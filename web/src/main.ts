// The page shell: one connection, the header (link state, who holds control, viewers, the abort
// control that is on every page), the hash router between Live, Runs and Evaluation, and the
// keyboard (Esc aborts from any page; the live page adds 1–5, N, Space).

import "uplot/dist/uPlot.min.css";
import "./style.css";
import { Connection, LinkState, operatorName } from "./conn";
import { EvalPage } from "./eval";
import { LivePage } from "./live";
import { RunsPage } from "./runs";

const $ = <T extends HTMLElement>(sel: string): T => {
  const el = document.querySelector<T>(sel);
  if (!el) throw new Error(`missing ${sel}`);
  return el;
};

const name = operatorName();
let live: LivePage;
const conn = new Connection(name, {
  message: (m) => {
    live.message(m);
    if (m.type === "status") header();
  },
  camera: (f) => live.camera(f),
  link: (s: LinkState, detail: string) => {
    const el = $("#link");
    el.className = `link ${s}`;
    el.textContent = s === "live" ? "live" : s === "stale" ? `STALE — ${detail}` : s === "reconnecting" ? `reconnecting — ${detail}` : "connecting…";
    live.link(s);
  },
});
live = new LivePage($("#page-live"), conn, name);
const runs = new RunsPage($("#page-runs"));
const evaluation = new EvalPage($("#page-eval"));

function header(): void {
  const s = conn.status;
  const c = $("#control");
  if (!s) {
    c.textContent = "control: —";
    return;
  }
  const holder = s.control.holder;
  c.textContent = s.control.you ? `you (${name}) hold control` : holder ? `control: ${holder.name}` : "control: nobody";
  c.classList.toggle("you", s.control.you);
  $("#viewers").textContent = `${s.viewers} watching`;
}

$("#abort").addEventListener("click", () => conn.abort());

function route(): void {
  const hash = location.hash || "#/live";
  const [, page = "live", id] = hash.split(/[/?]/);
  for (const p of ["live", "runs", "eval"]) {
    $(`#page-${p}`).hidden = p !== page;
    document.querySelector(`nav a[data-page="${p}"]`)?.classList.toggle("active", p === page);
  }
  if (page === "runs") void runs.show(id ? Number(id) : null, new URLSearchParams(hash.split("?")[1] ?? ""));
  if (page === "eval") void evaluation.show();
  live.visible = page === "live";
}

window.addEventListener("hashchange", route);
document.addEventListener("keydown", (e) => {
  const target = e.target as HTMLElement | null;
  const typing = target && (target.tagName === "INPUT" || target.tagName === "TEXTAREA" || target.tagName === "SELECT");
  if (e.key === "Escape") {
    e.preventDefault();
    conn.abort();
    return;
  }
  if (!typing && live.visible) live.key(e);
});

conn.start();
route();
(window as unknown as { stageact: unknown }).stageact = { conn, live };
