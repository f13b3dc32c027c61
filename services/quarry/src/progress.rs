//! Progress of long jobs: an indicatif bar on a terminal; otherwise (logs, CI) a plain line
//! with count, rate and ETA every [`PLAIN_PERIOD`], so a two-minute step never goes silent
//! between its first and last line.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

/// How often the plain line is printed off a terminal: the launcher's period, so a demo's
/// log has one rhythm.
pub use quarry_launcher::PLAIN_PERIOD;

/// A count of `total` items of `what`, shown as a bar or as periodic lines. `Sync`, so
/// parallel workers can report into it.
pub struct Progress {
    bar: Option<ProgressBar>,
    what: String,
    total: u64,
    pos: AtomicU64,
    start: Instant,
    /// The first position set and when: a resumed job starts past 0, and the rate and ETA
    /// count only what this run does.
    first: std::sync::OnceLock<(u64, Instant)>,
    /// When the last plain line was printed.
    last: Mutex<Instant>,
}

/// A progress display counting `total` items of `what`, with rate and ETA.
pub fn bar(total: u64, what: &str) -> Progress {
    Progress::new(total, what, live())
}

/// Live bars only when both stdout and stderr are terminals: with either redirected (a log
/// file, `| tee`, CI) the run is being recorded, and plain lines record it.
pub fn live() -> bool {
    std::io::stdout().is_terminal() && std::io::stderr().is_terminal()
}

/// Prints a plain progress line where a recorded run keeps it: on stdout when stdout is not
/// a terminal, else on stderr.
fn plain(line: &str) {
    if std::io::stdout().is_terminal() {
        eprintln!("{line}");
    } else {
        println!("{line}");
    }
}

impl Progress {
    /// A display that draws a bar when `terminal`, plain lines otherwise.
    pub fn new(total: u64, what: &str, terminal: bool) -> Self {
        let bar = terminal.then(|| {
            let pb = quarry_launcher::terminal().add(ProgressBar::new(total));
            pb.set_style(
                ProgressStyle::with_template(&format!(
                    "{{spinner}} {what:<12} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} ({{per_sec}}, ETA {{eta}})"
                ))
                .expect("valid template"),
            );
            pb
        });
        let now = Instant::now();
        Self {
            bar,
            what: what.to_string(),
            total,
            pos: AtomicU64::new(0),
            start: now,
            first: std::sync::OnceLock::new(),
            last: Mutex::new(now),
        }
    }

    /// Sets the count done.
    pub fn set_position(&self, pos: u64) {
        self.pos.store(pos, Ordering::Relaxed);
        let first = *self.first.get_or_init(|| (pos, Instant::now()));
        match &self.bar {
            Some(b) if first.0 == pos && pos > 0 => {
                // Resumed: the bar's rate and ETA start here, not at 0.
                b.set_position(pos);
                b.reset_eta();
            }
            Some(b) => b.set_position(pos),
            None => self.maybe_line(),
        }
    }

    /// Adds `n` to the count done.
    pub fn inc(&self, n: u64) {
        self.pos.fetch_add(n, Ordering::Relaxed);
        match &self.bar {
            Some(b) => b.inc(n),
            None => self.maybe_line(),
        }
    }

    /// Ends the display: the bar is cleared; off a terminal a last line says how long it took.
    pub fn finish_and_clear(&self) {
        match &self.bar {
            Some(b) => b.finish_and_clear(),
            None if self.start.elapsed() >= PLAIN_PERIOD => plain(&self.line(true)),
            None => {}
        }
    }

    fn maybe_line(&self) {
        let Ok(mut last) = self.last.try_lock() else { return };
        if last.elapsed() >= PLAIN_PERIOD {
            *last = Instant::now();
            plain(&self.line(false));
        }
    }

    /// `what: pos/total (pct%), rate/s, ETA` or, at the end, the time taken.
    fn line(&self, done: bool) -> String {
        let pos = self.pos.load(Ordering::Relaxed);
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let (from, since) = self.first.get().copied().unwrap_or((0, self.start));
        let rate = pos.saturating_sub(from) as f64 / since.elapsed().as_secs_f64().max(1e-9);
        let pct = if self.total > 0 { 100.0 * pos as f64 / self.total as f64 } else { 0.0 };
        let tail = if done {
            format!("done in {}", duration(secs))
        } else if rate > 0.0 {
            format!("ETA {}", duration(self.total.saturating_sub(pos) as f64 / rate))
        } else {
            "ETA unknown".into()
        };
        format!("{}: {pos}/{} ({pct:.0}%), {rate:.1}/s, {tail}", self.what, self.total)
    }
}

/// `75s` as `1m15s`, `8s` as `8s`.
fn duration(secs: f64) -> String {
    let s = secs.round() as u64;
    if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plain_line_says_count_rate_and_eta() {
        let p = Progress::new(200, "rendering", false);
        p.pos.store(50, Ordering::Relaxed);
        let line = p.line(false);
        assert!(line.starts_with("rendering: 50/200 (25%), "), "{line}");
        assert!(line.contains("/s, ETA "), "{line}");
        assert!(p.line(true).contains("done in"), "{}", p.line(true));
        assert_eq!((duration(8.2), duration(75.0), duration(3600.0)), ("8s".into(), "1m15s".into(), "60m00s".into()));
        // A resumed job's rate counts only what it does itself: 100 kept, nothing new yet.
        let r = Progress::new(200, "rendering", false);
        r.set_position(100);
        let line = r.line(false);
        assert!(line.contains("(50%), 0.0/s, ETA unknown"), "{line}");
    }

    #[test]
    fn off_a_terminal_updates_only_count() {
        let p = Progress::new(10, "x", false);
        p.inc(3);
        p.set_position(7);
        assert_eq!(p.pos.load(Ordering::Relaxed), 7);
        assert!(p.bar.is_none());
    }
}
