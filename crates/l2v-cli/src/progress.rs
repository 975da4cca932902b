//! The ingest's progress bar: bytes of the log read and scans read, drawn only when stderr
//! is a terminal (a pipe or a log file gets the summary table alone).

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::io::IsTerminal;

pub struct Progress(Option<ProgressBar>);

impl Progress {
    /// A bar for one log of `bytes` bytes, under `bars`.
    pub fn new(bars: &MultiProgress, name: &str, bytes: u64) -> Progress {
        if !std::io::stderr().is_terminal() {
            return Progress(None);
        }
        let bar = bars.add(ProgressBar::new(bytes.max(1)));
        bar.set_style(
            ProgressStyle::with_template("{prefix:.bold} [{bar:30}] {bytes}/{total_bytes} ({binary_bytes_per_sec}), {msg}, eta {eta}")
                .expect("template")
                .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        Progress(Some(bar))
    }

    /// `bytes` of the log read, `scans` scans read so far.
    pub fn update(&self, bytes: u64, scans: usize) {
        if let Some(b) = &self.0 {
            b.set_position(bytes);
            b.set_message(format!("{scans} scans"));
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }

    pub fn abandon(&self) {
        if let Some(b) = &self.0 {
            b.abandon();
        }
    }
}
