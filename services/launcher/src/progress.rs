//! The launcher's live progress line (an indicatif bar on a terminal, a plain line every 5 s
//! otherwise) and the matching metrics record (one JSON object per line, every second).

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use crate::State;

/// Progress display: a bar on a terminal, periodic plain lines otherwise.
pub struct Bar {
    bar: Option<ProgressBar>,
    last_plain: std::cell::Cell<Option<Instant>>,
    total: u64,
}

/// How often the plain (non-terminal) progress line is printed.
const PLAIN_PERIOD: Duration = Duration::from_secs(5);

impl Bar {
    /// A display for a run of `total` steps; `live` asks for the bar.
    pub fn new(total: u64, live: bool) -> Self {
        let bar = live.then(|| {
            let b = ProgressBar::new(total);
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
    row_age: f64,
    corrupt: u64,
    restarts: u32,
    cpu: Vec<(&'static str, f64)>,
    loss: Option<f64>,
    lr: Option<f64>,
}

impl Line {
    /// Summarises the heartbeats in `state`.
    pub fn new(state: &State, tuples_per_s: f64, restarts: u32, cpu: &[(&'static str, f64)]) -> Self {
        let steps = state.steps() as i64;
        let t = state.trainer;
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
            row_age: t.map_or(-1.0, |t| t.figures[3] as f64),
            corrupt: state.decoders.values().map(|d| d.figures[1] as u64).sum(),
            restarts,
            cpu: cpu.to_vec(),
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
            format!(" ({} anchors skipped: no room for the negatives; lower negatives or r2)", self.no_room)
        } else {
            String::new()
        };
        format!(
            "{loss}{:.1} tuples/s | stall {:.1}% | ahead {} | mined {}{no_room} | cache v{} ({} rows, age {:.0}) | CPU {} | restarts {}",
            self.tuples_per_s,
            100.0 * self.stall,
            self.decoded_ahead,
            self.mined_batches,
            self.cache_version,
            self.cache_rows,
            self.cache_age_mean,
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
            "mined_row_age": self.row_age,
            "tuples_replaced": self.corrupt,
            "restarts": self.restarts,
            "cpu_percent": cpu,
            "loss": self.loss,
            "lr": self.lr,
        })
    }
}
