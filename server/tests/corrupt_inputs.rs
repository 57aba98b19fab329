//! Property tests over what comes from outside: client messages (WebSocket text and REST bodies,
//! one parser), camera payloads (the image server's header and the JPEG), and recorded MCAP files
//! truncated or corrupted (a disk filled mid-write, a copy cut short). Thousands of cases in all,
//! bounded: nothing panics, and every refusal says what it refused. The CDR decoders have theirs
//! in `robot/tests/cdr_vectors.rs`; `robot/fuzz` keeps the cargo-fuzz target.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use proptest::prelude::*;
use stageact_server::camera::{CameraLayout, FrameDecoder, split_header};
use stageact_server::protocol::ClientMessage;
use stageact_server::record::read;

/// Valid client messages of every kind, to mutate.
const MESSAGES: &[&str] = &[
    r#"{"type":"heartbeat"}"#,
    r#"{"type":"acquire_control"}"#,
    r#"{"type":"start","stage_source":"sequence","sequence":["S1","S4","S5"],"advance":"oracle","episode_seed":3,"door":"no_latch"}"#,
    r#"{"type":"prompt_stage","stage":"S3"}"#,
    r#"{"type":"mark_outcome","success":false,"failed_stage":"S2","note":"slipped"}"#,
    r#"{"type":"abort"}"#,
];

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8, u8)]) -> Vec<u8> {
    for &(at, op, value) in edits {
        if bytes.is_empty() {
            bytes.push(value);
            continue;
        }
        let i = at % bytes.len();
        match op % 3 {
            0 => bytes[i] = value,
            1 => {
                bytes.remove(i);
            }
            _ => bytes.insert(i, value),
        }
    }
    bytes
}

/// A short real recording: one lockstep episode of the bundled model, recorded (made once).
fn recording() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("stageact-corrupt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = Command::new(env!("CARGO_BIN_EXE_stageact"))
            .args(["eval", "--n", "1", "--timeout", "1.5", "--jobs", "1", "--record"])
            .arg(&dir)
            .output()
            .unwrap();
        assert!(out.status.success(), "eval --record: {}", String::from_utf8_lossy(&out.stderr));
        let mcap = dir.join("runs/1/run.mcap");
        let d = read::run_data(&mcap).unwrap();
        assert!(d.ticks.len() >= 30 && !d.recovery_mode, "a complete recording: {} ticks", d.ticks.len());
        mcap
    })
}

fn jpeg() -> &'static [u8] {
    static J: OnceLock<Vec<u8>> = OnceLock::new();
    J.get_or_init(|| {
        let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 77]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode_image(&img).unwrap();
        out
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, ..ProptestConfig::default() })]

    /// Any text a client sends: a message, or an error that names what is wrong.
    #[test]
    fn client_messages_parse_or_say_why(which in 0..MESSAGES.len(), edits in proptest::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 0..6)) {
        let bytes = mutate(MESSAGES[which].as_bytes().to_vec(), &edits);
        match serde_json::from_slice::<ClientMessage>(&bytes) {
            Ok(m) => prop_assert!(!m.kind().is_empty()),
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    /// Camera payloads: the header is found or not, and a bad JPEG is an error naming the frame.
    #[test]
    fn camera_payloads_decode_or_say_why(
        header in any::<bool>(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 0..8),
        head_columns in prop_oneof![Just(None), (1usize..200).prop_map(Some)],
    ) {
        let mut payload = Vec::new();
        if header {
            payload.extend(1_700_000_000.5f64.to_le_bytes());
            payload.extend(9u32.to_le_bytes());
        }
        payload.extend_from_slice(jpeg());
        let payload = mutate(payload, &edits);
        let (_, body) = split_header(&payload);
        let mut out = Vec::new();
        let layout = CameraLayout { head_columns, ..CameraLayout::default() };
        match FrameDecoder::new(layout).decode(body, &mut out) {
            Ok(d) => prop_assert_eq!(out.len(), d.width * d.height * 3),
            Err(e) => prop_assert!(e.contains("camera frame"), "{}", e),
        }
    }
}

proptest! {
    // Each case reads a copy of a ~1 MB recording: fewer cases, still every kind of damage.
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    /// A recording cut short or with bytes flipped: the reader, the frame lookup and crash
    /// recovery return data or an error — never a panic, never an unbounded allocation (a corrupt
    /// chunk length once made the mcap reader ask for 3.5 EB, which aborts the console).
    #[test]
    fn damaged_recordings_read_or_say_why(
        cut in 0.0f64..1.0,
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        truncate in any::<bool>(),
    ) {
        let original = std::fs::read(recording()).unwrap();
        let mut bytes = original.clone();
        if truncate {
            bytes.truncate((cut * original.len() as f64) as usize);
        }
        for &(at, v) in &flips {
            if !bytes.is_empty() {
                let i = at % bytes.len();
                bytes[i] ^= v | 1;
            }
        }
        let path = std::env::temp_dir().join(format!("stageact-damaged-{}-{}.mcap", std::process::id(), rand_suffix(&flips, cut)));
        std::fs::write(&path, &bytes).unwrap();
        let read = read::run_data(&path);
        if let Err(e) = &read {
            prop_assert!(!e.is_empty());
        }
        let _ = read::frame_near(&path, 0, 0.5);
        // Crash recovery at start rewrites such a file: it must fail or succeed, not abort.
        let kept = path.with_extension("mcap.kept");
        if let Err(e) = read::rewrite_recovered(&path, &kept) {
            prop_assert!(!e.is_empty());
        }
        let _ = std::fs::remove_file(&path);
        let _ = std::fs::remove_file(&kept);
        let _ = std::fs::remove_file(path.with_extension("mcap.recovering"));
    }
}

fn rand_suffix(flips: &[(usize, u8)], cut: f64) -> u64 {
    flips.iter().fold(cut.to_bits(), |h, &(a, b)| h.rotate_left(7) ^ a as u64 ^ u64::from(b))
}
