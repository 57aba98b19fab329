//! The console end to end: `stageact serve`'s embedded default (the simulator as a Zenoh peer,
//! the G1 bridge connected to it through Zenoh, the bundled model) driven by WebSocket and REST
//! clients, as an operator's browser and a script would.

use std::time::{Duration, Instant};

use serde_json::{Value, json};
use stageact_tests::console::{self, api, http, ws};

fn is(v: &Value, ty: &str) -> bool {
    v["type"] == ty
}

fn event(v: &Value, kind: &str) -> bool {
    is(v, "event") && v["kind"] == kind
}

fn running(v: &Value) -> bool {
    is(v, "tick") && v["state"] == "running"
}

#[test]
fn an_oracle_run_streams_at_30_hz_and_a_prompt_changes_the_stage_on_the_next_tick() {
    let c = console::start(&[]);
    let mut op = ws(&c, "alice");
    let hello = op.next(Duration::from_secs(5)).expect("hello");
    assert!(is(&hello, "hello"), "{hello}");
    assert_eq!(hello["role"], "viewer");
    assert_eq!(hello["action_names"].as_array().unwrap().len(), 32);
    assert_eq!(hello["stage_names"], json!(["S1", "S2", "S3", "S4", "S5"]));

    op.send(&json!({"type": "acquire_control"}));
    op.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    op.until("run_started", Duration::from_secs(5), |v| event(v, "run_started"));
    op.until("running", Duration::from_secs(10), running);

    // Two seconds of telemetry: tick rate, actions, camera frames.
    let frames_before = op.frames.len();
    let first = op.until("a tick", Duration::from_secs(2), running);
    let mut last = first.clone();
    let mut with_action = 0;
    let end = Instant::now() + Duration::from_secs(2);
    while Instant::now() < end {
        let v = op.until("ticks", Duration::from_secs(2), |v| is(v, "tick"));
        if v["action"].as_array().is_some_and(|a| a.len() == 32) {
            with_action += 1;
        }
        last = v;
    }
    let ticks = last["tick"].as_u64().unwrap() - first["tick"].as_u64().unwrap();
    let secs = last["t"].as_f64().unwrap() - first["t"].as_f64().unwrap();
    let hz = ticks as f64 / secs;
    assert!((28.0..=31.0).contains(&hz), "tick rate {hz:.1} Hz over {secs:.2} s");
    let health = http(&c, "GET", "/api/status", &[("Authorization", &format!("Bearer {}", c.token()))], "").1;
    assert!(with_action > 40, "ticks carrying the policy's action: {with_action}; status {health}");
    let frames = op.frames.len() - frames_before;
    // The simulator renders at 30 Hz; a debug build on two loaded cores (CI) delivers about half.
    assert!(frames >= 12, "camera frames in ~2 s: {frames}");
    let f = op.frames.last().unwrap();
    assert_eq!(f[0], 1, "binary kind 1 = camera JPEG");
    assert_eq!(&f[16..18], &[0xFF, 0xD8], "the JPEG follows the 16-byte header");

    // Prompt S4: the event names the operator and the previous stage; the next tick is in S4.
    op.send(&json!({"type": "prompt_stage", "stage": "S4"}));
    let e = op.until("the stage change", Duration::from_secs(2), |v| event(v, "stage_change") && v["stage"] == "S4");
    assert_eq!(e["source"], "operator:alice");
    assert!(e["previous"].is_string());
    let prompted_at = e["tick"].as_u64().unwrap();
    let t = op.until("a tick after the prompt", Duration::from_secs(2), |v| {
        is(v, "tick") && v["tick"].as_u64().unwrap() >= prompted_at
    });
    assert_eq!(t["stage"], "S4", "tick {} right after the prompt at {prompted_at}", t["tick"]);

    op.send(&json!({"type": "mark_outcome", "success": false, "failed_stage": "S4", "note": "test"}));
    op.until("run_finished", Duration::from_secs(2), |v| event(v, "run_finished"));
    // In the simulator the ground truth is recorded beside the operator's mark.
    let s = op.until("status with the outcome", Duration::from_secs(2), |v| {
        is(v, "status") && v["run"]["outcome"].is_object()
    });
    assert_eq!(s["run"]["outcome"]["failed_stage"], "S4");
    assert_eq!(s["run"]["episode_seed"], 0);
    assert!(s["run"]["truth"]["max_door_angle"].is_number(), "{}", s["run"]);
    assert_eq!(s["run"]["end"]["result"], "marked");
}

#[test]
fn a_skip_latch_sequence_advances_on_next() {
    let c = console::start(&["--variant", "no-latch"]);
    let mut op = ws(&c, "bob");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "sequence", "sequence": ["S1", "S4", "S5"]}));
    op.until("running in S1", Duration::from_secs(10), |v| running(v) && v["stage"] == "S1");
    for expected in ["S4", "S5"] {
        op.send(&json!({"type": "next_stage"}));
        let e = op.until("the next stage", Duration::from_secs(2), |v| event(v, "stage_change"));
        assert_eq!(e["stage"], expected);
    }
    op.send(&json!({"type": "next_stage"}));
    let err = op.until("an error at the end of the sequence", Duration::from_secs(2), |v| is(v, "error"));
    assert!(err["message"].as_str().unwrap().contains("last stage"), "{err}");
}

/// Waits (5 s at most) for the policy to command a non-zero velocity on the wire, then drops
/// what the watcher has queued, so that what it receives next came after this call.
fn wait_until_moving(rx: &std::sync::mpsc::Receiver<(Instant, [f32; 3])>, what: &str) {
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        assert!(Instant::now() < end, "{what}: no non-zero velocity commanded");
        if let Ok((_, v)) = rx.recv_timeout(Duration::from_millis(100))
            && v.iter().any(|x| *x != 0.0)
        {
            break;
        }
    }
    while rx.try_recv().is_ok() {}
}

#[test]
fn abort_puts_zero_velocity_on_the_wire_within_one_tick_every_time() {
    let c = console::start(&[]);
    let watch = console::watch_velocity(&c);
    let rx = &watch.rx;
    let mut op = ws(&c, "carol");
    op.send(&json!({"type": "acquire_control"}));
    let mut worst = Duration::ZERO;
    let mut in_flight = 0;
    for rep in 0..20 {
        op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S4"}));
        let started = op.until("run_started", Duration::from_secs(5), |v| event(v, "run_started"));
        assert!(
            started["detail"].as_str().unwrap().contains(&format!("episode seed {rep}")),
            "every run is a fresh episode: {started}"
        );
        op.until("running", Duration::from_secs(10), running);
        wait_until_moving(rx, &format!("rep {rep}"));
        let sent = Instant::now();
        op.send(&json!({"type": "abort"}));
        let mut first_zero = None;
        let end = Instant::now() + Duration::from_millis(300);
        while Instant::now() < end {
            let Ok((at, v)) = rx.recv_timeout(Duration::from_millis(20)) else { continue };
            let zero = v.iter().all(|x| *x == 0.0);
            match (first_zero, zero) {
                (None, true) => first_zero = Some(at),
                (None, false) => {
                    // Only a request already on its way when the abort was sent may precede the
                    // stop: published within 10 ms of sending it (the server's receive time on a loaded machine).
                    assert!(
                        at.duration_since(sent) < Duration::from_millis(10),
                        "rep {rep}: non-zero velocity {v:?} {:?} after abort",
                        at - sent
                    );
                    in_flight += 1;
                }
                (Some(_), false) => panic!("rep {rep}: non-zero velocity {v:?} after the stop"),
                (Some(_), true) => {}
            }
        }
        let at = first_zero.unwrap_or_else(|| panic!("rep {rep}: no zero velocity within 300 ms of abort"));
        let latency = at.duration_since(sent);
        assert!(latency <= Duration::from_millis(34), "rep {rep}: zero velocity {latency:?} after abort");
        worst = worst.max(latency);
        op.until("the run ends aborted", Duration::from_secs(2), |v| event(v, "abort"));
    }
    eprintln!(
        "abort → zero velocity on the wire: worst {worst:?} over 20 repetitions ({in_flight} requests were already in flight)"
    );
}

/// A client whose downlink is full (it stopped reading; the server's sends to it block) still
/// aborts at once: the server reads a client's messages apart from writing to it.
#[test]
fn a_client_that_does_not_read_still_aborts_at_once() {
    let c = console::start(&[]);
    let watch = console::watch_velocity(&c);
    let rx = &watch.rx;
    let mut op = ws(&c, "erin");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S4"}));
    op.until("running", Duration::from_secs(10), running);
    let mut stalled = console::ws_stalled(&c, "stalled");
    // Camera frames (tens of KiB each, 15–30 a second) fill its 4 KiB window and then the
    // server's socket buffer, which grows to about 3 MiB here (`ss -tn` showed 2.8 MB queued after
    // 6–7 s in a release build); from then on the server's sends to it block.
    let end = Instant::now() + Duration::from_secs(12);
    while Instant::now() < end {
        op.send(&json!({"type": "heartbeat"}));
        op.next(Duration::from_millis(100));
    }
    assert!(
        op.until("a tick", Duration::from_secs(1), |v| is(v, "tick"))["state"] == "running",
        "the run is still going"
    );
    wait_until_moving(rx, "stalled client");
    let sent = Instant::now();
    stalled.send(tungstenite::Message::text(json!({"type": "abort"}).to_string())).unwrap();
    let mut stopped = None;
    while sent.elapsed() < Duration::from_secs(2) {
        if let Ok((at, v)) = rx.recv_timeout(Duration::from_millis(20))
            && v.iter().all(|x| *x == 0.0)
        {
            stopped = Some(at.duration_since(sent));
            break;
        }
    }
    let stopped = stopped.expect("no zero velocity within 2 s of the stalled client's abort");
    assert!(stopped < Duration::from_millis(100), "zero velocity {stopped:?} after the stalled client's abort");
    let e = op.until("the run ends aborted", Duration::from_secs(2), |v| event(v, "abort"));
    assert!(e["source"].as_str().unwrap().contains("stalled"), "{e}");
    // The premise: the server was blocked sending to it. Once it reads again, the ticks the
    // server could not send while blocked are counted as lagged (the tick queue holds ~2 s).
    stalled.get_ref().set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let end = Instant::now() + Duration::from_secs(3);
    while Instant::now() < end {
        let _ = stalled.read();
    }
    let (_, _, metrics) = console::get_bytes(&c, "/metrics");
    let metrics = String::from_utf8(metrics).unwrap();
    let lagged: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("stageact_ws_lagged_messages_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no stageact_ws_lagged_messages_total in /metrics:\n{metrics}"));
    assert!(lagged > 0.0, "the stalled client's sends never blocked (no lagged ticks); the test proves nothing");
    eprintln!("a stalled client's abort → zero velocity on the wire: {stopped:?} ({lagged} ticks lagged)");
}

#[test]
fn losing_the_heartbeat_pauses_and_stale_state_faults() {
    let cfg = console::config("heartbeat", "[safety]\nheartbeat_timeout = 400\n");
    let c = console::start(&["--config", &cfg]);
    let mut op = ws(&c, "dave");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start"}));
    op.until("running", Duration::from_secs(10), running);
    // Stop heartbeating: read without sending anything.
    let end = Instant::now() + Duration::from_secs(3);
    let mut paused = None;
    while Instant::now() < end && paused.is_none() {
        if let Some(v) = op.next(Duration::from_millis(50))
            && event(&v, "pause")
        {
            paused = Some(v);
        }
    }
    let paused = paused.expect("a pause event after the heartbeat stopped");
    assert_eq!(paused["source"], "watchdog");
    assert!(paused["detail"].as_str().unwrap().contains("heartbeat"), "{paused}");

    op.send(&json!({"type": "resume"}));
    op.until("running again", Duration::from_secs(2), running);
    c.sim().unwrap().set_link_down(true);
    let fault = op.until("a fault", Duration::from_secs(2), |v| event(v, "fault"));
    assert!(fault["detail"].as_str().unwrap().contains("robot state"), "{fault}");
    // A status snapshot taken before the fault may still be in flight: wait for the new one.
    let s =
        op.until("status: finished", Duration::from_secs(2), |v| is(v, "status") && v["run"]["state"] == "finished");
    assert_eq!(s["run"]["end"]["result"], "faulted");
}

#[test]
fn a_model_that_emits_nan_aborts_the_run() {
    let model = stageact_policy::fixtures_dir().join("stageact_nan.onnx");
    let c = console::start(&["--model", model.to_str().unwrap()]);
    let mut op = ws(&c, "erin");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start"}));
    op.until("running with actions", Duration::from_secs(10), |v| {
        running(v) && v["action"].as_array().is_some_and(|a| !a.is_empty())
    });
    // This test model emits NaN for every action while S5 is given.
    op.send(&json!({"type": "prompt_stage", "stage": "S5"}));
    let e = op.until("the abort", Duration::from_secs(5), |v| event(v, "abort"));
    assert_eq!(e["source"], "safety");
    assert!(e["detail"].as_str().unwrap().contains("not finite"), "{e}");
}

#[test]
fn only_the_lease_holder_starts_and_prompts_and_viewers_can_abort() {
    let c = console::start(&[]);
    let mut a = ws(&c, "holder");
    let mut b = ws(&c, "viewer");
    a.send(&json!({"type": "acquire_control"}));
    a.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    b.send(&json!({"type": "start"}));
    let e = b.until("refused start", Duration::from_secs(2), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("holder holds control"), "{e}");
    a.send(&json!({"type": "start"}));
    a.until("running", Duration::from_secs(10), running);
    b.send(&json!({"type": "prompt_stage", "stage": "S3"}));
    assert!(is(&b.until("refused prompt", Duration::from_secs(2), |v| is(v, "error")), "error"));
    b.send(&json!({"type": "acquire_control"}));
    let e = b.until("refused acquire", Duration::from_secs(2), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().starts_with("acquire_control: holder holds control"), "{e}");
    // A malformed message gets an error naming it, and the connection stays up.
    b.send(&json!({"type": "launch_rockets"}));
    let e = b.until("an error for the unknown type", Duration::from_secs(2), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("unknown variant `launch_rockets`"), "{e}");
    b.send(&json!({"type": "abort"}));
    let e = a.until("the viewer's abort", Duration::from_secs(2), |v| event(v, "abort"));
    assert_eq!(e["source"], "operator:viewer");
    // Taking control is explicit and announced to everyone.
    b.send(&json!({"type": "take_control"}));
    let e = a.until("the takeover", Duration::from_secs(2), |v| event(v, "control"));
    assert!(e["detail"].as_str().unwrap().contains("viewer took control from holder"), "{e}");
}

#[test]
fn every_route_but_healthz_needs_the_token_and_websockets_check_the_origin() {
    let c = console::start(&[]);
    assert_eq!(http(&c, "GET", "/healthz", &[], "").0, 200);
    for path in ["/", "/api/status", "/api/model", "/metrics", "/ws"] {
        assert_eq!(http(&c, "GET", path, &[], "").0, 401, "{path}");
    }
    assert_eq!(http(&c, "GET", "/api/status?token=wrong", &[], "").0, 401);
    let bearer = format!("Bearer {}", c.token());
    let (code, body) = http(&c, "GET", "/api/status", &[("Authorization", &bearer)], "");
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"loop\""), "{body}");
    let (code, body) = http(&c, "GET", "/metrics", &[("Authorization", &bearer)], "");
    assert_eq!(code, 200);
    assert!(body.contains("stageact_ticks_total"), "{body}");
    // REST commands: bad JSON is a 400 naming the problem; a refused command is a 409.
    let (code, body) = http(&c, "POST", "/api/commands", &[("Authorization", &bearer)], "{\"type\":");
    assert_eq!(code, 400, "{body}");
    let (code, body) = http(&c, "POST", "/api/commands", &[("Authorization", &bearer)], r#"{"type":"start"}"#);
    assert_eq!(code, 409, "{body}");
    assert!(body.contains("acquire control first"), "{body}");
    let (code, _) = http(&c, "POST", "/api/commands", &[("Authorization", &bearer)], r#"{"type":"acquire_control"}"#);
    assert_eq!(code, 200);
    // A WebSocket upgrade from another site is refused.
    let key = "dGhlIHNhbXBsZSBub25jZQ==";
    let path = format!("/ws?token={}", c.token());
    let upgrade = [
        ("Upgrade", "websocket"),
        ("Connection", "Upgrade"),
        ("Sec-WebSocket-Version", "13"),
        ("Sec-WebSocket-Key", key),
    ];
    let mut evil = upgrade.to_vec();
    evil.push(("Origin", "http://evil.example"));
    assert_eq!(http(&c, "GET", &path, &evil, "").0, 403);
}

/// The attack of issue 22, as an HTML form on another local page sends it: the browser's cookie,
/// `text/plain`, a foreign `Origin` — refused at each step, nothing starts; the console's own page
/// (the cookie with its own Origin, JSON) and scripts (Authorization, no Origin) still work.
#[test]
fn a_cross_site_form_cannot_take_control_or_start_the_robot() {
    let c = console::start(&[]);
    let cookie = format!("stageact_token={}", c.token());
    let own = format!("http://{}", c.addr());
    let attacks: [&[(&str, &str)]; 4] = [
        &[("Cookie", &cookie), ("Content-Type", "text/plain"), ("Origin", "http://127.0.0.1:3000")],
        &[("Cookie", &cookie), ("Content-Type", "application/json"), ("Origin", "http://127.0.0.1:3000")],
        &[("Cookie", &cookie), ("Content-Type", "text/plain"), ("Origin", &own)],
        &[("Cookie", &cookie), ("Content-Type", "application/json"), ("Sec-Fetch-Site", "same-site")],
    ];
    for headers in attacks {
        for body in [r#"{"type":"acquire_control"}"#, r#"{"type":"start","stage_source":"oracle","a":"="}"#] {
            let (code, reply) = http(&c, "POST", "/api/commands", headers, body);
            assert_eq!(code, 403, "{headers:?} {body}: {reply}");
            assert!(reply.starts_with("403: "), "the reason is given: {reply}");
        }
    }
    let (_, status) = api(&c, "GET", "/api/status", "");
    assert!(status["run"].is_null(), "nothing started: {status}");
    // The page's own request and a script's are served.
    let page = [("Cookie", cookie.as_str()), ("Origin", own.as_str()), ("Sec-Fetch-Site", "same-origin")];
    let (code, reply) = http(&c, "POST", "/api/commands", &page, r#"{"type":"acquire_control"}"#);
    assert_eq!(code, 200, "{reply}");
    let bearer = format!("Bearer {}", c.token());
    let (code, reply) = http(&c, "POST", "/api/commands", &[("Authorization", &bearer)], r#"{"type":"heartbeat"}"#);
    assert_eq!(code, 200, "{reply}");
}

/// DNS rebinding (issue 22): a request whose `Host` names another server is refused, for REST,
/// the page and the WebSocket alike, even with the token; the console's own names are served. The
/// page opened with `?token=` sets the cookie and redirects to itself without the token, and every
/// answer carries the security headers (CSP without inline script, no framing, nosniff, no referrer).
#[test]
fn foreign_hosts_are_refused_the_token_leaves_the_url_and_answers_carry_the_security_headers() {
    let c = console::start(&["--allowed-host", "g1-console.lab"]);
    let bearer = format!("Bearer {}", c.token());
    let port = c.addr().port();
    let ws_key = [("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Version", "13")];
    for host in [format!("rebind.example:{port}"), format!("127.0.0.2:{port}"), "localhost.evil.example".into()] {
        for path in ["/api/status", "/", "/healthz"] {
            let (code, reply) = http(&c, "GET", path, &[("Host", &host), ("Authorization", &bearer)], "");
            assert_eq!(code, 403, "{host} {path}: {reply}");
            assert!(reply.contains("--allowed-host"), "{reply}");
        }
        let mut upgrade = ws_key.to_vec();
        upgrade.extend([("Host", host.as_str()), ("Sec-WebSocket-Key", "dGhlIHNhbXBsZSBub25jZQ==")]);
        let path = format!("/ws?token={}", c.token());
        assert_eq!(http(&c, "GET", &path, &upgrade, "").0, 403, "{host}: WebSocket");
        let (code, _) = http(
            &c,
            "POST",
            "/api/commands",
            &[("Host", &host), ("Authorization", &bearer)],
            r#"{"type":"acquire_control"}"#,
        );
        assert_eq!(code, 403, "{host}: a command");
    }
    for host in [c.addr().to_string(), format!("localhost:{port}"), format!("G1-Console.lab:{port}")] {
        let (code, reply) = http(&c, "GET", "/api/status", &[("Host", &host), ("Authorization", &bearer)], "");
        assert_eq!(code, 200, "{host}: {reply}");
    }
    let (_, status) = api(&c, "GET", "/api/status", "");
    assert!(status["control"]["holder"].is_null() && status["run"].is_null(), "{status}");

    // The page with ?token=: 303 to the same page without it, the cookie set; the page by cookie.
    let (code, head, _) = console::http_raw(&c, "GET", &format!("/?name=alice&token={}", c.token()), &[], "");
    assert_eq!(code, 303, "{head}");
    let lower = head.to_ascii_lowercase();
    assert!(lower.contains("\r\nlocation: /?name=alice\r\n"), "{head}");
    assert!(lower.contains(&format!("set-cookie: stageact_token={}; httponly; samesite=strict", c.token())), "{head}");
    let cookie = format!("stageact_token={}", c.token());
    let (code, head, body) = console::http_raw(&c, "GET", "/?name=alice", &[("Cookie", &cookie)], "");
    assert_eq!(code, 200, "{head}");
    assert!(String::from_utf8_lossy(&body).contains("StageACT Console"));
    let lower = head.to_ascii_lowercase();
    for h in [
        "content-security-policy: default-src 'none'; script-src 'self';",
        "frame-ancestors 'none'",
        "x-frame-options: deny",
        "x-content-type-options: nosniff",
        "referrer-policy: no-referrer",
        "cross-origin-resource-policy: same-origin",
    ] {
        assert!(lower.contains(h), "the page lacks {h:?}: {head}");
    }
    assert!(!lower.contains("unsafe-inline") && !lower.contains("set-cookie"), "{head}");
    // Refusals carry them too.
    let (code, head, _) = console::http_raw(&c, "GET", "/api/status", &[], "");
    assert_eq!(code, 401);
    assert!(head.to_ascii_lowercase().contains("x-content-type-options: nosniff"), "{head}");
}

/// `--tls-cert/--tls-key` (issue 22): the console speaks HTTPS with the given certificate (a
/// self-signed one here, trusted by the client), the cookie is `Secure`, plain HTTP on the port
/// gets no answer, and a bad certificate file is refused at start, by name.
#[test]
fn the_console_serves_https_with_the_given_certificate() {
    use std::io::{Read as _, Write as _};
    let dir = stageact_tests::scratch_dir("tls");
    let generated = rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, generated.cert.pem()).unwrap();
    std::fs::write(&key, generated.signing_key.serialize_pem()).unwrap();
    let (cert_s, key_s) = (cert.display().to_string(), key.display().to_string());

    let bad = dir.join("bad.pem");
    std::fs::write(&bad, "-----BEGIN NOTHING-----\n").unwrap();
    let bad_s = bad.display().to_string();
    let cli = <stageact_server::cli::Cli as clap::Parser>::parse_from([
        "stageact",
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--tls-cert",
        &bad_s,
        "--tls-key",
        &key_s,
    ]);
    let stageact_server::cli::Command::Serve(args) = cli.command else { panic!("serve") };
    let e = stageact_server::cli::serve::Console::start(&args).unwrap_err().to_string();
    assert!(e.contains("--tls-cert") && e.contains("bad.pem"), "{e}");

    let c = console::start(&["--tls-cert", &cert_s, "--tls-key", &key_s]);
    assert!(c.url().starts_with("https://"), "{}", c.url());
    let mut roots = rustls::RootCertStore::empty();
    roots.add(generated.cert.der().clone()).unwrap();
    #[allow(deprecated)] // ring: no post-quantum key exchange, as the server (http/tls.rs)
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let conn = rustls::ClientConnection::new(std::sync::Arc::new(config), name).unwrap();
    let tcp = std::net::TcpStream::connect(c.addr()).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut tls = rustls::StreamOwned::new(conn, tcp);
    let req = format!("GET /?token={} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n", c.token());
    tls.write_all(req.as_bytes()).unwrap();
    let mut reply = Vec::new();
    let _ = tls.read_to_end(&mut reply); // the server may close without close_notify
    let reply = String::from_utf8_lossy(&reply);
    assert!(reply.starts_with("HTTP/1.1 303"), "{reply}");
    assert!(reply.to_ascii_lowercase().contains("samesite=strict; path=/; secure"), "{reply}");

    let (code, _) = http(&c, "GET", "/healthz", &[], "");
    assert_ne!(code, 200, "plain HTTP on the TLS port");
    drop(c);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The config file's `[bridge]` table reaches the wire: a joint's gains given there are what
/// `rt/arm_sdk` carries once a run engages the arms (watched from a third Zenoh session, as the
/// robot receives them); a table that would leave a joint limp is refused at start, by name.
#[test]
fn the_bridge_table_sets_the_gains_on_the_wire_and_a_limp_joint_is_refused() {
    use stageact_server::robot::{AnyMessage, MessageType, joints::BODY};
    use zenoh::Wait as _;
    let bad = console::config("bridge-bad", "[bridge.gains]\nwaist = { kp = 0 }\n");
    let cli = <stageact_server::cli::Cli as clap::Parser>::parse_from([
        "stageact",
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--config",
        &bad,
    ]);
    let stageact_server::cli::Command::Serve(args) = cli.command else { panic!("serve") };
    let e = stageact_server::cli::serve::Console::start(&args).unwrap_err().to_string();
    assert!(e.contains("[bridge.gains] waist.kp: expected 0 < kp ≤ 500, found 0"), "{e}");

    let good = console::config(
        "bridge-good",
        "[bridge]\narm_ramp_up = 300\n[bridge.gains]\nleft_elbow = { kp = 55, kd = 2.5 }\n",
    );
    let c = console::start(&["--config", &good]);
    let elbow = BODY.iter().position(|j| j.name == "left_elbow").unwrap();
    let session = stageact_server::bridge::SessionOptions::connect_to(c.sim_endpoint().unwrap()).open().unwrap();
    let (tx, rx) = std::sync::mpsc::sync_channel(1024);
    let _sub = session
        .declare_subscriber("rt/arm_sdk")
        .callback(move |s| {
            if let Ok(AnyMessage::LowCmd(cmd)) = AnyMessage::decode(MessageType::LowCmd, &s.payload().to_bytes(), true)
            {
                let _ = tx.try_send((cmd.motor_cmd[29].q, cmd.motor_cmd[elbow].kp, cmd.motor_cmd[elbow].kd));
            }
        })
        .wait()
        .unwrap();
    let mut op = ws(&c, "erin");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S1"}));
    op.until("running", Duration::from_secs(10), running);
    let (weight, kp, kd) = std::iter::from_fn(|| rx.recv_timeout(Duration::from_secs(2)).ok())
        .find(|(w, _, _)| *w > 0.99)
        .expect("rt/arm_sdk at weight 1");
    assert_eq!((kp, kd), (55.0, 2.5), "left_elbow's gains at weight {weight}");
}

/// The Unitree remote's stop chord (L2+B) in a `rt/lowstate` aborts a running run at once, with
/// no browser involved: the bridge stops the robot from its state callback and the loop ends the
/// run as aborted by the remote. (The chord comes from a Zenoh session on the simulator's endpoint,
/// publishing a state sample as the robot would.)
#[test]
fn the_remote_stop_chord_aborts_the_run_without_the_browser() {
    use stageact_server::robot::{LowState, Message as _};
    use zenoh::Wait as _;
    let c = console::start(&[]);
    let watch = console::watch_velocity(&c);
    let mut op = ws(&c, "dave");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "constant", "stage": "S4"}));
    op.until("running", Duration::from_secs(10), running);
    wait_until_moving(&watch.rx, "before the chord");
    let session = stageact_server::bridge::SessionOptions::connect_to(c.sim_endpoint().unwrap()).open().unwrap();
    let mut s = LowState { mode_machine: 5, ..LowState::default() };
    s.wireless_remote[2] = 0x20; // L2
    s.wireless_remote[3] = 0x02; // B
    let mut chord = Vec::new();
    s.encode_with_crc(&mut chord);
    // Held as a real remote's chord is: in every state sample for a while (a fresh session's
    // first samples may go out before its routes exist).
    let publisher = session.declare_publisher("rt/lowstate").wait().unwrap();
    let holding = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let hold = std::sync::Arc::clone(&holding);
    let presser = std::thread::Builder::new()
        .name("remote-chord".into())
        .spawn(move || {
            while hold.load(std::sync::atomic::Ordering::Relaxed) {
                publisher.put(chord.clone()).wait().unwrap();
                std::thread::sleep(Duration::from_millis(5));
            }
        })
        .unwrap();
    let sent = Instant::now();
    let e = op.until("the abort", Duration::from_secs(5), |v| event(v, "abort"));
    holding.store(false, std::sync::atomic::Ordering::Relaxed);
    presser.join().unwrap();
    assert!(e["detail"].as_str().unwrap().contains("L2+B"), "{e}");
    assert_eq!(e["source"], "remote", "{e}");
    let (at, _) = std::iter::from_fn(|| watch.rx.recv_timeout(Duration::from_millis(500)).ok())
        .find(|(_, v)| v.iter().all(|x| *x == 0.0))
        .expect("a zero SetVelocity after the chord");
    let after = at.saturating_duration_since(sent);
    assert!(after < Duration::from_secs(2), "stopped {after:?} after the chord");
}

/// A client at the documented limit — a heartbeat for nearly every message it receives, 45
/// messages/s, inside the 50/s allowed — prompting a stage once a second: every prompt takes
/// effect within a few ticks, however long the chatter goes on. (When the reader waited for the
/// loop's answer to each message, one connection was served about 30 messages/s: the backlog grew
/// by 15 a second and the eighth prompt landed seconds late.)
#[test]
fn prompts_from_a_client_at_the_rate_limit_never_queue_behind_its_heartbeats() {
    let c = console::start(&[]);
    let mut op = ws(&c, "erin");
    op.send(&json!({"type": "acquire_control"}));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    op.until("running", Duration::from_secs(10), running);
    let mut last_tick = 0u64;
    let mut lags = Vec::new();
    let mut waiting: Option<(u64, &str, Instant)> = None;
    let mut current = String::new();
    let start = Instant::now();
    let mut next_beat = start;
    let mut next_prompt = start + Duration::from_millis(500);
    let mut n = 0;
    while start.elapsed() < Duration::from_secs(9) {
        let now = Instant::now();
        if now >= next_beat {
            op.send(&json!({"type": "heartbeat"}));
            next_beat += Duration::from_micros(1_000_000 / 45);
        }
        if now >= next_prompt && waiting.is_none() && !current.is_empty() {
            // Always a stage other than the current one, so that every prompt is a change.
            let stage = if current == "S2" { "S3" } else { "S2" };
            op.send(&json!({"type": "prompt_stage", "stage": stage}));
            waiting = Some((last_tick, stage, now));
            next_prompt += Duration::from_secs(1);
            n += 1;
        }
        if let Some((_, stage, at)) = waiting {
            assert!(at.elapsed() < Duration::from_secs(3), "prompt {n} ({stage}) not in effect after 3 s: {lags:?}");
        }
        let Some(v) = op.next(Duration::from_millis(2)) else { continue };
        if is(&v, "tick") {
            last_tick = last_tick.max(v["tick"].as_u64().unwrap_or(0));
            if let Some(st) = v["stage"].as_str() {
                current = st.to_owned();
            }
        }
        if let Some((sent_at, stage, _)) = waiting
            && event(&v, "stage_change")
            && v["stage"] == stage
            && v["source"] == "operator:erin"
        {
            lags.push(v["tick"].as_u64().unwrap().saturating_sub(sent_at));
            waiting = None;
        }
        if is(&v, "error") {
            panic!("a message at the allowed rate was refused: {v}");
        }
    }
    assert!(lags.len() >= 7, "prompts that took effect: {lags:?}");
    // Ticks between the last tick this client had seen when it prompted and the tick of the
    // stage change: 1–2 on an idle machine; the bound leaves room for a loaded CI runner.
    let worst = *lags.iter().max().unwrap();
    eprintln!("prompt → stage change, ticks, over {} prompts at 45 messages/s: {lags:?}", lags.len());
    assert!(worst <= 6, "a prompt waited {worst} ticks behind heartbeats: {lags:?}");
}

/// A robot whose locomotion controller is not walking (here FSM 1, damping) is not driven: `start`
/// is refused naming the FSM; the same console with the walking FSM (500, the default) starts.
#[test]
fn start_is_refused_unless_the_locomotion_fsm_walks() {
    let c = console::start(&["--sim-fsm", "1"]);
    let mut op = ws(&c, "frank");
    op.send(&json!({"type": "acquire_control"}));
    op.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    // Wait for the simulator's first rt/sportmodestate (10 Hz), then ask.
    std::thread::sleep(Duration::from_millis(500));
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    let e = op.until("the refusal", Duration::from_secs(5), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("locomotion FSM is 1"), "{e}");
    let (_, status) = api(&c, "GET", "/api/status", "");
    assert!(status["run"].is_null(), "{status}");
}

#[test]
fn the_operator_switches_models_while_idle_and_every_client_gets_the_new_model() {
    let dir = stageact_tests::scratch_dir("model-dir");
    let fixture = stageact_policy::fixtures_dir().join("stageact_hist2.onnx");
    std::fs::copy(&fixture, dir.join("hist2.onnx")).unwrap();
    std::fs::write(dir.join("junk.onnx"), b"not a model").unwrap();
    let dir_arg = dir.display().to_string();
    let c = console::start(&["--model-dir", &dir_arg]);
    let mut op = ws(&c, "alice");
    let mut viewer = ws(&c, "bob");
    let hello = op.next(Duration::from_secs(5)).expect("hello");
    assert_eq!(hello["model"]["name"], "stageact_door", "{hello}");
    let names: Vec<&str> = hello["models"].as_array().unwrap().iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["stageact_door", "act_door", "hist2", "junk"], "{}", hello["models"]);
    assert_eq!(hello["models"][0]["current"], true);
    assert_eq!(hello["models"][1]["num_stages"], 0);
    assert_eq!(hello["models"][2]["history"], 2);
    assert!(hello["models"][3]["error"].as_str().unwrap().contains("junk.onnx"), "{}", hello["models"][3]);

    // Only the lease holder switches, and only to a model that is on offer and loads.
    viewer.next(Duration::from_secs(5)).expect("bob's hello");
    viewer.send(&json!({"type": "select_model", "name": "act_door"}));
    let e = viewer.until("refused switch", Duration::from_secs(2), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("select_model: acquire control first"), "{e}");
    op.send(&json!({"type": "acquire_control"}));
    op.until("the lease", Duration::from_secs(5), |v| event(v, "control"));
    op.send(&json!({"type": "select_model", "name": "nope"}));
    let e = op.until("unknown model", Duration::from_secs(2), |v| is(v, "error"));
    assert!(
        e["message"].as_str().unwrap().contains("no model named \"nope\" (there are: stageact_door, act_door"),
        "{e}"
    );
    op.send(&json!({"type": "select_model", "name": "junk"}));
    let e = op.until("broken model", Duration::from_secs(10), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("junk.onnx"), "{e}");

    // The switch: an event, then a new hello for everyone, with the baseline's contract.
    op.send(&json!({"type": "select_model", "name": "act_door"}));
    let e = op.until("model_changed", Duration::from_secs(10), |v| event(v, "model_changed"));
    assert_eq!(e["source"], "operator:alice");
    assert!(e["detail"].as_str().unwrap().contains("act_door: a baseline without a stage input"), "{e}");
    for client in [&mut op, &mut viewer] {
        let h = client.until("a new hello", Duration::from_secs(2), |v| is(v, "hello"));
        assert_eq!((h["model"]["name"].as_str(), h["model"]["num_stages"].as_u64()), (Some("act_door"), Some(0)));
        assert!(h["models"].as_array().unwrap().iter().any(|m| m["name"] == "act_door" && m["current"] == true));
    }
    assert_eq!(api(&c, "GET", "/api/model", "").1["name"], "act_door");

    // A run with it is recorded as the baseline's; no switch while it runs.
    op.send(&json!({"type": "start", "stage_source": "oracle"}));
    let started = op.until("run_started", Duration::from_secs(5), |v| event(v, "run_started"));
    let id = started["run"].as_u64().unwrap();
    op.until("running", Duration::from_secs(10), running);
    op.send(&json!({"type": "select_model", "name": "stageact_door"}));
    let e = op.until("refused mid-run", Duration::from_secs(2), |v| is(v, "error"));
    assert!(e["message"].as_str().unwrap().contains("switch models when it has finished"), "{e}");
    op.until("ticks with the baseline's actions", Duration::from_secs(5), |v| {
        running(v) && v["action"].as_array().is_some_and(|a| a.len() == 32)
    });
    op.send(&json!({"type": "abort"}));
    op.until("run_finished", Duration::from_secs(3), |v| event(v, "run_finished"));
    let end = Instant::now() + Duration::from_secs(10);
    let summary = loop {
        let (code, s) = api(&c, "GET", &format!("/api/runs/{id}"), "");
        if code == 200 && s["status"] != "recording" {
            break s;
        }
        assert!(Instant::now() < end, "run {id} not closed: {s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(summary["model"]["name"], "act_door", "{}", summary["model"]);
    assert!(summary["model"]["stage_names"].as_array().unwrap().is_empty(), "{}", summary["model"]);

    // And back, once the run has finished.
    op.send(&json!({"type": "select_model", "name": "stageact_door"}));
    op.until("model_changed back", Duration::from_secs(10), |v| event(v, "model_changed"));
    let h = op.until("the hello", Duration::from_secs(2), |v| is(v, "hello"));
    assert_eq!(h["model"]["num_stages"], 5);
}
