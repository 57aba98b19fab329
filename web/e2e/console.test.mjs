// Browser tests: Debian's Chromium driven by playwright-core against a real `stageact serve` with
// the built-in simulator. Run with `npm run browser-test` (scripts/check does, after the Rust
// tests have built target/debug/stageact). Screenshots go to tests/artifacts/ — look at them.
//
// STAGEACT_BIN overrides the binary, CHROMIUM the browser (default /usr/bin/chromium).

import { spawn } from "node:child_process";
import { createServer, request as httpRequest } from "node:http";
import { mkdirSync, mkdtempSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { createInterface } from "node:readline";
import { after, before, test } from "node:test";
import assert from "node:assert/strict";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = dirname(fileURLToPath(import.meta.url));
const repo = resolve(here, "../..");
const bin = process.env.STAGEACT_BIN ?? join(repo, "target/debug/stageact");
const artifacts = join(repo, "tests/artifacts");
const TOKEN = "browser-test-token-0123456789";

let server;
let base;
let browser;
let data;

function startServer() {
  data = mkdtempSync(join(tmpdir(), "stageact-browser-"));
  // Generous stream timeouts: a debug build on two loaded cores renders the camera slowly.
  const cfg = join(data, "console.toml");
  writeFileSync(cfg, "[safety]\ncamera_timeout = 1500\nstate_timeout = 1000\nheartbeat_timeout = 3000\n");
  server = spawn(bin, ["serve", "--bind", "127.0.0.1:0", "--token", TOKEN, "--data-dir", data, "--config", cfg, "--duration", "600"], {
    stdio: ["ignore", "pipe", "inherit"],
  });
  return new Promise((ok, fail) => {
    const timer = setTimeout(() => fail(new Error("stageact serve printed no URL in 60 s")), 60000);
    server.on("exit", (code) => fail(new Error(`stageact serve exited with ${code}`)));
    createInterface({ input: server.stdout }).on("line", (line) => {
      const m = line.match(/StageACT console: (http:\/\/[^/]+)\//);
      if (m) {
        clearTimeout(timer);
        ok(m[1]);
      }
    });
  });
}

before(async () => {
  mkdirSync(artifacts, { recursive: true });
  base = await startServer();
  browser = await chromium.launch({
    executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
    headless: true,
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--no-first-run"],
  });
});

after(async () => {
  await browser?.close();
  server?.kill("SIGTERM");
  await new Promise((r) => setTimeout(r, 500));
  server?.kill("SIGKILL");
  if (data) rmSync(data, { recursive: true, force: true });
});

async function open(name) {
  const context = await browser.newContext({ viewport: { width: 1600, height: 1000 } });
  const page = await context.newPage();
  const errors = [];
  page.on("pageerror", (e) => errors.push(e.message));
  // Every Content-Security-Policy violation the page meets (the console's own code must cause none).
  await context.addInitScript(() => {
    window.__csp = [];
    document.addEventListener("securitypolicyviolation", (e) => window.__csp.push(`${e.violatedDirective}: ${e.blockedURI}`));
  });
  await page.goto(`${base}/?token=${TOKEN}&name=${name}`);
  await page.waitForSelector("#link.live", { timeout: 20000 });
  assert.ok(!page.url().includes("token="), `the token left the address bar: ${page.url()}`);
  return { context, page, errors };
}

const cspViolations = (page) => page.evaluate(() => window.__csp);

/** The console's status as a script sees it (the token in the Authorization header). */
async function status() {
  const r = await fetch(`${base}/api/status`, { headers: { authorization: `Bearer ${TOKEN}` } });
  assert.equal(r.status, 200);
  return r.json();
}

test("a page on another local port cannot take control or start the robot", { timeout: 60000 }, async () => {
  // The operator's browser has the console open (so it holds the cookie) ...
  const { context, page } = await open("operator");
  // ... and another page on the same machine, another port (a notebook, a dev server), tries a
  // text/plain form (no CORS preflight) and a no-cors fetch with the cookie.
  const evil = createServer((req, res) => {
    res.writeHead(200, { "content-type": "text/html" });
    res.end(`<!doctype html><title>evil</title>
<form id="f" method="POST" action="${base}/api/commands" enctype="text/plain">
<input name='{"type":"acquire_control","a":"' value='"}'></form>
<script>
fetch("${base}/api/commands", { method: "POST", mode: "no-cors", credentials: "include",
  headers: { "content-type": "text/plain" }, body: JSON.stringify({ type: "start", stage_source: "oracle" }) })
  .finally(() => { document.title = "fetched"; document.getElementById("f").submit(); });
</script>`);
  });
  await new Promise((ok) => evil.listen(0, "127.0.0.1", ok));
  const evilUrl = `http://127.0.0.1:${evil.address().port}/`;
  const before = await (await fetch(`${base}/metrics`, { headers: { authorization: `Bearer ${TOKEN}` } })).text();
  const attacker = await context.newPage();
  await attacker.goto(evilUrl);
  await attacker.waitForURL(`${base}/api/commands`, { timeout: 10000 });
  const answer = await attacker.textContent("body");
  assert.match(answer, /^403: /, `the form's answer: ${answer}`);
  const after = await (await fetch(`${base}/metrics`, { headers: { authorization: `Bearer ${TOKEN}` } })).text();
  const refused = (m) => Number(m.match(/^stageact_unauthorized_total (\S+)/m)?.[1] ?? "NaN");
  assert.ok(refused(after) >= refused(before) + 2, `refused requests: ${refused(before)} → ${refused(after)}`);
  const s = await status();
  assert.equal(s.control.holder, null, `control went to ${JSON.stringify(s.control.holder)}`);
  assert.equal(s.run, null, `a run started: ${JSON.stringify(s.run)}`);
  await attacker.screenshot({ path: join(artifacts, "cross-site-refused.png") });
  evil.close();

  // A request that names another host (a DNS-rebinding page) is refused too.
  const rebound = await new Promise((ok, fail) => {
    const u = new URL(base);
    const req = httpRequest(
      { host: u.hostname, port: u.port, path: "/api/status", headers: { host: `rebind.example:${u.port}`, authorization: `Bearer ${TOKEN}` } },
      (res) => ok(res.statusCode),
    );
    req.on("error", fail);
    req.end();
  });
  assert.equal(rebound, 403);

  // The console's own page still works, and met no CSP violation.
  assert.deepEqual(await cspViolations(page), []);
  await context.close();
});

test("the Content-Security-Policy blocks inline script injected into the page", { timeout: 60000 }, async () => {
  const { context, page } = await open("csp");
  const ran = await page.evaluate(async () => {
    const s = document.createElement("script");
    s.textContent = "window.__injected = true;";
    document.body.append(s);
    const img = document.createElement("img");
    img.setAttribute("src", "data:image/gif;base64,R0lGODlhAQABAAAAACw=");
    img.setAttribute("onerror", "window.__injected = true");
    img.setAttribute("onload", "window.__injected = true");
    document.body.append(img);
    await new Promise((r) => setTimeout(r, 300));
    return window.__injected === true;
  });
  assert.equal(ran, false, "an injected inline script ran");
  const violations = await cspViolations(page);
  assert.ok(violations.some((v) => v.startsWith("script-src")), `violations: ${JSON.stringify(violations)}`);
  await context.close();
});

/**
 * Waits until `selector`'s text includes `want`; on a timeout the error says what the element
 * held and what the page's link was, so a failure on a loaded CI machine can be told apart from
 * a wrong reply (a reconnect shows as "not connected: … not sent", a refusal by its own words).
 */
async function textIncludes(page, selector, want, ms) {
  let seen;
  await until(
    () => `${selector} to say "${want}" (it said ${JSON.stringify(seen?.text)}, link ${JSON.stringify(seen?.link)})`,
    async () => {
      seen = await page.evaluate((sel) => ({
        text: document.querySelector(sel)?.textContent ?? null,
        link: document.querySelector("#link")?.className ?? null,
      }), selector);
      return seen.text?.includes(want);
    },
    ms,
  );
}

const frameId = (page) => page.$eval("#camera", (c) => Number(c.dataset.frame ?? "-1"));

test("live supervision, prompting, lease, abort, then review", { timeout: 240000 }, async () => {
  const a = await open("alice");
  const { page } = a;

  // Camera frames keep arriving.
  await page.waitForFunction(() => Number(document.querySelector("#camera")?.dataset.frame ?? "-1") >= 0, null, { timeout: 20000 });
  const f0 = await frameId(page);
  await page.waitForTimeout(2000);
  const f1 = await frameId(page);
  assert.ok(f1 > f0 + 5, `camera frames in 2 s: ${f0} → ${f1}`);

  // Take the lease, start an operator-prompted run.
  await page.click("#take");
  await page.waitForFunction(() => document.querySelector("#control")?.textContent?.includes("you (alice) hold control"));
  await page.selectOption("#preset", "operator");
  await page.click("#start");
  await page.waitForFunction(() => document.querySelector("#run-state")?.textContent?.startsWith("RUNNING"), null, { timeout: 20000 });

  // Pressing 4 prompts S4; the stage bar shows it.
  await page.keyboard.press("4");
  await page.waitForSelector('button.stage.current[data-stage="S4"]', { timeout: 3000 });

  // A second browser sees alice as the holder and cannot prompt.
  const b = await open("bob");
  await b.page.waitForFunction(() => document.querySelector("#control")?.textContent === "control: alice", null, { timeout: 5000 });
  assert.equal(await b.page.$eval('button.stage[data-stage="S2"]', (x) => x.disabled), true, "bob's stage buttons are disabled");
  await b.page.keyboard.press("2");
  await textIncludes(b.page, "#live-error", "alice holds control", 10000);
  await page.waitForTimeout(500);
  assert.ok(await page.$('button.stage.current[data-stage="S4"]'), "still S4 after bob's refused prompt");

  // Main-thread work with the camera at ~30 fps and telemetry at 30 Hz, over 5 s.
  const measure = () => page.evaluate(async () => {
    const s = window.stageact;
    const long = [];
    const obs = new PerformanceObserver((l) => long.push(...l.getEntries().map((e) => e.duration)));
    obs.observe({ type: "longtask", buffered: false });
    // Long animation frames name the scripts that ran in them: ours are the page's bundle.
    const ours = [];
    const loaf = new PerformanceObserver((l) => {
      for (const frame of l.getEntries()) {
        for (const script of frame.scripts ?? []) {
          if ((script.sourceURL ?? "").startsWith(location.origin)) ours.push(script.duration);
        }
      }
    });
    loaf.observe({ type: "long-animation-frame", buffered: false });
    const h0 = s.conn.handlerMs, m0 = s.conn.messages, d0 = s.live.drawMs, fr0 = s.live.framesDrawn, t0 = performance.now();
    await new Promise((r) => setTimeout(r, 5000));
    obs.disconnect();
    loaf.disconnect();
    const secs = (performance.now() - t0) / 1000;
    return {
      seconds: secs,
      messagesPerS: (s.conn.messages - m0) / secs,
      handlerMsPerS: (s.conn.handlerMs - h0) / secs,
      drawMsPerS: (s.live.drawMs - d0) / secs,
      framesDrawnPerS: (s.live.framesDrawn - fr0) / secs,
      longTasks: long.length,
      longTaskMs: long.reduce((x, y) => x + y, 0),
      loafSupported: PerformanceObserver.supportedEntryTypes.includes("long-animation-frame"),
      ourScriptsInLongFrames: ours.length,
      ourLongestScriptMs: ours.reduce((x, y) => Math.max(x, y), 0),
    };
  });
  const perf = await measure();
  console.log(`main-thread work: ${JSON.stringify(perf)}`);
  writeFileSync(join(artifacts, "main-thread.json"), JSON.stringify(perf, null, 2));
  assert.ok(perf.messagesPerS > 20, `messages per second: ${perf.messagesPerS}`);
  // The budget is under 10 % of the main thread for our handlers and drawing (100 ms/s), on a
  // quiet machine (BENCHMARKS.md keeps the figure from main-thread.json). Here the console, the
  // simulator's software renderer and Chromium share two cores, and the page measured 46–67 ms/s;
  // the test asserts 150 ms/s (15 %), so a page that redraws every plot per message fails.
  const mainThread = perf.handlerMsPerS + perf.drawMsPerS;
  assert.ok(mainThread < 150, `main-thread ms per second: ${mainThread} (bound 150 on loaded cores; the budget is 100)`);
  // Long tasks as a whole are reported, not asserted: they are wall-clock spans of Chromium's
  // whole main thread (style, layout, software paint and raster included) and grow with what else
  // runs on the two cores. One CI run saw 23 of them, 2288 ms in 5 s, while the page's own
  // handlers and drawing took 46 ms/s. What is ours in them is asserted: the long animation
  // frames name their scripts, and no script of the page may run 200 ms at a stretch (a handler
  // that blocks the thread — a synchronous decode, a redraw of all history — does). A script's
  // duration is wall-clock, and one CI run saw a single 208.5 ms script while the host stalled the
  // whole page once (one 456 ms long task; handlers 37 ms/s; the next two runs: 21 and 0 ms): so a
  // window that fails is measured once more, and the second must pass. A handler that blocks does
  // so again (busy-waiting 250 ms on every 20th status message fails both windows).
  assert.ok(perf.loafSupported, "this Chromium reports long animation frames");
  let longest = perf.ourLongestScriptMs;
  if (longest >= 200) {
    const again = await measure();
    console.log(`a ${longest} ms script; the same 5 s measured again: ${JSON.stringify(again)}`);
    longest = again.ourLongestScriptMs;
    assert.ok(
      longest < 200,
      `the page's longest script in a long frame: ${perf.ourLongestScriptMs} ms, and ${longest} ms in a second window (bound 200)`,
    );
  }

  await page.screenshot({ path: join(artifacts, "live.png") });

  // Esc aborts; the state shows it within a second.
  const t0 = Date.now();
  await page.keyboard.press("Escape");
  await page.waitForFunction(() => /FINISHED.*aborted/.test(document.querySelector("#run-state")?.textContent ?? ""), null, { timeout: 1000 });
  console.log(`Esc → aborted shown in ${Date.now() - t0} ms`);

  // Mark the outcome, then review: the run is in the list and the viewer scrubs to a frame.
  await page.waitForSelector("#outcome:not([hidden])");
  await page.selectOption("#failed-stage", "S4");
  await page.click("#mark-failed");
  await page.waitForTimeout(1500); // the recorder closes the run and writes the summary
  await page.goto(`${base}/?token=${TOKEN}&name=alice#/runs`);
  await page.waitForSelector('#runs-table tr.run[data-id="1"]', { timeout: 10000 });
  const row = await page.$eval('#runs-table tr.run[data-id="1"]', (r) => r.textContent);
  assert.match(row, /failed/);
  // Run notes are operator text: an HTML payload in them stays text (and the CSP would block it).
  const payload = `<script>window.__injected = true</script><img src=x onerror="window.__injected = true">`;
  const edit = await fetch(`${base}/api/runs/1`, {
    method: "PATCH",
    headers: { authorization: `Bearer ${TOKEN}`, "content-type": "application/json" },
    body: JSON.stringify({ notes: payload }),
  });
  assert.equal(edit.status, 200, await edit.text());
  await page.click('#runs-table tr.run[data-id="1"]');
  await page.waitForSelector("#scrub");
  assert.equal(await page.$eval('textarea[name="notes"]', (t) => t.value), payload, "the notes shown as written");
  assert.equal(await page.evaluate(() => window.__injected), undefined, "markup in the notes ran");
  await page.$eval("#scrub", (s) => {
    s.value = "1.5";
    s.dispatchEvent(new Event("input"));
  });
  await page.waitForFunction(() => Math.abs(Number(document.querySelector("#run-frame")?.dataset.t ?? "-9") - 1.5) < 0.2, null, { timeout: 10000 });
  const loaded = await page.$eval("#run-frame", (img) => img.complete && img.naturalWidth);
  assert.equal(loaded, 640, "the scrubbed frame decodes to 640 px wide");
  assert.match(await page.$eval("#scrub-time", (x) => x.textContent), /1\.50 s/);
  await page.waitForTimeout(300);
  await page.screenshot({ path: join(artifacts, "run-viewer.png"), fullPage: true });

  // Stage annotation: the band starts as the recorded stages; key 2 at 1.0 s starts S2 there,
  // the new edge is dragged to about 1.5 s, Save keeps it beside the run, a reload shows it.
  const segments = () => page.$eval("#annotation", (c) => c.dataset.segments);
  assert.match(await segments(), /^S1@0\.000 .*S4@/, "the recorded stages, S4 as prompted");
  assert.match(await page.textContent("#annotation-status"), /not annotated/);
  assert.ok(await page.$$eval(".plot .u-title", (ts) => ts.some((t) => /Arm torque/.test(t.textContent))), "the torque plot");
  await page.$eval("#scrub", (s) => {
    s.value = "1.0";
    s.dispatchEvent(new Event("input"));
  });
  await page.keyboard.press("2");
  assert.match(await segments(), /^S1@0\.000 S2@1\.000 /);
  assert.match(await page.textContent("#annotation-status"), /unsaved/);
  const duration = await page.$eval("#scrub", (s) => Number(s.max));
  const box = await page.$eval("#annotation", (c) => {
    const r = c.getBoundingClientRect();
    return { x: r.left, y: r.top, w: r.width, h: r.height };
  });
  const xAt = (t) => box.x + (t / duration) * box.w;
  // Halfway to the next edge (a drag stops one tick short of it).
  const next = Number((await segments()).match(/S2@1\.000 S\d@([0-9.]+)/)?.[1] ?? duration);
  const target = 1.0 + Math.min(0.5, (next - 1.0) / 2);
  await page.mouse.move(xAt(1.0), box.y + 15);
  await page.mouse.down();
  await page.mouse.move(xAt((1.0 + target) / 2), box.y + 15, { steps: 3 });
  await page.mouse.move(xAt(target), box.y + 15, { steps: 3 });
  await page.mouse.up();
  let dragged = Number((await segments()).match(/S2@([0-9.]+)/)[1]);
  assert.ok(Math.abs(dragged - target) < 0.05, `the edge dragged to ${target.toFixed(3)} s (next edge ${next}), found ${dragged}`);
  // Past the next edge it stops a tick short of it.
  await page.mouse.move(xAt(dragged), box.y + 15);
  await page.mouse.down();
  await page.mouse.move(xAt(next + 1), box.y + 15, { steps: 4 });
  await page.mouse.up();
  const stopped = Number((await segments()).match(/S2@([0-9.]+)/)[1]);
  assert.ok(next === duration || Math.abs(stopped - (next - 1 / 30)) < 1e-3, `stopped at ${stopped}, next edge ${next}`);
  await page.mouse.move(xAt(stopped), box.y + 15);
  await page.mouse.down();
  await page.mouse.move(xAt(dragged), box.y + 15, { steps: 4 });
  await page.mouse.up();
  assert.ok(Math.abs(Number((await segments()).match(/S2@([0-9.]+)/)[1]) - dragged) < 0.05);
  dragged = Number((await segments()).match(/S2@([0-9.]+)/)[1]);
  await page.click("#annotation-save");
  await page
    .waitForFunction(() => /saved .* by alice/.test(document.querySelector("#annotation-status")?.textContent ?? ""), null, { timeout: 5000 })
    .catch(async (e) => assert.fail(`saving the annotation: ${await page.textContent("#annotation-status")} (${e.message})`));
  const saved = await (await fetch(`${base}/api/runs/1/stages`, { headers: { authorization: `Bearer ${TOKEN}` } })).json();
  assert.equal(saved.annotation.by, "alice");
  assert.deepEqual(saved.annotation.segments.slice(0, 2).map((s) => s.stage), ["S1", "S2"]);
  assert.ok(Math.abs(saved.annotation.segments[1].t - dragged) < 1e-3, JSON.stringify(saved.annotation));
  assert.ok(saved.annotation.segments[1].tick > saved.annotation.segments[0].tick);
  await page.reload();
  await page.waitForSelector("#annotation");
  assert.match(await segments(), new RegExp(`^S1@0\\.000 S2@${dragged.toFixed(3).replace(".", "\\.")} `), "the saved annotation after a reload");
  assert.match(await page.textContent("#annotation-status"), /saved .* by alice/);
  await page.screenshot({ path: join(artifacts, "run-viewer-annotated.png"), fullPage: true });

  // Evaluation tables for the run.
  await page.goto(`${base}/?token=${TOKEN}&name=alice#/eval`);
  await page.waitForSelector("#table-two tr td", { timeout: 10000 });
  const two = await page.$eval("#table-two", (t) => t.textContent);
  assert.match(two, /1\/1/);
  await page.screenshot({ path: join(artifacts, "evaluation.png"), fullPage: true });

  assert.deepEqual(await cspViolations(page), [], "the console's own pages met no CSP violation");
  assert.deepEqual(await cspViolations(b.page), [], "nor the second browser's");
  assert.deepEqual(a.errors, [], "no page errors");
  assert.deepEqual(b.errors, [], "no page errors in the second browser");
  await a.context.close();
  await b.context.close();
});

const SIZES = [
  [1280, 800],
  [1440, 900],
  [1920, 1080],
];

/** What is wrong with the page's layout, as a person would see it (empty: nothing). */
function layoutProblems(page) {
  return page.evaluate(() => {
    const out = [];
    const doc = document.documentElement;
    if (doc.scrollWidth > window.innerWidth + 1) out.push(`the page scrolls sideways: ${doc.scrollWidth} > ${window.innerWidth}`);
    for (const p of document.querySelectorAll(".panel")) {
      if (p.offsetParent === null) continue;
      if (p.scrollWidth > p.clientWidth + 1) out.push(`panel .${[...p.classList].join(".")} is cut off: ${p.scrollWidth} > ${p.clientWidth} px`);
    }
    for (const holder of document.querySelectorAll(".plot")) {
      if (holder.offsetParent === null) continue;
      const w = holder.querySelector(".uplot")?.getBoundingClientRect().width ?? 0;
      const cw = holder.getBoundingClientRect().width;
      if (Math.abs(w - cw) > 0.1 * cw) out.push(`a plot ${w.toFixed(0)} px wide in its ${cw.toFixed(0)} px panel`);
    }
    // A canvas drawn at one height and shown at another is squashed (the estimate band once was).
    for (const c of document.querySelectorAll("canvas#timeline, canvas#annotation")) {
      if (c.offsetParent === null) continue;
      const shown = c.getBoundingClientRect().height;
      if (Math.abs(shown - c.height) > 1) out.push(`the ${c.id} band is drawn ${c.height} px tall and shown ${shown.toFixed(0)} px`);
    }
    for (const tr of document.querySelectorAll("table.runs tr.run")) {
      const lines = new Set([...tr.querySelectorAll("td")].map((td) => Math.round(td.getBoundingClientRect().top)));
      if (lines.size > 1) out.push(`run row ${tr.dataset.id}: its cells on ${lines.size} lines`);
    }
    return out;
  });
}

/** A script's command (the token in Authorization). */
async function command(msg) {
  const r = await fetch(`${base}/api/commands`, {
    method: "POST",
    headers: { authorization: `Bearer ${TOKEN}`, "content-type": "application/json", "x-client-name": "script" },
    body: JSON.stringify(msg),
  });
  return { status: r.status, body: await r.json() };
}

/** Polls `f` until it returns something truthy; `what` names it in the timeout (a function: said then). */
async function until(what, f, ms = 10000) {
  const end = Date.now() + ms;
  for (;;) {
    const v = await f();
    if (v) return v;
    if (Date.now() > end) throw new Error(`timed out waiting for ${typeof what === "function" ? what() : what} after ${ms} ms`);
    await new Promise((r) => setTimeout(r, 50));
  }
}

test("every page looks right at 1280, 1440 and 1920 px, and a finished run's clock stops", { timeout: 240000 }, async () => {
  // Two more short runs from a script, so the list has several; the last one is left running.
  assert.equal((await command({ type: "take_control" })).status, 200);
  const heartbeat = setInterval(() => void command({ type: "heartbeat" }).catch(() => {}), 500);
  try {
    await command({ type: "abort" }); // whatever an earlier test left running
    await until("no run in progress", async () => !["arming", "running", "paused"].includes((await status()).run?.state));
    for (let i = 0; i < 3; i++) {
      await until("the run to start", async () => (await command({ type: "start", stage_source: "operator" })).status === 200);
      await until("the run to run", async () => (await status()).run?.state === "running");
      if (i < 2) {
        await command({ type: "abort" });
        await until("the run to end", async () => (await status()).run?.state !== "running");
      }
    }
    for (const [width, height] of SIZES) {
      const context = await browser.newContext({ viewport: { width, height } });
      const page = await context.newPage();
      const errors = [];
      page.on("pageerror", (e) => errors.push(e.message));
      page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
      await page.goto(`${base}/?token=${TOKEN}&name=look-${width}#/live`);
      await page.waitForSelector("#link.live", { timeout: 20000 });
      await page.waitForFunction(() => document.querySelector("#run-state")?.textContent?.startsWith("RUNNING"), null, { timeout: 10000 });
      await page.waitForFunction(() => Number(document.querySelector("#camera")?.dataset.frame ?? "-1") >= 0, null, { timeout: 20000 });
      const pages = [
        ["live", async () => {}],
        ["runs", async () => {
          await page.evaluate(() => (location.hash = "#/runs"));
          await page.waitForSelector('#runs-table tr.run[data-id="3"]', { timeout: 10000 });
        }],
        ["run-viewer", async () => {
          await page.evaluate(() => (location.hash = "#/runs/1"));
          await page.waitForSelector("#scrub", { timeout: 10000 });
          await page.waitForFunction(() => document.querySelectorAll(".plot .uplot").length >= 3, null, { timeout: 10000 });
        }],
        ["evaluation", async () => {
          await page.evaluate(() => (location.hash = "#/eval"));
          await page.waitForSelector("#table-two tr td", { timeout: 10000 });
        }],
      ];
      for (const [name, go] of pages) {
        await go();
        await page.waitForTimeout(300); // one frame of layout after the data arrived
        const problems = await layoutProblems(page);
        await page.screenshot({ path: join(artifacts, `${name}-${width}.png`), fullPage: true });
        assert.deepEqual(problems, [], `${name} at ${width}×${height}`);
      }
      assert.deepEqual(errors, [], `console errors at ${width}×${height}`);
      await context.close();
    }
  } finally {
    clearInterval(heartbeat);
  }

  // A finished run's clock stops where it ended.
  await command({ type: "abort" });
  const context = await browser.newContext({ viewport: { width: 1440, height: 900 } });
  const page = await context.newPage();
  await page.goto(`${base}/?token=${TOKEN}&name=clock#/live`);
  await page.waitForFunction(() => /FINISHED/.test(document.querySelector("#run-state")?.textContent ?? ""), null, { timeout: 10000 });
  const clock = () => page.$eval("#run-state", (e) => e.textContent.match(/([0-9.]+) s/)?.[1]);
  const t0 = await clock();
  await page.waitForTimeout(1500);
  assert.equal(await clock(), t0, "the clock of a finished run kept counting");
  // The model line says whether the policy takes the stage.
  assert.match(await page.textContent("#model-line"), /stageact_door\.onnx · takes the stage \(5 stages\)/);
  await context.close();
});

test("an operator chooses the policy and starts the latch-free S1→S4→S5 episode from the page: model, door, seed and sequence", { timeout: 60000 }, async () => {
  const { context, page, errors } = await open("carol");
  await page.waitForSelector("#episode:not([hidden])", { timeout: 5000 });
  // The shipped models are on offer; viewers cannot switch.
  const options = await page.$$eval("#model option", (os) => os.map((o) => o.value));
  assert.deepEqual(options.slice(0, 2), ["stageact_door", "act_door"], `models: ${options}`);
  assert.equal(await page.$eval("#model", (s) => s.disabled), true, "a viewer cannot switch the model");
  await page.click("#take");
  await page.waitForFunction(() => document.querySelector("#control")?.textContent?.includes("you (carol) hold control"));
  // Switch to the ACT baseline: the page gets the new model and says it ignores the stage.
  await page.waitForFunction(() => !document.querySelector("#model")?.disabled, null, { timeout: 3000 });
  await page.selectOption("#model", "act_door");
  await page.waitForFunction(() => document.querySelector("#model-line")?.textContent?.includes("act_door.onnx · a baseline"), null, { timeout: 15000 });
  assert.match(await page.textContent("#model-contract"), /^no stage input \(a baseline\) · chunk 100 · image 60x80/);
  assert.equal((await (await fetch(`${base}/api/model`, { headers: { authorization: `Bearer ${TOKEN}` } })).json()).name, "act_door");
  await page.selectOption("#preset", "skip");
  await page.selectOption("#advance", "oracle");
  await page.selectOption("#door", "no_latch");
  await page.fill("#episode-seed", "-1");
  await page.click("#start");
  await textIncludes(page, "#live-error", "episode seed", 10000);
  await page.fill("#episode-seed", "7");
  await page.click("#start");
  await page.waitForFunction(() => document.querySelector("#run-state")?.textContent?.startsWith("RUNNING"), null, { timeout: 20000 });
  const running = (await status()).run;
  assert.equal(running.episode_seed, 7, JSON.stringify(running));
  assert.equal(running.stage_source, "sequence", JSON.stringify(running));
  await page.waitForTimeout(1500);
  await page.keyboard.press("Escape");
  await page.waitForFunction(() => /FINISHED/.test(document.querySelector("#run-state")?.textContent ?? ""), null, { timeout: 3000 });
  const ended = await until("the run's ground truth", async () => {
    const r = (await status()).run;
    return r?.truth ? r : null;
  });
  assert.equal(ended.truth.variant, "no_latch", `the simulated door: ${JSON.stringify(ended.truth)}`);
  const summary = await (await fetch(`${base}/api/runs/${ended.id}`, { headers: { authorization: `Bearer ${TOKEN}` } })).json();
  assert.equal(summary.model.name, "act_door", `the run's model: ${JSON.stringify(summary.model)}`);
  // Back to StageACT for whatever runs next.
  await page.selectOption("#model", "stageact_door");
  await page.waitForFunction(() => document.querySelector("#model-line")?.textContent?.includes("takes the stage"), null, { timeout: 15000 });
  assert.deepEqual(errors, []);
  await context.close();
});

test("a suggest run: the stage bar shows the estimate and the suggestion, Enter accepts it", { timeout: 120000 }, async () => {
  const { context, page, errors } = await open("erin");
  await page.click("#take");
  await page.waitForFunction(() => document.querySelector("#control")?.textContent?.includes("you (erin) hold control"));
  // The simulator console runs the shipped estimator, so both estimate sources are on offer.
  assert.equal(await page.$eval('#preset option[value="suggest"]', (o) => o.disabled), false, "suggest is offered");
  await page.selectOption("#preset", "suggest");
  await page.selectOption("#door", "latched");
  await page.fill("#episode-seed", "10000");
  await page.click("#start");
  await page.waitForFunction(() => document.querySelector("#run-state")?.textContent?.startsWith("RUNNING"), null, { timeout: 20000 });
  // The estimate fills the stage buttons' meters; at the start the policy turns towards the door
  // and the estimator soon suggests a stage while the run is still in S1.
  await page.waitForSelector(".stage.suggested", { timeout: 30000 });
  const meters = await page.$$eval(".stage .stage-p", (ms) => ms.map((m) => parseFloat(m.style.width) || 0));
  assert.ok(meters.some((w) => w > 50), `the estimate's meters: ${meters}`);
  const suggested = await page.$eval(".stage.suggested", (b) => b.dataset.stage);
  await page.screenshot({ path: join(artifacts, "live-suggest.png") });
  await page.keyboard.press("Enter");
  await textIncludes(page, "#events", "accepted", 5000);
  // The event comes at once; the 5 Hz status snapshot may still show the stage before it.
  let last = null;
  const run = await until(() => `the status to show the accepted ${suggested}, last ${JSON.stringify(last)}`, async () => {
    last = (await status()).run;
    return last && Number(last.stage.slice(1)) >= Number(suggested.slice(1)) ? last : null;
  }, 2000);
  assert.equal(run.stage_source, "suggest", JSON.stringify(run));
  await page.keyboard.press("Escape");
  await page.waitForFunction(() => /FINISHED/.test(document.querySelector("#run-state")?.textContent ?? ""), null, { timeout: 5000 });
  assert.deepEqual(errors, []);
  await context.close();
});

// Not in CI (a door opened in real time takes a release build and quiet cores): STAGEACT_LIVE_DOOR=1
// with STAGEACT_BIN=target/release/stageact runs a whole suggest run, accepted key by key, to the
// open door, and leaves its screenshots and the key log in tests/artifacts/
// (STAGEACT_LIVE_DOOR_PRESET=oracle watches an oracle run instead: no keys to press).
test("a live suggest run accepted key by key opens the simulator's door", { timeout: 180000, skip: !process.env.STAGEACT_LIVE_DOOR }, async () => {
  const { context, page, errors } = await open("frank");
  await page.setViewportSize({ width: 1440, height: 1000 });
  await page.click("#take");
  await page.waitForFunction(() => document.querySelector("#control")?.textContent?.includes("you (frank) hold control"));
  await page.selectOption("#preset", process.env.STAGEACT_LIVE_DOOR_PRESET ?? "suggest");
  await page.selectOption("#door", process.env.STAGEACT_LIVE_DOOR_VARIANT ?? "latched");
  await page.fill("#episode-seed", process.env.STAGEACT_LIVE_DOOR_SEED ?? "10000");
  await page.click("#start");
  await page.waitForFunction(() => document.querySelector("#run-state")?.textContent?.startsWith("RUNNING"), null, { timeout: 20000 });
  const started = Date.now();
  const keys = [];
  let shots = 0;
  let done = null;
  while (Date.now() - started < 90000) {
    const r = (await status()).run;
    if (r?.truth?.success) {
      done = r;
      await page.screenshot({ path: join(artifacts, "live-door-open.png") });
      break;
    }
    if (r && r.state !== "running") break;
    const suggested = await page.$eval(".stage.suggested", (b) => b.dataset.stage).catch(() => null);
    if (suggested) {
      await page.screenshot({ path: join(artifacts, `live-door-${++shots}-${suggested}.png`) });
      await page.keyboard.press("Enter");
      keys.push({ at_s: (Date.now() - started) / 1000, accepted: suggested });
      await page.waitForTimeout(300);
    }
    await page.waitForTimeout(100);
  }
  await page.screenshot({ path: join(artifacts, "live-door-end.png") });
  writeFileSync(join(artifacts, "live-door-keys.json"), JSON.stringify({ keys, run: done ?? (await status()).run }, null, 2));
  assert.ok(done, `the door did not open: keys ${JSON.stringify(keys)}, run ${JSON.stringify((await status()).run)}`);
  await page.click("#mark-success").catch(() => {});
  await page.keyboard.press("Escape");
  assert.deepEqual(errors, []);
  await context.close();
});
