//! The launcher's live progress line (an indicatif bar on a terminal, a plain line every 5 s
//! otherwise) and the matching metrics record (one JSON object per line, every second).

use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::State;

/// The process's terminal: every bar is drawn through it, and log lines are written with
/// [`TerminalLog`], which hides the bars while it writes, so the two never share a line.
pub fn terminal() -> &'static MultiProgress {
    static T: std::sync::OnceLock<MultiProgress> = std::sync::OnceLock::new();
    T.get_or_init(MultiProgress::new)
}

/// A `tracing` writer for stderr that draws around the live bars of [`terminal`].
#[derive(Clone, Copy, Default)]
pub struct TerminalLog;

impl std::io::Write for TerminalLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        terminal().suspend(|| std::io::stderr().write(buf))
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        terminal().suspend(|| std::io::stderr().write_all(buf))
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for TerminalLog {
    type Writer = TerminalLog;

    fn make_writer(&'a self) -> Self::Writer {
        *self
    }
}

/// Progress display: a bar on a terminal, periodic plain lines otherwise.
pub struct Bar {
    bar: Option<ProgressBar>,
    last_plain: std::cell::Cell<Option<Instant>>,
    total: u64,
}

/// How often the plain (non-terminal) progress line is printed.
pub const PLAIN_PERIOD: Duration = Duration::from_secs(5);

impl Bar {
    /// A display for a run of `total` steps; `live` asks for the bar.
    pub fn new(total: u64, live: bool) -> Self {
        let bar = live.then(|| {
            let b = terminal().add(ProgressBar::new(total));
            b.set_style(
                ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps  {msg}")
                    .expect("valid template"),
            );
            b
        });
        Self { bar, last_plain: std::cell::Cell::new(None), total }
    }

    /// Shows `steps` done and the status text.
    pub fn update(&self, steps: u64, text: &str) {
        match &self.bar {
            Some(b) => {
                b.set_position(steps);
                b.set_message(text.to_string());
            }
            None => {
                if self.last_plain.get().is_none_or(|t| t.elapsed() >= PLAIN_PERIOD) {
                    self.last_plain.set(Some(Instant::now()));
                    eprintln!("step {steps}/{}  {text}", self.total);
                }
            }
        }
    }

    /// Prints a message above the bar.
    pub fn println(&self, text: &str) {
        match &self.bar {
            Some(b) => b.println(text),
            None => eprintln!("{text}"),
        }
    }

    /// Ends the display with a final word.
    pub fn finish(&self, word: &str) {
        if let Some(b) = &self.bar {
            b.finish_with_message(word.to_string());
        }
    }
}

/// One progress sample.
pub struct Line {
    tuples_per_s: f64,
    stall: f64,
    decoded_ahead: i64,
    mined_batches: u64,
    /// Anchors the miners skipped for want of room for the negatives.
    no_room: u64,
    cache_version: u64,
    cache_rows: u64,
    cache_age_mean: f64,
    /// Rows within the staleness bound.
    cache_fresh: u64,
    /// Row age percentiles and maximum, steps.
    cache_age: [f64; 3],
    /// Rows/s the refreshers deliver, and the rate the bound needs.
    refresh_rate: f64,
    refresh_needed: Option<f64>,
    /// Paper windows refreshed.
    windows: u64,
    /// Share of the hard slots that fell back to random examples.
    hard_fallback: f64,
    /// Age of the rows trained on at the step that trained them (each step's oldest hard
    /// row, over the trainer's last steps): p50, p99, max; −1 without hard rows.
    trained_age: [f64; 3],
    /// The miners' lead: their trained-step bound minus the trainer's step (−1: no clock).
    lead: f64,
    /// Feature updates the cache refused (malformed, or stamped ahead of the clock).
    refused: u64,
    corrupt: u64,
    restarts: u32,
    cpu: Vec<(&'static str, f64)>,
    /// Shared memory in use beyond the run's start, MiB.
    shm_mib: f64,
    loss: Option<f64>,
    lr: Option<f64>,
}

impl Line {
    /// Summarises the heartbeats in `state`.
    pub fn new(state: &State, tuples_per_s: f64, restarts: u32, cpu: &[(&'static str, f64)]) -> Self {
        let steps = state.steps() as i64;
        let t = state.trainer();
        Self {
            tuples_per_s,
            stall: t.map_or(0.0, |t| t.figures[0] as f64),
            // Batches decoded and waiting (or in flight) ahead of the trainer.
            decoded_ahead: state.decoders.values().map(|d| d.step as i64).max().map_or(0, |m| (m - steps).max(0)),
            mined_batches: state.miners.values().map(|m| m.step).sum(),
            no_room: state.miners.values().map(|m| m.figures[1] as u64).sum(),
            cache_version: state.cache.map_or(0, |c| c.step),
            cache_rows: state.cache.map_or(0, |c| c.count),
            cache_age_mean: state.cache.map_or(0.0, |c| c.figures[0] as f64),
            cache_fresh: state.cache.map_or(0, |c| c.figures[5] as u64),
            cache_age: state
                .cache
                .map_or([0.0; 3], |c| [c.figures[3] as f64, c.figures[4] as f64, c.figures[1] as f64]),
            refresh_rate: state.cache.map_or(0.0, |c| c.figures[6] as f64),
            refresh_needed: needed_rate(state, state.max_age),
            windows: state.cache.map_or(0, |c| c.figures[7] as u64),
            hard_fallback: t.map_or(0.0, |t| t.figures[5] as f64),
            trained_age: t.map_or([-1.0; 3], |t| [t.figures[6] as f64, t.figures[7] as f64, t.figures[3] as f64]),
            lead: state.miners.values().map(|m| m.figures[2] as f64).fold(-1.0, f64::max),
            refused: state.cache.map_or(0, |c| c.batch_first_step),
            corrupt: state.decoders.values().map(|d| d.figures[1] as u64).sum(),
            restarts,
            cpu: cpu.to_vec(),
            shm_mib: state.shm.1.saturating_sub(state.shm.0) as f64 / (1024.0 * 1024.0),
            loss: t.filter(|t| t.figures[1] != 0.0).map(|t| t.figures[1] as f64),
            lr: t.filter(|t| t.figures[2] != 0.0).map(|t| t.figures[2] as f64),
        }
    }

    /// The terminal text.
    pub fn text(&self) -> String {
        let cpu: Vec<String> = self.cpu.iter().map(|(k, v)| format!("{k} {v:.0}%")).collect();
        let loss = match (self.loss, self.lr) {
            (Some(l), Some(lr)) => format!("loss {l:.4} lr {lr:.1e} | "),
            (Some(l), None) => format!("loss {l:.4} | "),
            _ => String::new(),
        };
        let no_room = if self.no_room > 0 {
            let noun = if self.no_room == 1 { "anchor" } else { "anchors" };
            format!(" ({} {noun} skipped: no room for the negatives; lower negatives or r2)", self.no_room)
        } else {
            String::new()
        };
        let refresh = match self.refresh_needed {
            Some(n) => format!(", refresh {:.0}/s (bound needs {n:.0}/s)", self.refresh_rate),
            None if self.refresh_rate > 0.0 => format!(", refresh {:.0}/s", self.refresh_rate),
            None => String::new(),
        };
        let trained = if self.trained_age[2] >= 0.0 {
            format!(
                ", trained rows p50/p99/max {:.0}/{:.0}/{:.0} steps old",
                self.trained_age[0], self.trained_age[1], self.trained_age[2]
            )
        } else {
            String::new()
        };
        let lead = if self.lead >= 0.0 { format!(", lead {:.0}", self.lead) } else { String::new() };
        let refused = if self.refused > 0 { format!(", {} updates refused", self.refused) } else { String::new() };
        format!(
            "{loss}{:.1} tuples/s | stall {:.1}% | ahead {} | mined {}{no_room}{lead}, hard fallback {:.0}%{trained} | cache v{} ({} rows, {} fresh, age p50/p99/max {:.0}/{:.0}/{:.0}{refresh}{refused}) | CPU {} | restarts {}",
            self.tuples_per_s,
            100.0 * self.stall,
            self.decoded_ahead,
            self.mined_batches,
            100.0 * self.hard_fallback,
            self.cache_version,
            self.cache_rows,
            self.cache_fresh,
            self.cache_age[0],
            self.cache_age[1],
            self.cache_age[2],
            cpu.join(" "),
            self.restarts
        )
    }

    /// The metrics record.
    pub fn json(&self, t_s: f64, steps: u64) -> serde_json::Value {
        let cpu: serde_json::Map<String, serde_json::Value> =
            self.cpu.iter().map(|(k, v)| (k.to_string(), serde_json::json!(v))).collect();
        serde_json::json!({
            "t_s": t_s,
            "step": steps,
            "tuples_per_s": self.tuples_per_s,
            "input_stall": self.stall,
            "decoded_ahead": self.decoded_ahead,
            "mined_batches": self.mined_batches,
            "anchors_no_room": self.no_room,
            "cache_version": self.cache_version,
            "cache_rows": self.cache_rows,
            "cache_age_mean": self.cache_age_mean,
            "cache_fresh_rows": self.cache_fresh,
            "cache_age_p50": self.cache_age[0],
            "cache_age_p99": self.cache_age[1],
            "cache_age_max": self.cache_age[2],
            "refresh_rows_per_s": self.refresh_rate,
            "refresh_needed_rows_per_s": self.refresh_needed,
            "paper_windows": self.windows,
            "hard_fallback": self.hard_fallback,
            "trained_row_age_p50": self.trained_age[0],
            "trained_row_age_p99": self.trained_age[1],
            "trained_row_age_max": self.trained_age[2],
            "miner_lead_steps": self.lead,
            "cache_refused_updates": self.refused,
            "tuples_replaced": self.corrupt,
            "restarts": self.restarts,
            "cpu_percent": cpu,
            "shm_mib": self.shm_mib,
            "loss": self.loss,
            "lr": self.lr,
        })
    }
}

/// Rows/s the refreshers must deliver so every row stays within the bound: N rows every
/// `max_age` steps at the trainer's measured steps/s (None without a bound or a rate yet).
fn needed_rate(state: &State, max_age: Option<u64>) -> Option<f64> {
    let (cache, trainer, s) = (state.cache?, state.trainer()?, max_age?);
    let sps = trainer.figures[4] as f64;
    (sps > 0.0 && cache.batch > 0).then(|| cache.batch as f64 * sps / s as f64)
}

/// Once the run is past its start (60 s), a note when the refreshers deliver less than 90% of
/// what the staleness bound needs, with the number of refreshers that would keep up.
pub fn refresh_shortfall(
    state: &State,
    max_age: Option<u64>,
    refreshers: usize,
    t0: std::time::Instant,
) -> Option<String> {
    if t0.elapsed() < Duration::from_secs(60) {
        return None;
    }
    let needed = needed_rate(state, max_age)?;
    let rate = state.cache?.figures[6] as f64;
    (rate < 0.9 * needed).then(|| {
        let want = if rate > 0.0 { (refreshers as f64 * needed / rate).ceil() as usize } else { refreshers + 1 };
        format!(
            "refreshers cannot keep up: {rate:.0} rows/s against the {needed:.0} rows/s the bound of {} steps needs at the trainer's pace; about {want} refreshers would keep up (or raise [cache] max_age_steps)",
            max_age.unwrap_or(0)
        )
    })
}
