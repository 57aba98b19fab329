//! The progress bar of the long commands (`eval`, `demos`): episodes done out of all, successes
//! so far and the time left, on standard error. Where standard error is not a terminal (a log
//! file, a cluster job, a test) indicatif hides the bar, so a plain line is written instead at
//! every tenth of the episodes: a background run is never silent until it ends.

use std::io::IsTerminal;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

/// Episodes done and successes so far.
#[derive(Debug)]
pub struct Episodes {
    bar: ProgressBar,
    what: String,
    successes: u64,
    done: u64,
    started: Instant,
    /// Plain lines instead of the bar (standard error is not a terminal).
    lines: bool,
}

impl Episodes {
    /// A bar over `total` episodes, labelled `what` (e.g. `eval`).
    pub fn new(what: &str, total: u64) -> Episodes {
        let bar = ProgressBar::new(total);
        let style = ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} episodes · {{msg}} · {{eta}} left"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_message("0 succeeded");
        Episodes {
            bar,
            what: what.to_owned(),
            successes: 0,
            done: 0,
            started: Instant::now(),
            lines: !std::io::stderr().is_terminal(),
        }
    }

    /// One more episode done.
    pub fn episode(&mut self, success: bool) {
        self.done += 1;
        self.successes += u64::from(success);
        self.bar.set_message(format!(
            "{} succeeded ({:.0} %)",
            self.successes,
            100.0 * self.successes as f64 / self.done as f64
        ));
        self.bar.inc(1);
        if let Some(line) = self.plain_line() {
            eprintln!("{line}");
        }
    }

    /// The plain progress line due after this episode, if one is (every tenth of the total and
    /// the last episode), when standard error is not a terminal.
    fn plain_line(&self) -> Option<String> {
        let total = self.bar.length().unwrap_or(0).max(1);
        let step = total.div_ceil(10);
        if !self.lines || !(self.done.is_multiple_of(step) || self.done == total) {
            return None;
        }
        let elapsed = self.started.elapsed().as_secs_f64();
        let left = elapsed / self.done as f64 * total.saturating_sub(self.done) as f64;
        Some(format!(
            "{}: {}/{total} episodes, {} succeeded ({:.0} %), {:.0} s so far, about {:.0} s left",
            self.what,
            self.done,
            self.successes,
            100.0 * self.successes as f64 / self.done as f64,
            elapsed,
            left
        ))
    }

    /// Prints a line above the bar.
    pub fn println(&self, line: impl AsRef<str>) {
        self.bar.suspend(|| eprintln!("{}", line.as_ref()));
    }

    /// Removes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_terminal_a_line_is_written_at_every_tenth_and_at_the_end() {
        let mut p = Episodes::new("eval", 25);
        p.lines = true;
        let mut at = Vec::new();
        for i in 1..=25 {
            p.episode(i % 2 == 0);
            if let Some(line) = p.plain_line() {
                at.push(i);
                assert!(line.starts_with(&format!("eval: {i}/25 episodes, {} succeeded", i / 2)), "{line}");
            }
        }
        assert_eq!(at, [3, 6, 9, 12, 15, 18, 21, 24, 25]);
        p.lines = false;
        assert_eq!(p.plain_line(), None);
    }
}
