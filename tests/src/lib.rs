//! Shared harness for the end-to-end tests in `tests/e2e/`.

use std::path::PathBuf;

/// A fresh, empty scratch directory for one test, unique per process.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stageact-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("create {}: {e}", dir.display()));
    dir
}

/// The console as the end-to-end tests run it: in-process, on `127.0.0.1:<free port>`, with the
/// built-in simulator over Zenoh, and clients that speak to it as a browser or a script would.
#[allow(clippy::unwrap_used)] // A test harness: a panic is how it reports a failure.
pub mod console {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::sync::{Mutex, MutexGuard};
    use std::time::{Duration, Instant};

    use clap::Parser;
    use serde_json::Value;
    use stageact_server::cli::serve::Console;
    use stageact_server::cli::{Cli, Command};
    use tungstenite::Message;
    use tungstenite::stream::MaybeTlsStream;

    /// One console at a time: each runs a simulator with a rendering camera, and two cores do
    /// not hold several at 30 Hz.
    static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

    /// A running console; the next test's console waits until this one is dropped.
    pub struct Running {
        console: Option<Console>,
        _turn: MutexGuard<'static, ()>,
    }

    impl std::ops::Deref for Running {
        type Target = Console;
        fn deref(&self) -> &Console {
            self.console.as_ref().expect("running")
        }
    }

    impl Drop for Running {
        fn drop(&mut self) {
            drop(self.console.take());
        }
    }

    /// Starts a console with `extra` flags after `serve --bind 127.0.0.1:0`; runs are recorded
    /// into a fresh scratch directory unless `extra` names a `--data-dir`.
    pub fn start(extra: &[&str]) -> Running {
        let turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut argv = vec!["stageact", "serve", "--bind", "127.0.0.1:0"];
        let scratch;
        if !extra.contains(&"--data-dir") {
            static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
            let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            scratch = super::scratch_dir(&format!("data-{n}")).display().to_string();
            argv.extend(["--data-dir", scratch.as_str()]);
        }
        argv.extend_from_slice(extra);
        let cli = Cli::parse_from(argv);
        let Command::Serve(args) = cli.command else { panic!("parsed as serve") };
        let console = Console::start(&args).unwrap_or_else(|e| panic!("starting the console: {e:#}"));
        console.wait_ready(Duration::from_secs(20)).unwrap_or_else(|e| panic!("{e:#}"));
        Running { console: Some(console), _turn: turn }
    }

    /// Writes a `--config` TOML file into a scratch directory and returns its path.
    pub fn config(name: &str, toml: &str) -> String {
        let dir = super::scratch_dir(name);
        let path = dir.join("console.toml");
        std::fs::write(&path, toml).unwrap();
        path.display().to_string()
    }

    /// A WebSocket client.
    pub struct Ws {
        socket: tungstenite::WebSocket<MaybeTlsStream<TcpStream>>,
        /// Binary camera frames received so far.
        pub frames: Vec<Vec<u8>>,
        last_heartbeat: Instant,
    }

    /// Connects to `/ws` with the token in the query, as the page does.
    pub fn ws(console: &Console, name: &str) -> Ws {
        // (A `Running` derefs to the console.)
        ws_at(&console.addr().to_string(), console.token(), name)
    }

    /// Connects to `/ws` of the console at `addr` (`host:port`, e.g. a `stageact serve` of another
    /// build) with `token`.
    pub fn ws_at(addr: &str, token: &str, name: &str) -> Ws {
        let url = format!("ws://{addr}/ws?token={token}&name={name}");
        let (socket, _) = tungstenite::connect(url).unwrap_or_else(|e| panic!("connecting the WebSocket: {e}"));
        if let MaybeTlsStream::Plain(s) = socket.get_ref() {
            s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        }
        Ws { socket, frames: Vec::new(), last_heartbeat: Instant::now() }
    }

    /// A WebSocket client with a 4 KiB receive buffer that its test does not read: its downlink
    /// fills within a second of camera frames, so the server's sends to it block, as they do for
    /// a browser on a congested link. Its sends still go through.
    pub fn ws_stalled(console: &Console, name: &str) -> tungstenite::WebSocket<TcpStream> {
        let url = format!("ws://{}/ws?token={}&name={name}", console.addr(), console.token());
        let socket = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
        socket.set_recv_buffer_size(4096).unwrap();
        socket.connect(&console.addr().into()).unwrap();
        let (ws, _) =
            tungstenite::client(url, TcpStream::from(socket)).unwrap_or_else(|e| panic!("WebSocket handshake: {e}"));
        ws
    }

    impl Ws {
        /// Sends a JSON text message.
        pub fn send(&mut self, v: &Value) {
            self.socket.send(Message::text(v.to_string())).unwrap();
        }

        /// The next JSON message within `timeout` (binary frames are kept in `frames`).
        pub fn next(&mut self, timeout: Duration) -> Option<Value> {
            let end = Instant::now() + timeout;
            while Instant::now() < end {
                match self.socket.read() {
                    Ok(Message::Text(t)) => return Some(serde_json::from_str(t.as_str()).unwrap()),
                    Ok(Message::Binary(b)) => self.frames.push(b.to_vec()),
                    Ok(_) => {}
                    Err(tungstenite::Error::Io(e))
                        if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                    Err(e) => panic!("WebSocket read: {e}"),
                }
            }
            None
        }

        /// Reads until `pred` holds for a message (sending a heartbeat every 200 ms), or panics
        /// after `timeout` naming `what`.
        pub fn until(&mut self, what: &str, timeout: Duration, mut pred: impl FnMut(&Value) -> bool) -> Value {
            let end = Instant::now() + timeout;
            let mut recent: Vec<String> = Vec::new();
            while Instant::now() < end {
                if self.last_heartbeat.elapsed() > Duration::from_millis(200) {
                    self.send(&serde_json::json!({"type": "heartbeat"}));
                    self.last_heartbeat = Instant::now();
                }
                if let Some(v) = self.next(Duration::from_millis(50)) {
                    if pred(&v) {
                        return v;
                    }
                    if v["type"] == "status" {
                        recent.retain(|r| !r.starts_with("status"));
                        recent.push(format!("status run={} streams={}", v["run"], v["streams"]));
                    } else if v["type"] != "tick" || recent.iter().all(|r| !r.contains("\"tick\"")) {
                        recent.push(v.to_string().chars().take(400).collect());
                        if recent.len() > 6 {
                            recent.remove(0);
                        }
                    }
                }
            }
            panic!("timed out after {timeout:?} waiting for {what}; last messages:\n{}", recent.join("\n"));
        }
    }

    /// The velocity requests the console puts on `rt/api/sport/request`, watched from a third
    /// Zenoh session on the simulator's endpoint (what the robot would receive), with arrival times.
    pub struct VelocityWatch {
        /// (arrival, velocity) per SetVelocity / StopMove request.
        pub rx: std::sync::mpsc::Receiver<(Instant, [f32; 3])>,
        _sub: zenoh::pubsub::Subscriber<()>,
        _session: zenoh::Session,
    }

    /// Starts watching; the console must run the built-in simulator.
    pub fn watch_velocity(console: &Console) -> VelocityWatch {
        use stageact_server::robot::Message as _;
        use zenoh::Wait as _;
        let endpoint = console.sim_endpoint().expect("the built-in simulator");
        let session = stageact_server::bridge::SessionOptions::connect_to(endpoint).open().unwrap();
        let (tx, rx) = std::sync::mpsc::sync_channel::<(Instant, [f32; 3])>(4096);
        let sub = session
            .declare_subscriber("rt/api/sport/request")
            .callback(move |s| {
                if let Ok(r) = stageact_server::robot::Request::decode(&s.payload().to_bytes())
                    && let Ok((v, _)) = stageact_server::bridge::rpc::parse_set_velocity(&r.parameter)
                {
                    let _ = tx.try_send((Instant::now(), v));
                }
            })
            .wait()
            .unwrap();
        VelocityWatch { rx, _sub: sub, _session: session }
    }

    /// A plain HTTP/1.1 request; returns the status code and the body.
    pub fn http(console: &Console, method: &str, path: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
        let (code, _, body) = http_raw(console, method, path, headers, body);
        (code, String::from_utf8_lossy(&body).into_owned())
    }

    /// [`http`] with the token, returning the status, the response head and the raw body.
    pub fn get_bytes(console: &Console, path: &str) -> (u16, String, Vec<u8>) {
        let auth = format!("Bearer {}", console.token());
        http_raw(console, "GET", path, &[("Authorization", &auth)], "")
    }

    /// [`http`] with the token, the body parsed as JSON.
    pub fn api(console: &Console, method: &str, path: &str, body: &str) -> (u16, Value) {
        api_at(&console.addr().to_string(), console.token(), method, path, body)
    }

    /// [`api`] for the console at `addr` (`host:port`, e.g. a `stageact serve` child) with `token`.
    pub fn api_at(addr: &str, token: &str, method: &str, path: &str, body: &str) -> (u16, Value) {
        let auth = format!("Bearer {token}");
        let (code, _, raw) = http_raw_at(addr, method, path, &[("Authorization", &auth)], body);
        let body = String::from_utf8_lossy(&raw);
        (code, serde_json::from_str(&body).unwrap_or_else(|e| panic!("{method} {path}: not JSON ({e}): {body}")))
    }

    /// A plain HTTP/1.1 request: status, head, body bytes. `Host` is the console's address unless
    /// `headers` name one.
    pub fn http_raw(
        console: &Console,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &str,
    ) -> (u16, String, Vec<u8>) {
        http_raw_at(&console.addr().to_string(), method, path, headers, body)
    }

    /// [`http_raw`] to the console at `addr` (`host:port`).
    pub fn http_raw_at(
        addr: &str,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &str,
    ) -> (u16, String, Vec<u8>) {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut req = format!("{method} {path} HTTP/1.1\r\n");
        if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
            req.push_str(&format!("Host: {addr}\r\n"));
        }
        if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("connection")) {
            req.push_str("Connection: close\r\n");
        }
        for (k, v) in headers {
            req.push_str(&format!("{k}: {v}\r\n"));
        }
        if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("content-type")) {
            req.push_str("Content-Type: application/json\r\n");
        }
        req.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
        s.write_all(req.as_bytes()).unwrap();
        // Read until the server closes or goes quiet (an upgrade refusal may keep the connection).
        let mut raw = Vec::new();
        let mut buf = [0u8; 4096];
        loop {
            match s.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => raw.extend_from_slice(&buf[..n]),
            }
            if raw.windows(4).any(|w| w == b"\r\n\r\n") && s.set_read_timeout(Some(Duration::from_millis(300))).is_err()
            {
                break;
            }
        }
        let split = raw.windows(4).position(|w| w == b"\r\n\r\n").map_or(raw.len(), |i| i + 4);
        let head = String::from_utf8_lossy(&raw[..split]).into_owned();
        let code = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        (code, head, raw[split..].to_vec())
    }
}
