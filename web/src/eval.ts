// The evaluation page: the paper's Table I (SR, time, E_upper, E_root) and Table II (per-stage
// n/m) over a selection of runs, grouped by model or stage source, with the Markdown to paste.

import { RunSummary, getJson } from "./api";
import { STAGES } from "./protocol";
import { el, fmt } from "./dom";

interface TableOneRow {
  label: string;
  runs: number;
  unmarked: number;
  successes: number;
  success_rate: number | null;
  completion_s: number | null;
  e_upper: number | null;
  e_root: number | null;
}

interface Tables {
  runs: number[];
  table_one: { rows: TableOneRow[] };
  table_two: { rows: { label: string; stages: { succeeded: number; attempts: number }[] }[] };
  markdown: string;
}



export class EvalPage {
  constructor(private readonly root: HTMLElement) {}

  async show(): Promise<void> {
    this.root.innerHTML = "";
    this.root.append(el("h2", {}, "Evaluation"));
    let runs: RunSummary[];
    try {
      runs = await getJson<RunSummary[]>("/api/runs");
    } catch (e) {
      this.root.append(el("p", { class: "error" }, (e as Error).message));
      return;
    }
    const form = el("form", { class: "filters", id: "eval-form" });
    const group = el("select", { name: "group", id: "eval-group" });
    for (const [v, l] of [
      ["model", "rows: model"],
      ["stage_source", "rows: stage source"],
      ["all", "rows: all runs"],
    ]) {
      group.append(el("option", { value: v! }, l!));
    }
    const list = el("div", { class: "eval-runs", id: "eval-runs" });
    for (const r of runs) {
      const label = el("label");
      const cb = el("input", { type: "checkbox", value: String(r.id) });
      cb.checked = r.metrics !== null;
      label.append(cb, ` #${r.id} ${r.model?.name ?? ""} ${r.stage_source} ${r.result ?? ""}`);
      list.append(label);
    }
    form.append(group, el("button", { type: "submit", id: "eval-compute" }, "Compute tables"));
    const out = el("div", { id: "eval-tables" });
    this.root.append(form, list, out);
    const compute = async () => {
      const ids = Array.from(list.querySelectorAll<HTMLInputElement>("input:checked")).map((c) => c.value);
      out.innerHTML = "";
      if (ids.length === 0) {
        out.append(el("p", { class: "muted" }, "select runs"));
        return;
      }
      try {
        const t = await getJson<Tables>(`/api/tables?runs=${ids.join(",")}&group=${group.value}`);
        out.append(this.tableOne(t), this.tableTwo(t));
        const md = el("textarea", { rows: "10", cols: "90", readonly: "", id: "eval-markdown" });
        md.value = t.markdown;
        out.append(el("h3", {}, "Markdown"), md);
      } catch (e) {
        out.append(el("p", { class: "error" }, (e as Error).message));
      }
    };
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      void compute();
    });
    await compute();
  }

  private tableOne(t: Tables): HTMLElement {
    const tab = el("table", { class: "runs", id: "table-one" });
    const h = el("tr");
    for (const c of ["Policy", "Runs", "SR", "Time (s)", "E_upper", "E_root"]) h.append(el("th", {}, c));
    tab.append(el("caption", {}, "Table I — success rate, completion time, tracking errors"), h);
    for (const r of t.table_one.rows) {
      const tr = el("tr");
      const sr = r.success_rate === null ? "—" : `${(r.success_rate * 100).toFixed(1)} % (${r.successes}/${r.runs - r.unmarked})`;
      for (const c of [r.label, `${r.runs}${r.unmarked ? ` (${r.unmarked} unmarked)` : ""}`, sr, fmt(r.completion_s), fmt(r.e_upper, 3), fmt(r.e_root, 3)]) tr.append(el("td", {}, c));
      tab.append(tr);
    }
    return tab;
  }

  private tableTwo(t: Tables): HTMLElement {
    const tab = el("table", { class: "runs", id: "table-two" });
    const h = el("tr");
    h.append(el("th", {}, "Policy"));
    for (const s of STAGES) h.append(el("th", {}, s));
    tab.append(el("caption", {}, "Table II — per-stage successes / attempts"), h);
    for (const r of t.table_two.rows) {
      const tr = el("tr");
      tr.append(el("td", {}, r.label));
      for (const s of r.stages) tr.append(el("td", {}, `${s.succeeded}/${s.attempts}`));
      tab.append(tr);
    }
    return tab;
  }
}
