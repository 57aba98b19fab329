//! `console-bench`: the console's budgets (DESIGN §11) measured on the embedded default — the
//! simulator over Zenoh, the bundled model, N WebSocket viewers reading everything, one operator
//! running an oracle run — then abort latency on the wire.
//!
//! ```sh
//! cargo run -p stageact-tests --bin console-bench -- [--viewers 50] [--seconds 300] [--aborts 20]
//! ```
//!
//! Reports: control ticks run vs expected and overruns (missed ticks), per-tick console work p50 /
//! p99 / max (everything but the model's own run), ticks each viewer missed, camera latency from
//! the simulator's capture time to a viewer (p50 / p99), abort → zero velocity on
//! `rt/api/sport/request` (median / max).

#![allow(clippy::unwrap_used)] // A benchmark driver: a panic is its failure report.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::json;
use stageact_tests::console::{self, http, ws};

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

#[derive(Default)]
struct ViewerReport {
    ticks: u64,
    missed: u64,
    frames: u64,
    camera_ms: Vec<f64>,
}

fn main() {
    let viewers = arg("--viewers", 50) as usize;
    let seconds = arg("--seconds", 300);
    let aborts = arg("--aborts", 20);
    let c = console::start(&[]);
    let bearer = format!("Bearer {}", c.token());
    eprintln!("console on {}; {viewers} viewers for {seconds} s, then {aborts} aborts", c.addr());

    let stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    for i in 0..viewers {
        let mut v = ws(&c, &format!("viewer-{i}"));
        let stop = Arc::clone(&stop);
        threads.push(
            std::thread::Builder::new()
                .name(format!("viewer-{i}"))
                .spawn(move || {
                    let mut r = ViewerReport::default();
                    let mut last_tick = None;
                    let mut seen_frames = 0;
                    while !stop.load(Ordering::Relaxed) {
                        if let Some(m) = v.next(Duration::from_millis(50))
                            && m["type"] == "tick"
                        {
                            let t = m["tick"].as_u64().unwrap();
                            if let Some(l) = last_tick {
                                r.missed += t.saturating_sub(l + 1);
                            }
                            last_tick = Some(t);
                            r.ticks += 1;
                        }
                        for f in &v.frames[seen_frames..] {
                            let captured = f64::from_le_bytes(f[8..16].try_into().unwrap());
                            let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_secs_f64();
                            r.camera_ms.push((now - captured) * 1e3);
                            r.frames += 1;
                        }
                        seen_frames = v.frames.len();
                        if v.frames.len() > 64 {
                            v.frames.clear();
                            seen_frames = 0;
                        }
                    }
                    r
                })
                .unwrap(),
        );
    }

    let mut op = ws(&c, "operator");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    op.until("running", Duration::from_secs(10), |v| v["type"] == "tick" && v["state"] == "running");
    let before =
        serde_json::from_str::<serde_json::Value>(&http(&c, "GET", "/api/status", &[("Authorization", &bearer)], "").1)
            .unwrap();
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(seconds) {
        let _ = op.next(Duration::from_millis(100));
        op.send(&json!({"type": "heartbeat"}));
    }
    let elapsed = started.elapsed().as_secs_f64();
    let after =
        serde_json::from_str::<serde_json::Value>(&http(&c, "GET", "/api/status", &[("Authorization", &bearer)], "").1)
            .unwrap();
    stop.store(true, Ordering::Relaxed);
    let reports: Vec<ViewerReport> = threads.into_iter().map(|t| t.join().unwrap()).collect();

    let l0 = &before["loop"];
    let l1 = &after["loop"];
    let ticks = l1["ticks"].as_u64().unwrap() - l0["ticks"].as_u64().unwrap();
    let overruns = l1["overruns"].as_u64().unwrap() - l0["overruns"].as_u64().unwrap();
    let expected = (elapsed * 30.0).round() as u64;
    let viewer_missed: u64 = reports.iter().map(|r| r.missed).sum();
    let viewer_ticks: u64 = reports.iter().map(|r| r.ticks).sum();
    let mut cam: Vec<f64> = reports.iter().flat_map(|r| r.camera_ms.iter().copied()).collect();
    let frames: u64 = reports.iter().map(|r| r.frames).sum();
    println!("run with {viewers} viewers for {elapsed:.0} s (run state {}):", after["run"]["state"]);
    println!("  control ticks: {ticks} run, {expected} expected at 30 Hz, {overruns} overruns (skipped)");
    println!(
        "  tick work (everything but the model), last 1024 ticks: p50 {:.3} ms, p99 {:.3} ms; max over the run {:.3} ms",
        l1["tick_p50_ms"].as_f64().unwrap(),
        l1["tick_p99_ms"].as_f64().unwrap(),
        l1["max_tick_ms"].as_f64().unwrap()
    );
    println!(
        "  the control thread's own CPU time per tick (work without preemption), last 1024 ticks: p50 {:.3} ms, p99 {:.3} ms",
        l1["tick_cpu_p50_ms"].as_f64().unwrap(),
        l1["tick_cpu_p99_ms"].as_f64().unwrap()
    );
    println!("  viewers: {viewer_ticks} ticks received, {viewer_missed} missed (lagged), {frames} camera frames");
    println!(
        "  camera, simulator capture → viewer: p50 {:.1} ms, p99 {:.1} ms ({} samples)",
        pct(&mut cam, 0.5),
        pct(&mut cam, 0.99),
        cam.len()
    );
    println!("  inference (last): {:.1} ms", l1["inference_ms"].as_f64().unwrap());

    // Abort latency on the wire.
    let watch = console::watch_velocity(&c);
    let rx = &watch.rx;
    // (ms from the abort to zero velocity on the wire, abort number)
    let mut stops = Vec::new();
    let stops_sent = || console::api(&c, "GET", "/api/status", "").1["bridge"]["stop_sent"].as_u64();
    for i in 0..aborts {
        op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S4"}));
        op.until("running", Duration::from_secs(10), |v| v["type"] == "tick" && v["state"] == "running");
        std::thread::sleep(Duration::from_millis(300));
        while rx.try_recv().is_ok() {}
        let stops_before = stops_sent();
        let sent = Instant::now();
        op.send(&json!({"type": "abort"}));
        let end = Instant::now() + Duration::from_millis(500);
        let mut seen = Vec::new();
        while Instant::now() < end {
            if let Ok((at, v)) = rx.recv_timeout(Duration::from_millis(10)) {
                let ms = at.duration_since(sent).as_secs_f64() * 1e3;
                seen.push((ms, v));
                if v.iter().all(|x| *x == 0.0) {
                    stops.push((ms, i));
                    break;
                }
            }
        }
        let ended = op.until("aborted", Duration::from_secs(2), |v| v["type"] == "event" && v["kind"] == "abort");
        if seen.last().is_none_or(|(_, v)| v.iter().any(|x| *x != 0.0)) {
            // Say what the watcher and the bridge saw, so that a miss can be told apart: no
            // StopMove published, or one published but not delivered to this subscriber.
            println!(
                "  abort {i}: no zero velocity seen within 500 ms; StopMove count {stops_before:?} → {:?}; \
                 watcher got {} requests after the abort {:?}; abort event {ended}",
                stops_sent(),
                seen.len(),
                seen.iter().take(4).collect::<Vec<_>>()
            );
        }
    }
    stops.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut lat: Vec<f64> = stops.iter().map(|s| s.0).collect();
    let n = lat.len();
    println!(
        "  abort → zero velocity on rt/api/sport/request: median {:.2} ms, max {:.2} ms ({n} of {aborts}); slowest (ms, abort): {:.2?}",
        pct(&mut lat, 0.5),
        pct(&mut lat, 1.0),
        &stops[..n.min(3)]
    );
}
