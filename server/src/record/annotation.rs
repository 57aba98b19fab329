//! Stage annotations: an operator's segmentation of a recorded run into stages, marked on the run
//! viewer's timeline and kept beside the recording in `runs/<id>/stages.json` — the MCAP's
//! recorded messages are never rewritten. The LeRobot export (`stageact runs export --format
//! lerobot`) labels each frame with the annotation where a run has one.
//!
//! The file:
//!
//! ```json
//! {"format": 1, "saved_at": "2026-12-18T10:40:00.000Z", "by": "alice",
//!  "segments": [{"stage": "S1", "t": 0.0, "tick": 1}, {"stage": "S2", "t": 2.4, "tick": 73}]}
//! ```
//!
//! Each segment runs from its time to the next one's (the last to the run's end); `t` is seconds
//! since the run started, as the viewer shows it, and `tick` the first control tick at or after
//! `t` (what `/policy/action` messages carry, so a reader labels ticks without converting time).
//! [`annotate`] checks the segments against the run: times in order and within the run, the first
//! at its start, no two neighbours with the same stage.

use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::read::RunData;
use super::store::{StoreError, rfc3339, unix_now, write_atomic};
use crate::stage::Stage;

/// The file inside a run directory.
pub const ANNOTATION_FILE: &str = "stages.json";
/// Its format version.
pub const ANNOTATION_FORMAT: u32 = 1;

/// One stage from `t` on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// The stage.
    pub stage: Stage,
    /// Seconds since the run started.
    pub t: f64,
    /// The first control tick at or after `t` (filled in by [`annotate`]; ignored on input).
    #[serde(default)]
    pub tick: u64,
}

/// A run's annotation as saved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageAnnotation {
    /// [`ANNOTATION_FORMAT`].
    pub format: u32,
    /// When it was saved (RFC 3339).
    pub saved_at: String,
    /// Who saved it (the client's name).
    pub by: String,
    /// The segments, in time order.
    pub segments: Vec<Segment>,
}

/// Reads a run's annotation; `None` when it has none.
pub fn read(run_dir: &Path) -> Result<Option<StageAnnotation>, StoreError> {
    let path = run_dir.join(ANNOTATION_FILE);
    let text = match fs::read_to_string(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        r => r.map_err(|source| StoreError::Io { what: "reading", path: path.clone(), source })?,
    };
    let a: StageAnnotation = serde_json::from_str(&text)
        .map_err(|e| StoreError::BadAnnotation { path: path.clone(), message: e.to_string() })?;
    if a.format != ANNOTATION_FORMAT {
        return Err(StoreError::BadAnnotation {
            path,
            message: format!("format: expected {ANNOTATION_FORMAT}, found {}", a.format),
        });
    }
    Ok(Some(a))
}

/// Checks `segments` against the run's ticks, fills in each one's tick and returns the
/// annotation to save; the message says which segment is wrong and why.
pub fn annotate(data: &RunData, mut segments: Vec<Segment>, by: &str) -> Result<StageAnnotation, String> {
    let Some(last) = data.ticks.last() else {
        return Err("the run has no ticks to annotate".to_owned());
    };
    let first_t = data.ticks[0].t;
    if segments.is_empty() {
        return Err("segments: expected at least one (the stage at the run's start)".to_owned());
    }
    // The viewer's time axis starts at 0; a first segment there covers the ticks before the first one.
    const SLACK: f64 = 1e-6;
    if segments[0].t > first_t + SLACK && segments[0].t > SLACK {
        return Err(format!(
            "segments[0].t: expected the run's start (0 s), found {:.3} s: say which stage the run began in",
            segments[0].t
        ));
    }
    for (i, s) in segments.iter().enumerate() {
        if !s.t.is_finite() || s.t < -SLACK || s.t > last.t + SLACK {
            return Err(format!("segments[{i}].t: expected 0 to {:.3} s (the run's length), found {}", last.t, s.t));
        }
        if i > 0 {
            let prev = &segments[i - 1];
            if s.t <= prev.t {
                return Err(format!(
                    "segments[{i}].t: {:.3} s is not after segments[{}] ({:.3} s)",
                    s.t,
                    i - 1,
                    prev.t
                ));
            }
            if s.stage == prev.stage {
                return Err(format!("segments[{i}]: {} again after segments[{}] (merge them)", s.stage, i - 1));
            }
        }
    }
    for s in &mut segments {
        let at = data.ticks.partition_point(|r| r.t < s.t - SLACK);
        s.tick = data.ticks.get(at).map_or(last.tick + 1, |r| r.tick);
    }
    segments[0].t = 0.0;
    segments[0].tick = data.ticks[0].tick;
    for (i, w) in segments.windows(2).enumerate() {
        if w[1].tick <= w[0].tick {
            return Err(format!(
                "segments[{}] at {:.3} s starts on tick {}, the same as segments[{i}]: at least one tick apart",
                i + 1,
                w[1].t,
                w[1].tick
            ));
        }
    }
    Ok(StageAnnotation { format: ANNOTATION_FORMAT, saved_at: rfc3339(unix_now()), by: by.to_owned(), segments })
}

/// Saves an annotation (atomically).
pub fn write(run_dir: &Path, a: &StageAnnotation) -> Result<(), StoreError> {
    let path = run_dir.join(ANNOTATION_FILE);
    let bytes = serde_json::to_vec_pretty(a)
        .map_err(|e| StoreError::BadAnnotation { path: path.clone(), message: e.to_string() })?;
    write_atomic(&path, &bytes)
}

/// Removes an annotation; whether there was one.
pub fn remove(run_dir: &Path) -> Result<bool, StoreError> {
    let path = run_dir.join(ANNOTATION_FILE);
    match fs::remove_file(&path) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(source) => Err(StoreError::Io { what: "removing", path, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::read::TickRow;

    fn run(ticks: u64) -> RunData {
        let mut d = RunData::default();
        d.ticks = (1..=ticks).map(|tick| TickRow { tick, t: tick as f64 / 30.0, ..TickRow::default() }).collect();
        d
    }

    /// A directory removed when the test ends, pass or fail.
    struct Scratch(std::path::PathBuf);
    impl Scratch {
        fn path(&self) -> &Path {
            &self.0
        }
    }
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn seg(stage: Stage, t: f64) -> Segment {
        Segment { stage, t, tick: 0 }
    }

    #[test]
    fn segments_get_the_first_tick_at_or_after_their_time() {
        let a = annotate(&run(90), vec![seg(Stage::S1, 0.0), seg(Stage::S2, 1.0), seg(Stage::S4, 2.01)], "op").unwrap();
        let ticks: Vec<u64> = a.segments.iter().map(|s| s.tick).collect();
        assert_eq!(ticks, [1, 30, 61]);
        assert_eq!(a.by, "op");
        assert_eq!(a.format, ANNOTATION_FORMAT);
    }

    #[test]
    fn bad_segments_are_refused_with_which_and_why() {
        let r = run(90);
        let err = |segs: Vec<Segment>| annotate(&r, segs, "op").unwrap_err();
        assert!(err(vec![]).contains("at least one"));
        assert!(err(vec![seg(Stage::S2, 0.5)]).contains("segments[0].t: expected the run's start"));
        assert!(err(vec![seg(Stage::S1, 0.0), seg(Stage::S2, 9.0)]).contains("segments[1].t: expected 0 to 3.000 s"));
        assert!(err(vec![seg(Stage::S1, 0.0), seg(Stage::S2, 2.0), seg(Stage::S3, 1.0)]).contains("is not after"));
        assert!(err(vec![seg(Stage::S1, 0.0), seg(Stage::S1, 1.0)]).contains("S1 again"));
        assert!(
            err(vec![seg(Stage::S1, 0.0), seg(Stage::S2, 1.001), seg(Stage::S3, 1.02)]).contains("same as segments[1]")
        );
        assert!(annotate(&RunData::default(), vec![seg(Stage::S1, 0.0)], "op").unwrap_err().contains("no ticks"));
    }

    #[test]
    fn an_annotation_round_trips_through_its_file_and_is_removed() {
        let dir = std::env::temp_dir().join(format!("stageact-annotation-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let dir = Scratch(dir);
        assert_eq!(read(dir.path()).unwrap(), None);
        let a = annotate(&run(60), vec![seg(Stage::S1, 0.0), seg(Stage::S4, 1.0)], "op").unwrap();
        write(dir.path(), &a).unwrap();
        assert_eq!(read(dir.path()).unwrap(), Some(a));
        assert!(remove(dir.path()).unwrap());
        assert!(!remove(dir.path()).unwrap());
        fs::write(dir.path().join(ANNOTATION_FILE), br#"{"format": 2, "saved_at": "", "by": "", "segments": []}"#)
            .unwrap();
        let e = read(dir.path()).unwrap_err().to_string();
        assert!(e.contains("stages.json") && e.contains("format: expected 1, found 2"), "{e}");
    }
}
