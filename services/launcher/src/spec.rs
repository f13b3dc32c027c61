//! Launch specs (`deploy/*.toml`): what a run is (store, steps, services and their counts,
//! mining, trainer). Parsed strictly (unknown keys are errors) and validated once into
//! [`Launch`], so a bad spec fails before any process starts.

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Why a spec is unusable.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// The file could not be read.
    #[error("reading launch spec {path}: {source}")]
    Read {
        /// Spec file.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown or mistyped keys.
    #[error("launch spec {path}: {detail}")]
    Parse {
        /// Spec file.
        path: PathBuf,
        /// toml's message (with line and column).
        detail: String,
    },
    /// A value is out of range or inconsistent.
    #[error("launch spec {path}: {detail}")]
    Invalid {
        /// Spec file.
        path: PathBuf,
        /// What is wrong and what to change.
        detail: String,
    },
}

/// A launch spec as written.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// The run: store, length, seed.
    pub run: RunSpec,
    /// How tuples are mined.
    #[serde(default)]
    pub mining: MiningSpec,
    /// Miner processes.
    #[serde(default)]
    pub miners: MinersSpec,
    /// Decoder processes.
    #[serde(default)]
    pub decoders: DecodersSpec,
    /// The feature cache.
    #[serde(default)]
    pub cache: CacheSpec,
    /// The trainer.
    #[serde(default)]
    pub trainer: TrainerSpec,
    /// Refresher processes.
    #[serde(default)]
    pub refreshers: RefreshersSpec,
    /// Restart policy.
    #[serde(default)]
    pub supervise: SuperviseSpec,
    /// A python trainer's own settings, passed through unchecked: the script reads them
    /// (`client.spec["python"]`) and checks them itself.
    #[serde(default)]
    pub python: toml::Table,
}

/// `[run]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Run id (namespaces shared memory; two runs at once need two ids). Default: the spec's
    /// file name.
    pub id: Option<String>,
    /// Store directory, relative to the current directory.
    pub store: PathBuf,
    /// Synthetic-world preset to build into `store` when it does not exist yet.
    pub synth: Option<String>,
    /// Training steps.
    pub steps: u64,
    /// Seed of epochs and tuples.
    #[serde(default = "one")]
    pub seed: u64,
    /// Tuples per training step (the paper: 2).
    #[serde(default = "two")]
    pub tuples_per_step: usize,
    /// Decoders and refreshers ask the kernel for the records they are about to read (a
    /// tuple's, a refresh request's) all at once, so reads from a cold page cache (a store
    /// larger than memory) overlap instead of waiting a page fault at a time (docs/scale.md).
    #[serde(default = "yes")]
    pub read_ahead: bool,
}

fn yes() -> bool {
    true
}

fn one() -> u64 {
    1
}
fn two() -> usize {
    2
}

/// `[mining]`: the paper's defaults unless set.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MiningSpec {
    /// Positives per tuple.
    pub positives: usize,
    /// Of which hard.
    pub hard_positives: usize,
    /// Negatives per tuple.
    pub negatives: usize,
    /// Of which hard.
    pub hard_negatives: usize,
    /// Hard positives.
    pub hp: bool,
    /// Pairwise negatives.
    pub pn: bool,
    /// Positives only from other traversals than the anchor's (the paper: any image within r1).
    pub other_traversal: bool,
    /// How each epoch's anchors are chosen: `reference-metre` (the paper's: a random train image
    /// within 1 m of each metre of the reference traversal, so conditions with more traversals
    /// are anchors more often) or `condition-balanced` (a condition first, uniformly among those
    /// with an image there, then an image of it).
    pub anchors: String,
    /// Also mine the quadruplet's other negative.
    pub quadruplet: bool,
    /// The released code's mining.
    pub compat: bool,
    /// Mine against the feature cache (hard examples); off: random positives and negatives.
    pub use_cache: bool,
    /// Positive radius, metres (default: the store's manifest, else the paper's 10).
    pub r1: Option<f64>,
    /// Negative radius, metres (default: the store's manifest, else the paper's 25).
    pub r2: Option<f64>,
    /// Heading limit of positives, degrees (default: the store's manifest, else 30).
    pub max_yaw_deg: Option<f64>,
}

impl Default for MiningSpec {
    fn default() -> Self {
        Self {
            positives: 12,
            hard_positives: 6,
            negatives: 12,
            hard_negatives: 6,
            hp: true,
            pn: true,
            other_traversal: false,
            anchors: "reference-metre".into(),
            quadruplet: false,
            compat: false,
            use_cache: true,
            r1: None,
            r2: None,
            max_yaw_deg: None,
        }
    }
}

/// `[miners]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MinersSpec {
    /// Miner processes.
    pub count: usize,
    /// Threads of each miner's search (default 1: scale with processes).
    pub threads: usize,
    /// Scoring route of the feature search: "auto" (bf16 on AMX where present, else f32),
    /// "f32" or "bf16"; the tuples are the same.
    pub search: String,
    /// How far ahead of the trainer miners may mine, in steps (default: two chunks of 128
    /// anchors per miner, 2 × count × 128 / tuples_per_step, or half of `[cache] max_age_steps`
    /// when that is less).
    /// The staleness bound is applied at the miners' bound on the trained step, so a longer
    /// lead costs fresh rows (a lead beyond the bound leaves none), never correctness; what a
    /// decoder waits for is always mined, so the run never stalls on it.
    pub max_lead_steps: Option<u64>,
}

impl Default for MinersSpec {
    fn default() -> Self {
        Self { count: 1, threads: 1, search: "auto".into(), max_lead_steps: None }
    }
}

impl MinersSpec {
    /// The lead in force for `tuples_per_step` tuples a step under the staleness bound `max_age`.
    pub fn lead_steps(&self, tuples_per_step: usize, max_age: Option<u64>) -> u64 {
        // A miner's chunk of anchors (quarry_miner::CHUNK) in steps.
        let chunk = 128 / tuples_per_step.max(1) as u64;
        let chunks = 2 * self.count.max(1) as u64 * chunk.max(1);
        self.max_lead_steps.unwrap_or_else(|| max_age.map_or(chunks, |a| chunks.min((a / 2).max(1))))
    }
}

/// `[decoders]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecodersSpec {
    /// Decoder processes.
    pub count: usize,
    /// Batches each decoder may hold ready ahead of the trainer.
    pub prefetch: usize,
    /// Output size `[width, height]` (default: the store's).
    pub size: Option<[u32; 2]>,
    /// Photometric augmentation strength (brightness/contrast jitter fraction; 0: off).
    pub augment: f32,
    /// Share of images with weather clutter (light streaks and sensor noise; 0: off).
    pub clutter: f32,
    /// Share of images with fog (a grey blend densest around the vanishing point; 0: off).
    pub fog: f32,
    /// The fog's optical depth as a multiple of the default fog's (1: the default).
    pub fog_density: f32,
}

impl Default for DecodersSpec {
    fn default() -> Self {
        Self { count: 1, prefetch: 4, size: None, augment: 0.0, clutter: 0.0, fog: 0.0, fog_density: 1.0 }
    }
}

/// `[cache]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CacheSpec {
    /// Descriptor dimension of the cached rows.
    pub dim: usize,
    /// Which rows the cache holds and who keeps them fresh: "trainer" (what the trainer
    /// embeds), "whole" (every train row, re-embedded by the refreshers), "paper" (the paper's
    /// 1000 + 250 window, re-embedded before its anchors are mined).
    pub policy: String,
    /// Staleness bound, steps: miners treat older rows as absent (None: no bound).
    pub max_age_steps: Option<u64>,
    /// Seconds between snapshots of the matrix into the log directory (a restarted cache
    /// whose shared matrix is gone, or a resumed run, reloads it).
    pub snapshot_s: f64,
    /// Paper policy: a window's rows are embedded with weights at most this many steps older
    /// than any step that trains its tuples (the paper's 125). At least the window's steps
    /// (250 anchors over `tuples_per_step`); every further window's worth lets a window be
    /// embedded while the one before it trains instead of the trainer waiting for it.
    pub paper_refresh_steps: u64,
    /// Whole policy with a bound: refresh at this many times the rate the bound needs (0: as
    /// fast as the refreshers go), leaving the rest of the CPU to the trainer.
    pub refresh_margin: f64,
}

impl Default for CacheSpec {
    fn default() -> Self {
        Self {
            dim: 256,
            policy: "trainer".into(),
            max_age_steps: None,
            snapshot_s: 10.0,
            paper_refresh_steps: 125,
            refresh_margin: 2.0,
        }
    }
}

/// `[refreshers]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefreshersSpec {
    /// Refresher processes (the `whole` and `paper` policies need at least one).
    pub count: usize,
    /// libtorch threads of each.
    pub threads: usize,
    /// cpu, cuda or auto.
    pub device: String,
}

impl Default for RefreshersSpec {
    fn default() -> Self {
        Self { count: 0, threads: 1, device: "auto".into() }
    }
}

/// `[trainer]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainerSpec {
    /// `"null"`: checks batches and publishes random features (no libtorch); `"torch"`: the
    /// real trainer; `"python"`: the user's PyTorch script (`command`) through the Python client.
    pub kind: String,
    /// Python: the command each rank runs, e.g. `["python", "deploy/train_netvlad.py"]`; a
    /// leading `"python"` is the project's venv (`$QUARRY_PYTHON`, else
    /// `~/.cache/quarry/venv/bin/python`, else `python3`).
    pub command: Vec<String>,
    /// Data-parallel ranks (python, null): step s is trained by rank s mod ranks.
    pub ranks: usize,
    /// Python: the `torch.distributed` rendezvous port on this host (0: a free one).
    pub master_port: u16,
    /// Python, several hosts: a rank ends its host's run when another host's ranks show no
    /// sign of life (through the rendezvous store) for this many seconds, instead of waiting
    /// in a collective until the backend's own timeout (gloo 30 min, NCCL 10 min).
    pub host_timeout_s: f64,
    /// Null trainer: simulated compute time per step, ms.
    pub step_ms: u64,
    /// Give up when a step's batch does not arrive within this many seconds; at least
    /// `[supervise] hang_s` + [`RESTART_ALLOWANCE_S`], to outwait a hung decoder's restart.
    pub timeout_s: u64,
    /// Torch: network (small, small-relu, vgg16-netvlad, vgg16-flat).
    pub arch: String,
    /// Torch: loss (triplet, quadruplet, lazy-*, evil-*, triplet-distance, triplet-huber, volume,
    /// volume-triplet, volume-ratio, and multi-similarity as a comparison).
    pub loss: String,
    /// Torch: volume loss form (plain, log, hinged).
    pub volume_form: String,
    /// Torch: weight of the triplet term of `volume-triplet` and `volume-ratio`.
    pub triplet_weight: f64,
    /// Torch: margin of the triplet terms, in squared feature distance (the paper's 0.1;
    /// volume-ratio: of log distances).
    pub margin: f64,
    /// Torch: learning rate at step 0.
    pub lr: f64,
    /// Torch: learning-rate schedule: `epoch` (lr · lr_decay^epoch, the released code's),
    /// `step` (lr · lr_decay^(step / lr_decay_steps)), `cosine` (lr to lr_min over lr_steps),
    /// `constant`; every form stops at `lr_min`.
    pub lr_schedule: String,
    /// Torch: learning-rate factor per epoch (`epoch`) or per `lr_decay_steps` (`step`).
    pub lr_decay: f64,
    /// Torch: steps between two decays of the `step` schedule.
    pub lr_decay_steps: u64,
    /// Torch: steps of the `cosine` fall (default: `[run] steps`; set it to the steps a
    /// time-budgeted run reaches).
    pub lr_steps: Option<u64>,
    /// Torch: the lowest learning rate of any schedule.
    pub lr_min: f64,
    /// Torch: cpu, cuda or auto.
    pub device: String,
    /// Torch: libtorch CPU threads.
    pub threads: usize,
    /// Torch: ImageNet weights (torchvision naming, safetensors).
    pub weights: Option<PathBuf>,
    /// Torch: checkpoint directory (default: `<log dir>/checkpoints`).
    pub checkpoint_dir: Option<PathBuf>,
    /// Torch: checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Torch: stop cleanly after this many minutes (the run's time budget).
    pub max_minutes: Option<f64>,
    /// Torch: extra train images embedded and published per step (cache refresh).
    pub refresh_per_step: usize,
    /// Torch: publish the weights for the refreshers every this many steps.
    pub weights_every: u64,
    /// Torch: steps per record of the per-condition diagnostics (loss and feature distances by the
    /// anchor's condition, `conditions/` in the run's log directory).
    pub diagnostics_every: u64,
}

impl Default for TrainerSpec {
    fn default() -> Self {
        Self {
            kind: "null".into(),
            command: Vec::new(),
            ranks: 1,
            master_port: 0,
            host_timeout_s: 60.0,
            step_ms: 0,
            timeout_s: 120,
            arch: "small".into(),
            loss: "triplet".into(),
            volume_form: "plain".into(),
            triplet_weight: 1.0,
            margin: 0.1,
            lr: 5e-6,
            lr_schedule: "epoch".into(),
            lr_decay: 0.5,
            lr_decay_steps: 0,
            lr_steps: None,
            lr_min: 0.0,
            device: "auto".into(),
            threads: 1,
            weights: None,
            checkpoint_dir: None,
            checkpoint_every: 200,
            max_minutes: None,
            refresh_per_step: 10,
            weights_every: 50,
            diagnostics_every: 100,
        }
    }
}

impl TrainerSpec {
    /// The learning-rate schedule these keys describe, for a run of `run_steps` steps.
    pub fn lr_schedule_of(&self, run_steps: u64) -> Result<quarry_schedule::LrSchedule, String> {
        quarry_schedule::LrSchedule::parse(
            &self.lr_schedule,
            self.lr_decay,
            self.lr_decay_steps,
            self.lr_steps.unwrap_or(run_steps),
            self.lr_min,
        )
    }
}

/// `[supervise]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SuperviseSpec {
    /// Restarts of the data plane (and, separately, of the feature cache) allowed within
    /// `restart_window_s` before the run is given up.
    pub max_restarts: u32,
    /// The window of `max_restarts`, seconds.
    pub restart_window_s: u64,
    /// First restart delay, ms; doubles with each restart up to 10 s.
    pub backoff_ms: u64,
    /// A miner, decoder or the feature cache silent (no heartbeat) this long is hung: it is
    /// killed and restarted like a dead one. Seconds; 0 turns the check off.
    pub hang_s: f64,
}

/// The time a data-plane restart may take after a hang is found (kill, backoff, new processes,
/// the first batch mined again), which a trainer's `timeout_s` must leave on top of `hang_s`.
pub const RESTART_ALLOWANCE_S: f64 = 30.0;

/// Anchors a paper window serves (its tuples train only on its rows).
const PAPER_WINDOW_ANCHORS: u64 = match quarry_features::policy::CachePolicy::PAPER {
    quarry_features::policy::CachePolicy::PaperWindow { lookahead, .. } => lookahead as u64,
    quarry_features::policy::CachePolicy::WholeDatabase => 0,
};

impl Default for SuperviseSpec {
    fn default() -> Self {
        Self { max_restarts: 10, restart_window_s: 600, backoff_ms: 250, hang_s: 60.0 }
    }
}

/// Trainers the launcher can start.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrainerKind {
    /// `quarry serve null-trainer`.
    Null,
    /// `quarry serve trainer` (libtorch).
    Torch,
    /// The spec's `command`, once per rank, attached through the Python client.
    Python,
}

/// The hosts a run spans and this launcher's place among them (`quarry launch --nodes M
/// --node-rank h --master ADDR:PORT`): every host runs its own data plane for its own ranks,
/// and the ranks of all hosts form one `torch.distributed` group.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Hosts {
    /// Hosts of the run.
    pub nodes: usize,
    /// This host.
    pub node_rank: usize,
    /// The rendezvous of all hosts' ranks (rank 0's host); None on one host (a free local port).
    pub master: Option<(String, u16)>,
}

impl Default for Hosts {
    fn default() -> Self {
        Self { nodes: 1, node_rank: 0, master: None }
    }
}

/// A validated spec, ready to launch.
#[derive(Clone, Debug)]
pub struct Launch {
    /// Spec file it came from.
    pub spec_path: PathBuf,
    /// The spec.
    pub spec: Spec,
    /// Run id.
    pub run_id: String,
    /// Trainer to start.
    pub trainer: TrainerKind,
    /// The hosts of the run (one unless the command line says more).
    pub hosts: Hosts,
}

impl Launch {
    /// Reads and validates the spec at `path`; `run_id` overrides the spec's.
    pub fn from_file(path: &Path, run_id: Option<&str>) -> Result<Self, SpecError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SpecError::Read { path: path.to_path_buf(), source })?;
        Self::from_str(path, &text, run_id)
    }

    /// Parses and validates spec text (`path` names it in errors).
    pub fn from_str(path: &Path, text: &str, run_id: Option<&str>) -> Result<Self, SpecError> {
        let spec: Spec =
            toml::from_str(text).map_err(|e| SpecError::Parse { path: path.to_path_buf(), detail: e.to_string() })?;
        let invalid = |detail: String| SpecError::Invalid { path: path.to_path_buf(), detail };
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
        let run_id = run_id.map(str::to_string).or(spec.run.id.clone()).unwrap_or(stem);
        if run_id.is_empty()
            || run_id.len() > 48
            || !run_id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(invalid(format!("run id `{run_id}`: use 1-48 characters of letters, digits, `-` and `_`")));
        }
        let m = &spec.mining;
        quarry_geo::parse_epoch_mode(&m.anchors).map_err(|e| invalid(format!("[mining] anchors = {e}")))?;
        if m.positives == 0 || m.negatives == 0 || m.hard_positives > m.positives || m.hard_negatives > m.negatives {
            return Err(invalid(format!(
                "[mining] needs 1+ positives and negatives and hard counts within them (positives {}, hard {}, negatives {}, hard {})",
                m.positives, m.hard_positives, m.negatives, m.hard_negatives
            )));
        }
        if m.positives > quarry_proto::MAX_POSITIVES || m.negatives > quarry_proto::MAX_NEGATIVES {
            return Err(invalid(format!(
                "[mining] a plan holds at most {} positives and {} negatives",
                quarry_proto::MAX_POSITIVES,
                quarry_proto::MAX_NEGATIVES
            )));
        }
        for (key, v) in [("r1", m.r1), ("r2", m.r2), ("max_yaw_deg", m.max_yaw_deg)] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) || (key == "max_yaw_deg" && v > 180.0) {
                    return Err(invalid(format!(
                        "[mining] {key} = {v}: use a positive finite value (degrees up to 180)"
                    )));
                }
            }
        }
        if let (Some(r1), Some(r2)) = (m.r1, m.r2) {
            if r1 >= r2 {
                return Err(invalid(format!("[mining] r1 = {r1} must be below r2 = {r2}")));
            }
        }
        let per_tuple = 1 + m.positives + m.negatives + m.quadruplet as usize;
        if spec.run.tuples_per_step == 0 || spec.run.tuples_per_step * per_tuple > quarry_proto::MAX_BATCH_IMAGES {
            return Err(invalid(format!(
                "[run] tuples_per_step = {} with {per_tuple} images per tuple: a batch holds 1..={} images",
                spec.run.tuples_per_step,
                quarry_proto::MAX_BATCH_IMAGES
            )));
        }
        if spec.run.steps == 0 {
            return Err(invalid("[run] steps must be at least 1".into()));
        }
        for (what, n) in [("[miners] count", spec.miners.count), ("[decoders] count", spec.decoders.count)] {
            if !(1..=16).contains(&n) {
                return Err(invalid(format!("{what} = {n}: use 1..=16")));
            }
        }
        if !(1..=64).contains(&spec.miners.threads) {
            return Err(invalid(format!("[miners] threads = {}: use 1..=64", spec.miners.threads)));
        }
        if !["auto", "f32", "bf16"].contains(&spec.miners.search.as_str()) {
            return Err(invalid(format!(
                "[miners] search = \"{}\": use \"auto\", \"f32\" or \"bf16\"",
                spec.miners.search
            )));
        }
        if !(0.0..=1.0).contains(&spec.decoders.augment) {
            return Err(invalid(format!("[decoders] augment = {}: use 0..=1", spec.decoders.augment)));
        }
        if !(0.0..=1.0).contains(&spec.decoders.clutter) {
            return Err(invalid(format!("[decoders] clutter = {}: a share, use 0..=1", spec.decoders.clutter)));
        }
        if !(0.0..=1.0).contains(&spec.decoders.fog) {
            return Err(invalid(format!("[decoders] fog = {}: a share, use 0..=1", spec.decoders.fog)));
        }
        if !(0.1..=10.0).contains(&spec.decoders.fog_density) {
            return Err(invalid(format!(
                "[decoders] fog_density = {}: a multiple of the default fog's optical depth, use 0.1..=10",
                spec.decoders.fog_density
            )));
        }
        if spec.decoders.prefetch == 0 || spec.decoders.prefetch > 64 {
            return Err(invalid(format!("[decoders] prefetch = {}: use 1..=64", spec.decoders.prefetch)));
        }
        if spec.cache.dim == 0 || spec.cache.dim > quarry_proto::MAX_FEATURE_DIM {
            return Err(invalid(format!(
                "[cache] dim = {}: use 1..={}",
                spec.cache.dim,
                quarry_proto::MAX_FEATURE_DIM
            )));
        }
        let trainer = match spec.trainer.kind.as_str() {
            "null" => TrainerKind::Null,
            "torch" => TrainerKind::Torch,
            "python" => TrainerKind::Python,
            other => {
                return Err(invalid(format!(
                    "[trainer] kind = \"{other}\": known kinds are \"null\", \"torch\" and \"python\""
                )))
            }
        };
        let t = &spec.trainer;
        if !(1..=16).contains(&t.ranks) {
            return Err(invalid(format!("[trainer] ranks = {}: use 1..=16", t.ranks)));
        }
        if trainer == TrainerKind::Torch && t.ranks != 1 {
            return Err(invalid(format!(
                "[trainer] ranks = {} with kind = \"torch\": the tch trainer trains alone; data-parallel ranks need kind = \"python\"",
                t.ranks
            )));
        }
        if trainer == TrainerKind::Python && !spec.run.steps.is_multiple_of(t.ranks as u64) {
            return Err(invalid(format!(
                "[run] steps = {} with [trainer] ranks = {}: use a multiple of the ranks (DDP needs every rank to train as many steps)",
                spec.run.steps, t.ranks
            )));
        }
        if !spec.python.is_empty() && trainer != TrainerKind::Python {
            return Err(invalid(format!(
                "[python] is the settings of a kind = \"python\" trainer's script (kind = \"{}\")",
                t.kind
            )));
        }
        if (trainer == TrainerKind::Python) == t.command.is_empty() {
            return Err(invalid(if t.command.is_empty() {
                "[trainer] kind = \"python\" needs command = [\"python\", \"your_script.py\", ...]".into()
            } else {
                format!("[trainer] command is only for kind = \"python\" (kind = \"{}\")", t.kind)
            }));
        }
        const ARCHS: [&str; 4] = ["small", "small-relu", "vgg16-netvlad", "vgg16-flat"];
        const LOSSES: [&str; 12] = [
            "triplet",
            "quadruplet",
            "lazy-triplet",
            "lazy-quadruplet",
            "evil-triplet",
            "evil-quadruplet",
            "triplet-distance",
            "triplet-huber",
            "volume",
            "volume-triplet",
            "volume-ratio",
            "multi-similarity",
        ];
        if !ARCHS.contains(&t.arch.as_str()) {
            return Err(invalid(format!("[trainer] arch = \"{}\": use one of {}", t.arch, ARCHS.join(", "))));
        }
        if !LOSSES.contains(&t.loss.as_str()) {
            return Err(invalid(format!("[trainer] loss = \"{}\": use one of {}", t.loss, LOSSES.join(", "))));
        }
        if t.loss.contains("quadruplet") && !spec.mining.quadruplet {
            return Err(invalid(format!("[trainer] loss = \"{}\" needs [mining] quadruplet = true", t.loss)));
        }
        if !(t.triplet_weight >= 0.0 && t.triplet_weight.is_finite()) {
            return Err(invalid(format!("[trainer] triplet_weight = {}: use a finite weight >= 0", t.triplet_weight)));
        }
        if !(t.margin >= 0.0 && t.margin.is_finite()) {
            return Err(invalid(format!("[trainer] margin = {}: use a finite margin >= 0", t.margin)));
        }
        if !(t.lr > 0.0 && t.lr.is_finite()) {
            return Err(invalid(format!("[trainer] lr = {}: use a finite rate above 0", t.lr)));
        }
        t.lr_schedule_of(spec.run.steps)
            .map_err(|e| invalid(format!("[trainer] lr_schedule = \"{}\": {e}", t.lr_schedule)))?;
        if spec.trainer.timeout_s == 0 {
            return Err(invalid("[trainer] timeout_s must be at least 1".into()));
        }
        if !(t.host_timeout_s.is_finite() && t.host_timeout_s >= 2.0) {
            return Err(invalid(format!(
                "[trainer] host_timeout_s = {}: use at least 2 seconds (ranks beat every second)",
                t.host_timeout_s
            )));
        }
        if let Some(m) = t.max_minutes {
            if !(m.is_finite() && m > 0.0 && m <= 1e6) {
                return Err(invalid(format!("[trainer] max_minutes = {m}: use a finite number of minutes above 0")));
            }
        }
        if t.threads == 0 || t.threads > 256 {
            return Err(invalid(format!("[trainer] threads = {}: use 1..=256", t.threads)));
        }
        if t.step_ms > 3_600_000 {
            return Err(invalid(format!("[trainer] step_ms = {}: at most an hour", t.step_ms)));
        }
        if t.refresh_per_step > 4096 {
            return Err(invalid(format!("[trainer] refresh_per_step = {}: use 0..=4096", t.refresh_per_step)));
        }
        if let Some([w, h]) = spec.decoders.size {
            if w == 0 || h == 0 || w > 4096 || h > 4096 {
                return Err(invalid(format!("[decoders] size = [{w}, {h}]: use 1..=4096 pixels each")));
            }
        }
        let c = &spec.cache;
        if !(c.snapshot_s.is_finite() && c.snapshot_s >= 0.5) {
            return Err(invalid(format!("[cache] snapshot_s = {}: use at least 0.5 seconds", c.snapshot_s)));
        }
        let refreshers = spec.refreshers.count;
        match c.policy.as_str() {
            "trainer" if refreshers > 0 => {
                return Err(invalid(format!(
                    "[refreshers] count = {refreshers} with [cache] policy = \"trainer\": refreshers only work under \"whole\" or \"paper\""
                )))
            }
            "trainer" => {}
            "whole" | "paper" => {
                if refreshers == 0 || refreshers > 16 {
                    return Err(invalid(format!(
                        "[cache] policy = \"{}\" needs [refreshers] count = 1..=16 (got {refreshers})",
                        c.policy
                    )));
                }
                if trainer != TrainerKind::Torch {
                    return Err(invalid(format!(
                        "[cache] policy = \"{}\": refreshers embed with the torch trainer's network and weights; use [trainer] kind = \"torch\"",
                        c.policy
                    )));
                }
            }
            other => {
                return Err(invalid(format!("[cache] policy = \"{other}\": use \"trainer\", \"whole\" or \"paper\"")))
            }
        }
        if c.policy == "paper" {
            let window = PAPER_WINDOW_ANCHORS / spec.run.tuples_per_step.max(1) as u64;
            if c.paper_refresh_steps < window {
                return Err(invalid(format!(
                    "[cache] paper_refresh_steps = {}: a paper window's {PAPER_WINDOW_ANCHORS} anchors make up to {window} steps of {} tuples, all trained on its rows; use at least {window}",
                    c.paper_refresh_steps, spec.run.tuples_per_step
                )));
            }
        }
        if !(c.refresh_margin.is_finite() && c.refresh_margin >= 0.0) {
            return Err(invalid(format!(
                "[cache] refresh_margin = {}: use 0 (flat out) or a positive factor",
                c.refresh_margin
            )));
        }
        if c.max_age_steps == Some(0) {
            return Err(invalid("[cache] max_age_steps = 0: use at least 1 (or leave it out: no bound)".into()));
        }
        if spec.miners.max_lead_steps == Some(0) {
            return Err(invalid(
                "[miners] max_lead_steps = 0: use at least 1 (the mining batch after the trainer's is mined regardless)"
                    .into(),
            ));
        }
        if t.weights_every == 0 {
            return Err(invalid("[trainer] weights_every must be at least 1".into()));
        }
        if t.diagnostics_every == 0 {
            return Err(invalid("[trainer] diagnostics_every must be at least 1".into()));
        }
        if spec.refreshers.threads == 0 || spec.refreshers.threads > 256 {
            return Err(invalid(format!("[refreshers] threads = {}: use 1..=256", spec.refreshers.threads)));
        }
        let sv = &spec.supervise;
        if !(sv.hang_s.is_finite() && (sv.hang_s == 0.0 || sv.hang_s >= 1.0)) {
            return Err(invalid(format!("[supervise] hang_s = {}: use 0 (off) or at least 1 second", sv.hang_s)));
        }
        // A hung decoder is found after hang_s and its data plane restarted: the trainer waiting
        // for its batch must outwait both, or the restart saves nothing.
        let outwait = sv.hang_s + RESTART_ALLOWANCE_S;
        if sv.hang_s > 0.0 && (spec.trainer.timeout_s as f64) < outwait {
            return Err(invalid(format!(
                "[trainer] timeout_s = {} cannot outwait a hung decoder's restart: the launcher finds it hung after \
                 [supervise] hang_s = {} s and restarts the data plane within about {RESTART_ALLOWANCE_S} s more; use \
                 timeout_s >= {outwait:.0}, or a shorter hang_s",
                spec.trainer.timeout_s, sv.hang_s
            )));
        }
        if sv.restart_window_s == 0 || sv.backoff_ms > 600_000 {
            return Err(invalid(format!(
                "[supervise] restart_window_s = {} and backoff_ms = {}: a window of 1 s or more, a backoff of at most 10 min",
                sv.restart_window_s, sv.backoff_ms
            )));
        }
        if let Some(p) = &spec.run.synth {
            if !["tiny", "small", "full"].contains(&p.as_str()) {
                return Err(invalid(format!("[run] synth = \"{p}\": presets are tiny, small, full")));
            }
        }
        Ok(Self { spec_path: path.to_path_buf(), spec, run_id, trainer, hosts: Hosts::default() })
    }

    /// This launch as host `hosts.node_rank` of `hosts.nodes`, checked against the spec.
    pub fn on_hosts(mut self, hosts: Hosts) -> Result<Self, SpecError> {
        let invalid = |detail: String| SpecError::Invalid { path: self.spec_path.clone(), detail };
        if hosts.nodes == 0 || hosts.nodes > 64 || hosts.node_rank >= hosts.nodes {
            return Err(invalid(format!(
                "--nodes {} --node-rank {}: use 1..=64 hosts and a node rank below them",
                hosts.nodes, hosts.node_rank
            )));
        }
        if hosts.nodes > 1 {
            if hosts.master.is_none() {
                return Err(invalid("--nodes above 1 needs --master ADDR:PORT (the rendezvous on host 0)".into()));
            }
            if self.trainer == TrainerKind::Torch {
                return Err(invalid("several hosts need data-parallel ranks: [trainer] kind = \"python\"".into()));
            }
            if self.spec.refreshers.count > 0 {
                return Err(invalid("several hosts with refreshers: not supported yet (the trainer's embeddings keep each host's cache)".into()));
            }
            let world = (self.spec.trainer.ranks * hosts.nodes) as u64;
            if self.trainer == TrainerKind::Python && !self.spec.run.steps.is_multiple_of(world) {
                return Err(invalid(format!(
                    "[run] steps = {} on {} hosts of {} ranks: use a multiple of the {world} ranks (DDP needs every rank to train as many steps)",
                    self.spec.run.steps, hosts.nodes, self.spec.trainer.ranks
                )));
            }
        }
        self.hosts = hosts;
        Ok(self)
    }

    /// Data-parallel ranks on this host.
    pub fn local_ranks(&self) -> usize {
        if self.trainer == TrainerKind::Torch {
            1
        } else {
            self.spec.trainer.ranks
        }
    }

    /// Data-parallel ranks of the run, all hosts.
    pub fn world_ranks(&self) -> usize {
        self.local_ranks() * self.hosts.nodes
    }

    /// The global rank of this host's rank `local`.
    pub fn global_rank(&self, local: usize) -> usize {
        self.hosts.node_rank * self.local_ranks() + local
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = "[run]\nstore = \"runs/tiny\"\nsteps = 10\n";

    fn parse(text: &str) -> Result<Launch, SpecError> {
        Launch::from_str(Path::new("deploy/x.toml"), text, None)
    }

    #[test]
    fn a_minimal_spec_gets_the_papers_defaults_and_the_file_name_as_run_id() {
        let l = parse(GOOD).unwrap();
        assert_eq!(l.run_id, "x");
        assert_eq!((l.spec.mining.positives, l.spec.mining.negatives), (12, 12));
        assert!(l.spec.mining.hp && l.spec.mining.pn);
        assert_eq!(l.spec.run.tuples_per_step, 2);
        assert_eq!(l.trainer, TrainerKind::Null);
        assert!(l.spec.trainer.timeout_s as f64 >= l.spec.supervise.hang_s + RESTART_ALLOWANCE_S);
        assert!(parse(&format!("{GOOD}[trainer]\ntimeout_s = 5\n[supervise]\nhang_s = 0\n")).is_ok(), "no hang check");
        assert_eq!(Launch::from_str(Path::new("a.toml"), GOOD, Some("other")).unwrap().run_id, "other");
    }

    #[test]
    fn several_hosts_need_a_rendezvous_ranks_and_a_step_count_all_ranks_share() {
        let py = format!("{GOOD}[trainer]\nkind = \"python\"\ncommand = [\"python\", \"t.py\"]\nranks = 1\n");
        let hosts = |nodes, node_rank, master: bool| Hosts {
            nodes,
            node_rank,
            master: master.then(|| ("10.0.0.1".to_string(), 29500)),
        };
        let l = parse(&py).unwrap().on_hosts(hosts(2, 1, true)).unwrap();
        assert_eq!((l.local_ranks(), l.world_ranks(), l.global_rank(0)), (1, 2, 1));
        let err = |text: &str, h: Hosts| parse(text).unwrap().on_hosts(h).unwrap_err().to_string();
        assert!(err(&py, hosts(2, 0, false)).contains("--master"));
        assert!(err(&py, hosts(2, 2, true)).contains("node rank"));
        assert!(err(&py.replace("steps = 10", "steps = 11"), hosts(2, 0, true)).contains("multiple of the 2 ranks"));
        assert!(err(&format!("{GOOD}[trainer]\nkind = \"torch\"\n"), hosts(2, 0, true)).contains("kind = \"python\""));
        assert_eq!(parse(GOOD).unwrap().on_hosts(Hosts::default()).unwrap().world_ranks(), 1);
    }

    #[test]
    fn bad_specs_name_the_file_and_the_key() {
        let cases = [
            (format!("{GOOD}[miners]\ncout = 2\n"), "cout"),
            ("[run]\nstore = \"s\"\n".to_string(), "steps"),
            (format!("{GOOD}[miners]\ncount = 0\n"), "[miners] count = 0"),
            (format!("{GOOD}[trainer]\nkind = \"gpu\"\n"), "known kinds"),
            (format!("{GOOD}[mining]\npositives = 30\n"), "at most"),
            (format!("{GOOD}[run2]\n"), "run2"),
            ("[run]\nstore = \"s\"\nsteps = 1\ntuples_per_step = 3\n".to_string(), "a batch holds"),
            ("[run]\nid = \"a b\"\nstore = \"s\"\nsteps = 1\n".to_string(), "run id"),
            (format!("{GOOD}[trainer]\nmax_minutes = inf\n"), "max_minutes = inf"),
            (format!("{GOOD}[trainer]\nmax_minutes = -1.0\n"), "max_minutes"),
            (format!("{GOOD}[cache]\nsnapshot_s = 0\n"), "snapshot_s = 0"),
            (format!("{GOOD}[cache]\npolicy = \"whole\"\n"), "needs [refreshers] count"),
            (format!("{GOOD}[cache]\npolicy = \"whole\"\n[refreshers]\ncount = 1\n"), "kind = \"torch\""),
            (format!("{GOOD}[cache]\npolicy = \"lru\"\n"), "policy = \"lru\""),
            (format!("{GOOD}[trainer]\nkind = \"torch\"\nranks = 2\n"), "need kind = \"python\""),
            (format!("{GOOD}[trainer]\nkind = \"python\"\n"), "needs command"),
            (format!("{GOOD}[trainer]\ncommand = [\"python\", \"t.py\"]\n"), "only for kind = \"python\""),
            (format!("{GOOD}[trainer]\nranks = 0\n"), "ranks = 0"),
            (format!("{GOOD}[refreshers]\ncount = 2\n"), "only work under"),
            (format!("{GOOD}[supervise]\nhang_s = nan\n"), "hang_s"),
            (format!("{GOOD}[supervise]\nrestart_window_s = 0\n"), "restart_window_s"),
            (format!("{GOOD}[decoders]\nsize = [0, 10]\n"), "size"),
            (format!("{GOOD}[mining]\nr1 = 30.0\nr2 = 25.0\n"), "must be below"),
            (format!("{GOOD}[mining]\nmax_yaw_deg = 0.0\n"), "max_yaw_deg"),
            (format!("{GOOD}[mining]\nanchors = \"balanced\"\n"), "anchors = `balanced`: use reference-metre or"),
            (format!("{GOOD}[decoders]\nclutter = 1.5\n"), "clutter = 1.5"),
            (format!("{GOOD}[decoders]\nfog_density = 0.0\n"), "fog_density = 0"),
            (format!("{GOOD}[trainer]\ndiagnostics_every = 0\n"), "diagnostics_every"),
            (format!("{GOOD}[trainer]\nmargin = -0.1\n"), "margin = -0.1"),
            (format!("{GOOD}[trainer]\nlr_schedule = \"step\"\n"), "lr_decay_steps"),
            (format!("{GOOD}[trainer]\nlr_schedule = \"linear\"\n"), "lr_schedule = \"linear\""),
            (format!("{GOOD}[trainer]\nlr_schedule = \"step\"\nlr_decay_steps = 10\nlr_decay = 2.0\n"), "decay 2"),
            (format!("{GOOD}[trainer]\nlr_min = -1.0\n"), "lr min -1"),
            (format!("{GOOD}[miners]\nmax_lead_steps = 0\n"), "max_lead_steps = 0"),
            // The old default: the trainer gave up as the launcher restarted a hung decoder.
            (format!("{GOOD}[trainer]\ntimeout_s = 60\n"), "timeout_s = 60 cannot outwait"),
            (format!("{GOOD}[trainer]\ntimeout_s = 40\n[supervise]\nhang_s = 15\n"), "timeout_s >= 45"),
        ];
        for (text, needle) in cases {
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.contains("deploy/x.toml") && e.contains(needle), "{needle}: {e}");
        }
    }

    #[test]
    fn the_shipped_specs_are_valid() {
        // The run-time variable: a test binary reused after the clone moved keeps the old path.
        let dir = std::env::var_os("CARGO_MANIFEST_DIR")
            .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
            .join("../../deploy");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                Launch::from_file(&p, None).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 3, "deploy/ ships the tiny, demo and bench specs");
    }

    #[test]
    fn the_comparison_specs_change_only_what_they_name() {
        // `quarry ablate` reads a difference between two recipes as the effect of what they
        // change; the docs name that change, and nothing else may ride along.
        let dir = std::env::var_os("CARGO_MANIFEST_DIR")
            .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
            .join("../../deploy");
        let load = |f: &str| Launch::from_file(&dir.join(f), None).unwrap().spec;
        type Undo = fn(&mut Spec, &Spec);
        // The two halves of the paper's headline change, and the baseline that makes both.
        fn loss(s: &mut Spec, b: &Spec) {
            (s.trainer.loss, s.trainer.volume_form) = (b.trainer.loss.clone(), b.trainer.volume_form.clone());
        }
        fn hard_examples(s: &mut Spec, b: &Spec) {
            (s.mining.hp, s.mining.pn) = (b.mining.hp, b.mining.pn);
        }
        // The paper's baseline: triplet loss without hard positives or pairwise negatives.
        fn triplet(s: &mut Spec, b: &Spec) {
            loss(s, b);
            hard_examples(s, b);
        }
        let pairs: [(&str, &str, Undo); 12] = [
            ("demo.toml", "ablate-triplet.toml", triplet),
            // The other two cells of the paper's 2 x 2: the loss alone, the hard examples alone.
            ("demo.toml", "ablate-triplet-hppn.toml", loss),
            ("demo.toml", "ablate-volume.toml", hard_examples),
            ("nordland.toml", "nordland-triplet.toml", triplet),
            ("ablate-long.toml", "ablate-long-triplet.toml", triplet),
            ("ablate-long-half.toml", "ablate-long-half-triplet.toml", triplet),
            ("demo.toml", "ablate-ms.toml", loss),
            ("demo.toml", "ablate-balanced.toml", |s, b| s.mining.anchors = b.mining.anchors.clone()),
            ("demo.toml", "ablate-eighth.toml", |s, b| s.decoders.size = b.decoders.size),
            ("ablate-long.toml", "ablate-long-eighth.toml", |s, b| s.decoders.size = b.decoders.size),
            // Half resolution in the long budget's time: fewer, dearer steps.
            ("ablate-long.toml", "ablate-long-half.toml", |s, b| {
                (s.decoders.size, s.run.steps) = (b.decoders.size, b.run.steps);
            }),
            ("demo.toml", "ablate-long.toml", |s, b| {
                (s.run.steps, s.trainer.max_minutes) = (b.run.steps, b.trainer.max_minutes);
            }),
        ];
        for (base, other, undo) in pairs {
            let (b, mut o) = (load(base), load(other));
            assert_ne!(format!("{b:?}"), format!("{o:?}"), "{other} changes something");
            undo(&mut o, &b);
            assert_eq!(format!("{o:?}"), format!("{b:?}"), "{other} is {base} with only its named change");
        }
    }

    #[test]
    fn the_scale_specs_differ_only_in_their_store() {
        // docs/scale.md compares the two launches as the same recipe on two stores.
        let dir = std::env::var_os("CARGO_MANIFEST_DIR")
            .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
            .join("../../deploy");
        for (a, b) in [("scale-1m.toml", "scale-50k.toml"), ("scale-null-1m.toml", "scale-null-50k.toml")] {
            let big = Launch::from_file(&dir.join(a), None).unwrap().spec;
            let small = Launch::from_file(&dir.join(b), None).unwrap().spec;
            assert_ne!(big.run.store, small.run.store);
            let mut same = big.clone();
            (same.run.store, same.run.synth) = (small.run.store.clone(), small.run.synth.clone());
            assert_eq!(format!("{same:?}"), format!("{small:?}"), "{a} and {b}");
        }
    }
}
