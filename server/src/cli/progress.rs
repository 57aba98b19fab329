//! The progress bar of the long commands (`eval`, `demos`): episodes done out of all, successes
//! so far and the time left, on standard error (indicatif hides it when that is not a terminal,
//! so logs and tests see only the final lines).

use indicatif::{ProgressBar, ProgressStyle};

/// Episodes done and successes so far.
#[derive(Debug)]
pub struct Episodes {
    bar: ProgressBar,
    successes: u64,
    done: u64,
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
        Episodes { bar, successes: 0, done: 0 }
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
