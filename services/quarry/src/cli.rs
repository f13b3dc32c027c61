//! Command-line syntax: raw values only; [`crate::run`] validates them into settings.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// quarry: train retrieval-localization networks on a million geo-tagged images.
#[derive(Debug, Parser)]
#[command(name = "quarry", version, about, long_about = None)]
pub struct Cli {
    /// More log output (-v: debug, -vv: trace). RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Top-level commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The main job, about 25 minutes on 2 cores: build the `small` synthetic world (once, ~2
    /// min), evaluate raw pixels and the untrained network, train for 5,000 steps (~20 minutes)
    /// in a multi-process launch (deploy/demo.toml), evaluate again and print the accuracy table,
    /// its verdict, charts and TensorBoard scalars (under `--dir`).
    Demo(DemoArgs),
    /// Render the built-in synthetic world (a RobotCar stand-in) into a store.
    Synth(SynthArgs),
    /// Import datasets into stores, inspect and verify them (`quarry synth` renders the
    /// synthetic one).
    #[command(subcommand)]
    Store(StoreCommand),
    /// Benchmarks: each prints its figures beside the baseline it ran in the same run.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Start a multi-process run from a spec (deploy/*.toml) and supervise it to the end.
    Launch(LaunchArgs),
    /// The paper's retrieval table for a store: raw pixels, untrained and trained networks.
    Eval(EvalArgs),
    /// One recipe on several worlds: combines their eval.json (e.g. of `quarry demo --seed S
    /// --dir D` runs) into one table of the mean and range per condition, and checks the
    /// demo's bar on each world.
    EvalWorlds(EvalWorldsArgs),
    /// Recipes with their noise: each launch spec trained `--repeats` times on each synthetic
    /// world (`--worlds`, validation worlds 2 and 5 by default) with different training seeds,
    /// as the demo trains one; prints every figure as mean ± sd over the runs, each recipe
    /// against the first, and the demo's bar per world. Resumes: finished runs are reused.
    Ablate(AblateArgs),
    /// What a network sees of each condition: for places of the test region, how much of the
    /// place survives each stage of the small CNN (image at 60 × 45, per-image
    /// standardisation, first layer, whitened descriptor) under each condition, with rain's
    /// image effects added to overcast views, and (--counterfactual) with one part of a
    /// condition's look re-rendered at a time; and a sheet of the input stages.
    Look(LookArgs),
    /// Where were these images taken? A trained network matches query images (a store, or a
    /// folder of plain images) against a database store: the top-k database images with their
    /// positions and descriptor distances, and the top-1's position as the estimate (CSV or
    /// JSON). The database's descriptors are computed once and cached beside the checkpoint.
    Localize(LocalizeArgs),
    /// A trained network that leaves quarry: its weights as safetensors in PyTorch naming and a
    /// config, which `quarry.models.load(DIR)` (the Python package) rebuilds and loads.
    Export(ExportArgs),
    /// Run one process of a run (what `quarry launch` starts): miner, decoder, feature-cache,
    /// null-trainer. `quarry serve <role> --help` lists its flags.
    #[command(hide = true)]
    Serve(ServeArgs),
}

/// The query set of `quarry eval`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EvalSplit {
    /// The test region: queries of the set-aside traversals against the reference traversal.
    Test,
    /// The validation set: the same traversals outside the test region.
    Val,
}

/// `quarry eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Store with reference and query traversals.
    #[arg(long)]
    pub store: PathBuf,
    /// Checkpoints to evaluate (a checkpoint directory, or a directory with `latest`); repeat.
    #[arg(long)]
    pub checkpoint: Vec<PathBuf>,
    /// Row names of the checkpoints, in order (default: "trained <arch>").
    #[arg(long = "name")]
    pub names: Vec<String>,
    /// Add a row for a randomly initialised network: small, small-relu, vgg16-netvlad, vgg16-flat.
    #[arg(long)]
    pub untrained: Option<String>,
    /// Seed of the untrained network.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Leave out the raw-pixel row.
    #[arg(long)]
    pub no_raw_pixels: bool,
    /// PCA-whitened dimension.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Train images the PCA is fitted on (the paper: 5000).
    #[arg(long, default_value_t = 5000)]
    pub pca_images: usize,
    /// Queries per condition (evenly subsampled).
    #[arg(long, default_value_t = 1500)]
    pub max_queries: usize,
    /// Which queries: the test region's (the figures to report), or the validation set (the
    /// query traversals outside the test region against the reference traversal's train
    /// images: for choosing settings and checkpoints without looking at the test region).
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    pub split: EvalSplit,
    /// Thresholds in metres, comma-separated (default 5,10,15; 0.5,1,1.5 for COLD stores).
    #[arg(long)]
    pub thresholds: Option<String>,
    /// Reference spacing L in metres: references closer than this to the previous kept one
    /// are dropped (the paper: 0, all references).
    #[arg(long, default_value_t = 0.0)]
    pub spacing: f64,
    /// Radius of Recall@N in metres: a query counts when any of its top N references lies
    /// this close (default 25; 2.5 for COLD stores).
    #[arg(long)]
    pub recall_m: Option<f64>,
    /// Images per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Image size WxH the networks see (default: the size each checkpoint trained at, else the
    /// store's; `[decoders] size` of a launch is what its network trained at).
    #[arg(long, value_parser = quarry_store::codec::parse_size)]
    pub size: Option<(u32, u32)>,
    /// Where eval.json, the charts (eval-<k>-<row>.png per row; eval.png is the last row) and
    /// the TensorBoard scalars (events.out.tfevents.*) go.
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
}

/// Which database images `quarry localize` matches against.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DatabaseImages {
    /// The reference traversal when the store has one, else every image.
    Auto,
    /// The reference traversal (the test region's map).
    Reference,
    /// Every image of the store.
    All,
}

/// Which images of a query store `quarry localize` localizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum QueryImages {
    /// The set-aside query traversals (one per condition).
    Query,
    /// The test region's images of the training traversals.
    Test,
    /// Every image of the store.
    All,
}

/// `quarry localize`.
#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The store whose images (with positions) the queries are matched against.
    #[arg(long, required_unless_present = "database_csv", conflicts_with = "database_csv")]
    pub database: Option<PathBuf>,
    /// Or a folder of images with positions: a CSV in `quarry store import csv`'s format
    /// (`name,easting,northing,yaw,timestamp,sequence,condition`), imported once into a store
    /// kept in the checkpoint's `localize/` folder.
    #[arg(long, requires = "database_root")]
    pub database_csv: Option<PathBuf>,
    /// The folder the CSV's names are relative to.
    #[arg(long)]
    pub database_root: Option<PathBuf>,
    /// Which of its images form the database.
    #[arg(long, value_enum, default_value_t = DatabaseImages::Auto)]
    pub database_images: DatabaseImages,
    /// A trained checkpoint (a checkpoint directory, or a directory with `latest`); the
    /// database's descriptors are cached in its `localize/` folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Query images from a store: their positions are known, so each answer gets its error.
    #[arg(long, conflicts_with = "images", required_unless_present = "images")]
    pub queries: Option<PathBuf>,
    /// Which images of the query store.
    #[arg(long, value_enum, default_value_t = QueryImages::Query)]
    pub query_images: QueryImages,
    /// Query images from a folder of plain images (.jpg, .jpeg, .png; resized to the
    /// database's size; no positions).
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Database images per query, nearest first.
    #[arg(long, default_value_t = 5)]
    pub k: usize,
    /// PCA-whitened dimension (as `quarry eval`).
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Train images of the database store the PCA is fitted on.
    #[arg(long, default_value_t = 5000)]
    pub pca_images: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// The answers: a `.json` file gets JSON (one object per query), anything else CSV (one
    /// row per query and neighbour).
    #[arg(long, default_value = "localize.csv")]
    pub out: PathBuf,
}

/// `quarry export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A checkpoint directory, or a directory with `latest`.
    pub checkpoint: PathBuf,
    /// Where model.safetensors and config.json go.
    #[arg(long)]
    pub out: PathBuf,
}

/// `quarry eval-worlds`.
#[derive(Debug, Args)]
pub struct EvalWorldsArgs {
    /// eval.json files, or directories holding `eval.json` or `eval/eval.json` (a demo's
    /// `--dir`); one per world.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Threshold of the table, metres.
    #[arg(long, default_value_t = crate::SYNTHETIC_AT_M)]
    pub at: f64,
    /// Points the trained network's cross-condition mean must stand above both baselines.
    #[arg(long, default_value_t = crate::SYNTHETIC_MARGIN)]
    pub margin: f64,
    /// Also write the table and the bar as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `quarry ablate`.
#[derive(Debug, Args)]
pub struct AblateArgs {
    /// A recipe: a launch spec (deploy/*.toml), named by its file name; repeat. The first is
    /// the reference the others are compared with.
    #[arg(long = "spec", required = true)]
    pub specs: Vec<PathBuf>,
    /// The worlds, comma-separated: seeds of synthetic worlds (choose settings on the validation
    /// worlds 2 and 5; report on 1, 3 and 4), or `nordland` (the real summer/winter images of
    /// `--nordland`, its test stretch).
    #[arg(long, value_delimiter = ',', default_value = "2,5")]
    pub worlds: Vec<String>,
    /// Runs per recipe and world; run r trains with the spec's `[run] seed` + r, so every
    /// recipe meets the same seeds.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// The training seeds, comma-separated, instead of `--repeats`' (the spec's seed and the
    /// next ones): to add one seed's runs alone, e.g. `--seeds 3` beside runs of seeds 1 and 2
    /// that another machine trained; a later `--repeats 3` reuses them.
    #[arg(long, value_delimiter = ',', conflicts_with = "repeats")]
    pub seeds: Vec<u64>,
    /// Training budget of each run in minutes (default: each spec's `max_minutes`).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Working directory: a store per world (`<dir>/world-<w>/<preset>`), a run per recipe,
    /// world and seed (`<dir>/world-<w>/<recipe>/seed-<s>`), and the report (`ablate.json`).
    #[arg(long, default_value = "runs/ablate")]
    pub dir: PathBuf,
    /// Size preset of the worlds.
    #[arg(long, value_enum, default_value = "small")]
    pub preset: PresetArg,
    /// Threshold of the table, metres (default: 10 m on synthetic worlds; on Nordland the
    /// strict one, the same frame, as its demo's bar).
    #[arg(long)]
    pub at: Option<f64>,
    /// Points the trained network's cross-condition mean must stand above both baselines
    /// (default: 5 on synthetic worlds, 10 on Nordland, as the demo's bars).
    #[arg(long)]
    pub margin: Option<f64>,
    /// Train images the evaluation's PCA is fitted on.
    #[arg(long, default_value_t = 5000)]
    pub pca_images: usize,
    /// Train nothing: the report of the runs already finished.
    #[arg(long)]
    pub report_only: bool,
    /// The queries reported: each world's test queries (the table written after training), or
    /// its validation split (Nordland: the validation stretch), each finished run's checkpoint
    /// evaluated on it once into `<run>/eval-val` (~1-3 min a run) and the report written as
    /// `ablate-val.json`: to choose between recipes on a world's own validation data.
    #[arg(long, value_enum, default_value = "test")]
    pub split: EvalSplit,
    /// Nordland's folder (summer/, winter/, low_texture.txt), for `--worlds nordland`.
    #[arg(long, default_value = "../shared/data/nordland")]
    pub nordland: PathBuf,
}

/// `quarry look`.
#[derive(Debug, Args)]
pub struct LookArgs {
    /// Store with a reference traversal and query traversals (e.g. runs/demo/small).
    #[arg(long)]
    pub store: PathBuf,
    /// A trained checkpoint (a checkpoint directory, or one with `latest`); default: the untrained
    /// small network.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Seed of the untrained network.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Reference places measured (evenly along the reference traversal).
    #[arg(long, default_value_t = 300)]
    pub places: usize,
    /// Write the sheet here (PNG): per condition a row, per place image | standardised | first layer.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Re-render this condition's views (e.g. rain) with one part of their look at a time
    /// (light, sky, fog, wet road, tint, noise, streaks) taken from the reference condition's,
    /// and measure each: which part the network is sensitive to. Needs a store `quarry synth`
    /// built (its world is regenerated from the manifest).
    #[arg(long)]
    pub counterfactual: Option<String>,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
}

/// `quarry launch`.
#[derive(Debug, Args)]
pub struct LaunchArgs {
    /// Launch spec (see deploy/README.md).
    pub spec: PathBuf,
    /// Run id (default: the spec's `[run] id`, else its file name); two runs at once need two.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Directory of the process logs, metrics.jsonl and the TensorBoard scalars
    /// (default: runs/launch/<run id>).
    #[arg(long)]
    pub log_dir: Option<PathBuf>,
    /// Plain progress lines instead of the live bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Continue from the trainer's latest checkpoint (same spec, same --log-dir or checkpoint_dir).
    #[arg(long)]
    pub resume: bool,
    /// Start afresh although the checkpoint directory holds an earlier run's checkpoints
    /// (they are removed; without this the launch refuses).
    #[arg(long)]
    pub force: bool,
    /// Hosts of the run: each runs its own data plane for its own ranks (`[trainer] ranks`
    /// each), and all ranks form one torch.distributed group.
    #[arg(long, default_value_t = 1)]
    pub nodes: usize,
    /// This host's place among them (0: the one whose rank 0 holds the rendezvous).
    #[arg(long, default_value_t = 0)]
    pub node_rank: usize,
    /// The rendezvous of all hosts' ranks, ADDR:PORT on host 0 (needed with --nodes above 1).
    #[arg(long, value_parser = parse_master)]
    pub master: Option<(String, u16)>,
}

fn parse_master(s: &str) -> Result<(String, u16), String> {
    let (addr, port) = s.rsplit_once(':').ok_or_else(|| format!("`{s}`: expected ADDR:PORT, e.g. 10.0.0.1:29500"))?;
    let port = port.parse::<u16>().map_err(|_| format!("`{s}`: the port must be 1..=65535"))?;
    if addr.is_empty() || port == 0 {
        return Err(format!("`{s}`: expected ADDR:PORT, e.g. 10.0.0.1:29500"));
    }
    Ok((addr.to_string(), port))
}

/// `quarry serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Which process.
    pub role: String,
    /// Its flags.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<std::ffi::OsString>,
}

/// Size presets.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PresetArg {
    /// About 2k images (tests).
    Tiny,
    /// About 50k images (the demo).
    Small,
    /// 1M+ images (RobotCar scale; use --metadata-only for mining work).
    Full,
}

/// Record codecs.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum CodecArg {
    /// JPEG (lossy, smallest; quality from --quality).
    Jpeg,
    /// PNG (lossless).
    Png,
    /// Raw HWC RGB u8 compressed with zstd (lossless, fastest to decode).
    RawZstd,
}

/// Encoding options shared by every command that writes a store.
#[derive(Debug, Args)]
pub struct EncodeArgs {
    /// Codec of the records.
    #[arg(long, value_enum, default_value = "jpeg")]
    pub codec: CodecArg,
    /// JPEG quality (1-100).
    #[arg(long, default_value_t = 90, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub quality: u8,
    /// zstd level for raw-zstd.
    #[arg(long, default_value_t = 3)]
    pub zstd_level: i32,
    /// Continue an interrupted build of the same output instead of starting over.
    #[arg(long)]
    pub resume: bool,
}

/// `quarry demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Working directory of the demo: the store (`<dir>/<preset>`), the launch's logs, metrics and
    /// TensorBoard scalars (`<dir>/launch`), the tables and charts (`<dir>/eval`).
    #[arg(long, default_value = "runs/demo")]
    pub dir: PathBuf,
    /// Size preset of the world.
    #[arg(long, value_enum, default_value = "small")]
    pub preset: PresetArg,
    /// Seed of the world.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Launch spec of the training run (its store is replaced by the demo's).
    #[arg(long, default_value = "deploy/demo.toml")]
    pub spec: PathBuf,
    /// Training budget in minutes (default: the spec's `max_minutes`).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Train images the evaluation's PCA is fitted on.
    #[arg(long, default_value_t = 5000)]
    pub pca_images: usize,
    /// The data: the rendered town (`synthetic`), or Nordland's real summer and winter images
    /// (`nordland`, read from --nordland; trained with deploy/nordland.toml unless --spec).
    #[arg(long, value_enum, default_value = "synthetic")]
    pub data: DemoData,
    /// Nordland's folder (summer/, winter/, low_texture.txt).
    #[arg(long, default_value = "../shared/data/nordland")]
    pub nordland: PathBuf,
}

/// The demo's data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DemoData {
    /// The synthetic town (`--preset`, `--seed`).
    Synthetic,
    /// Nordland, summer and winter.
    Nordland,
}

/// `quarry synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output store directory (replaced atomically when the build completes).
    #[arg(short, long)]
    pub out: PathBuf,
    /// Size preset.
    #[arg(long, value_enum, default_value = "tiny", conflicts_with = "images")]
    pub preset: PresetArg,
    /// Approximate number of images instead of a preset.
    #[arg(long)]
    pub images: Option<u64>,
    /// Seed: the same seed gives the same store, byte for byte.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Positions, headings and conditions only, no pixels (for mining work at scale).
    #[arg(long)]
    pub metadata_only: bool,
    /// Image width (height follows at 3:4).
    #[arg(long, default_value_t = 240)]
    pub width: u32,
    /// Encoding.
    #[command(flatten)]
    pub encode: EncodeArgs,
}

/// `quarry store ...`.
#[derive(Debug, Subcommand)]
pub enum StoreCommand {
    /// Import a dataset into a store.
    #[command(subcommand)]
    Import(ImportCommand),
    /// Counts per sequence, condition and split, extent, spacing, a contact sheet and the
    /// raw-pixel retrieval baseline (same- vs cross-condition).
    Inspect(InspectArgs),
    /// Check every record (header, CRC32C, optionally decode) and list corrupt ones by id.
    Verify(VerifyArgs),
}

/// `quarry store inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Store directory.
    pub store: PathBuf,
    /// Where to write the contact sheet PNG (default: `<store>-contact.png`).
    #[arg(long)]
    pub sheet: Option<PathBuf>,
    /// Skip the raw-pixel retrieval baseline.
    #[arg(long)]
    pub no_baseline: bool,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `quarry store verify`.
#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// Store directory.
    pub store: PathBuf,
    /// Also decode every record (slower; catches payloads with a valid CRC that do not decode).
    #[arg(long)]
    pub decode: bool,
}

/// Options every importer shares.
#[derive(Debug, Args)]
pub struct ImportCommon {
    /// Output store directory.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Resize so the longer side has this many pixels (the paper: 240).
    #[arg(long, default_value_t = 240)]
    pub longer_side: u32,
    /// Encoding.
    #[command(flatten)]
    pub encode: EncodeArgs,
    /// Test region, chosen by place: share:F (the half of the route, across its main
    /// direction, holding the share F of the reference traversal's images at its east or
    /// north end; default share:0.25), box:E0,N0,E1,N1 (metres), or none (split by traversal
    /// only: evaluation then reports places the network was trained on). `vpr` keeps the data
    /// set's own train/val/test folders and draws only the buffer (none: not even that).
    #[arg(long)]
    pub test_region: Option<String>,
    /// Images outside the test region closer than this to one inside go to val, metres
    /// (default: the data set's negative radius, 25 m; 4 m for COLD).
    #[arg(long)]
    pub buffer_m: Option<f64>,
    /// Split of the query traversals' images outside the test region: val (held out; the
    /// queries of `quarry eval --split val`) or train (default: val for robotcar and cold,
    /// which have other traversals to train on; train for pittsburgh and csv).
    #[arg(long)]
    pub queries_outside: Option<String>,
}

/// `quarry store import ...`.
#[derive(Debug, Subcommand)]
pub enum ImportCommand {
    /// A CSV `name,easting,northing,yaw,timestamp,sequence,condition` and an image root.
    Csv {
        /// The CSV file (header row required; yaw in radians, timestamp in µs).
        csv: PathBuf,
        /// Directory the `name` column is relative to.
        #[arg(long)]
        images: PathBuf,
        /// Split of every row that does not give one in a `split` column (train, val, test,
        /// query, reference); no test region is drawn then. Without it and without a `split`
        /// column the splits are drawn by place (--test-region) from --reference and --queries.
        #[arg(long)]
        split: Option<String>,
        /// Reference sequence for a split by place (default: the CSV's first sequence).
        #[arg(long)]
        reference: Option<String>,
        /// Query sequences for a split by place (default: every sequence but the reference).
        #[arg(long, value_delimiter = ',')]
        queries: Vec<String>,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
    /// Oxford RobotCar: `<date>/stereo/centre/*.png` (Bayer GBRG), `<date>/stereo.timestamps`, `<date>/gps/ins.csv`.
    Robotcar {
        /// Root holding one folder per traversal date.
        root: PathBuf,
        /// Traversal folder names to import (default: all under the root).
        #[arg(long, value_delimiter = ',')]
        sequences: Vec<String>,
        /// Reference traversal (its images get split `reference`; default: the paper's 2014-12-02-15-30-08).
        #[arg(long, default_value = "2014-12-02-15-30-08")]
        reference: String,
        /// Query traversals (split `query`; default: the paper's sun, night, snow and roadworks dates).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "2014-11-18-13-20-12,2014-12-17-18-18-43,2015-02-03-08-45-10,2015-08-14-14-54-57"
        )]
        queries: Vec<String>,
        /// Keep every n-th image only.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
    /// Pittsburgh 30k/250k: a NetVLAD `dbStruct` .mat file (or the plain variant) and the image root.
    Pittsburgh {
        /// The .mat file.
        mat: PathBuf,
        /// Directory holding the database and query images named in the .mat file.
        #[arg(long)]
        images: PathBuf,
        /// Query image directory, if separate from --images.
        #[arg(long)]
        queries_root: Option<PathBuf>,
        /// Keep pitch-2 views (dropped by default, as in the paper).
        #[arg(long)]
        keep_pitch2: bool,
        /// Drop references farther than this from every query (metres; the paper: 100). 0 keeps all.
        #[arg(long, default_value_t = 100.0)]
        max_ref_dist: f64,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
    /// The field's VPR layout: `images/{train,val,test}/{database,queries*}/` with the labels in
    /// the file name, `@UTM_east@UTM_north@zone@letter@lat@lon@pano@tile@heading@pitch@roll@height@timestamp@note@.jpg`
    /// (only the UTM pair required). Heading: degrees clockwise from north (stored as yaw
    /// π/2 − heading); when any image lacks one, positives are not filtered by heading.
    /// Condition: the note field, else the set folder's name. One UTM zone per store.
    Vpr {
        /// Data set root (holding `images/`, or the split folders themselves).
        root: PathBuf,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
    /// Nordland (NRK railway line, summer and winter): `ROOT/{summer,winter}/images-NNNNN.png`
    /// and `low_texture.txt`. Places from the frame index (--spacing-m a frame), the same frame
    /// in the other season the only true match; train the first half of the line, validation the
    /// third quarter, test the last, --buffer-frames left out between them; summer is the map,
    /// winter the queries (low-texture frames a condition of their own).
    Nordland {
        /// Folder holding summer/, winter/ and low_texture.txt.
        #[arg(default_value = "../shared/data/nordland")]
        root: PathBuf,
        /// Metres between consecutive frames.
        #[arg(long, default_value_t = 100.0)]
        spacing_m: f64,
        /// Frames left out between two stretches.
        #[arg(long, default_value_t = 2)]
        buffer_frames: usize,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
    /// COLD Freiburg: `seq<k>_<condition><n>/std_cam/t<sec>_x<m>_y<m>_a<rad>.jpeg`.
    Cold {
        /// Root holding the sequence folders.
        root: PathBuf,
        /// Reference sequence folder (the paper: seq3_cloudy1).
        #[arg(long, default_value = "seq3_cloudy1")]
        reference: String,
        /// Query sequence folders (the paper: seq3_cloudy2, seq3_sunny1).
        #[arg(long, value_delimiter = ',', default_value = "seq3_cloudy2,seq3_sunny1")]
        queries: Vec<String>,
        /// Common options.
        #[command(flatten)]
        common: ImportCommon,
    },
}

/// `quarry bench ...`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Random-access read and decode throughput of a store, beside memcpy and decode-only limits.
    Store(BenchStoreArgs),
    /// Mining throughput: quarry (paper cache, whole cache) against the reference algorithm.
    Mining(BenchMiningArgs),
    /// Tuples/s the multi-process pipeline delivers, beside the decode-only limit, inline
    /// mining + decoding, and a copying transport; worker scaling and input stall.
    Pipeline(BenchPipelineArgs),
    /// The shared feature cache at scale: memory, the in-place update rate while a miner
    /// searches, search throughput with and without updates, refresh throughput per refresher.
    Cache(BenchCacheArgs),
}

/// `quarry bench cache`.
#[derive(Debug, Args)]
pub struct BenchCacheArgs {
    /// Rows of the cache (a metadata-only world of this size: random unit rows).
    #[arg(long, default_value_t = 1_000_000)]
    pub images: u64,
    /// Row dimension.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Seconds per search measurement (each interleaved twice: with and without updates).
    #[arg(long, default_value_t = 8.0)]
    pub seconds: f64,
    /// Store with pixels for the refresh throughput (skipped when missing).
    #[arg(long, default_value = "runs/demo/small")]
    pub store: PathBuf,
    /// Images embedded per refresh measurement.
    #[arg(long, default_value_t = 512)]
    pub refresh_images: usize,
    /// Also time a VGG16 + NetVLAD forward pass at 240 × 180 on this CPU (slow).
    #[arg(long)]
    pub vgg16: bool,
    /// Staleness bound (steps) the refresh estimates are given for.
    #[arg(long, default_value_t = 1000)]
    pub max_age_steps: u64,
    /// Trainer pace (steps/s) the refresher count is given for (the demo measures ~5.5).
    #[arg(long, default_value_t = 5.5)]
    pub steps_per_s: f64,
    /// Images a training step processes (the paper: 2 tuples of 1 + 12 + 12), for the estimates.
    #[arg(long, default_value_t = 50)]
    pub step_images: u64,
    /// Directory of the shared matrix (a tmpfs, as in a run).
    #[arg(long, default_value = "/dev/shm")]
    pub dir: PathBuf,
    /// Directory the snapshot figures write to (a disk, as a run's snapshot in its log directory).
    #[arg(long, default_value = "runs/bench")]
    pub snapshot_dir: PathBuf,
    /// Share of rows present in the sparse snapshot figure (a paper-policy run holds the rows
    /// of the windows it refreshed).
    #[arg(long, default_value_t = 0.05)]
    pub snapshot_present: f64,
    /// Rows/s the writer process applies (0: as fast as it can). The default is twice what a
    /// 1M-row cache needs under a 1,000-step bound at 10 steps/s.
    #[arg(long, default_value_t = 20_000.0)]
    pub update_rate: f64,
    /// Search threads (default: 1, one miner; the writer takes another core).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Interleaved rounds of (without, with) updates.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Internal: run as the writer process of this matrix for this many seconds.
    #[arg(long, hide = true)]
    pub writer: Option<PathBuf>,
}

/// `quarry bench pipeline`.
#[derive(Debug, Args)]
pub struct BenchPipelineArgs {
    /// Store to decode (build it with `quarry synth --preset small --out runs/demo/small`).
    #[arg(long, default_value = "runs/demo/small")]
    pub store: PathBuf,
    /// Process layouts to launch, MINERSxDECODERS, comma-separated.
    #[arg(long, default_value = "1x1,1x2,2x2")]
    pub layouts: String,
    /// Training steps per launched run (2 tuples each).
    #[arg(long, default_value_t = 600)]
    pub steps: u64,
    /// Negatives per tuple (the paper: 12, so 25 images a tuple).
    #[arg(long, default_value_t = 12)]
    pub negatives: usize,
    /// Batches each decoder may hold ready.
    #[arg(long, default_value_t = 4)]
    pub prefetch: usize,
    /// Feature-cache dimension.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Images decoded for the decode-only limit.
    #[arg(long, default_value_t = 1500)]
    pub decode_images: usize,
    /// Batches sent per transport measurement.
    #[arg(long, default_value_t = 300)]
    pub transport_batches: usize,
    /// Output directory (pipeline.json, pipeline.png, the runs' logs).
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
    /// The Python null trainer run beside the Rust one (needs the venv from `.ci/setup`);
    /// "none" skips that row.
    #[arg(long, default_value = "deploy/touch_pixels.py")]
    pub python_client: String,
    /// Also launch the last layout from a cold page cache (the store's pages evicted first, as
    /// on a store larger than memory), with the decoders' read-ahead off and on.
    #[arg(long)]
    pub cold: bool,
}

/// `quarry bench mining`.
#[derive(Debug, Args)]
pub struct BenchMiningArgs {
    /// Images in the synthetic metadata-only world (RobotCar-like density: many traversals).
    #[arg(long, default_value_t = 1_000_000)]
    pub images: u64,
    /// Mine a store's train split instead of a synthetic world.
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Feature dimension of the cache.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Threads of the "all threads" rows (default: all cores); every row also runs on 1.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the world, features and mining.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Tuples mined for (a), the paper's sliding cache (whole windows of 250 anchors, over
    /// several epochs when one has fewer anchors).
    #[arg(long, default_value_t = 20_000)]
    pub paper_tuples: usize,
    /// Tuples mined for (b), the whole cache (rounded up to whole batches of 512).
    #[arg(long, default_value_t = 1024)]
    pub whole_tuples: usize,
    /// Time budget of the reference algorithm (c), seconds.
    #[arg(long, default_value_t = 5.0)]
    pub reference_seconds: f64,
    /// Smaller worlds for the scaling table (comma-separated image counts; empty: none).
    #[arg(long, value_delimiter = ',', default_value = "10000,100000")]
    pub scaling: Vec<u64>,
    /// Skip the scaling table.
    #[arg(long)]
    pub no_scaling: bool,
    /// Scoring route of the whole-cache search: auto (bf16 where the CPU has AMX-BF16, else
    /// f32), f32, or bf16 (both are exact; bf16 without AMX is emulated and very slow).
    #[arg(long, value_enum, default_value_t = SearchRoute::Auto)]
    pub search: SearchRoute,
    /// Mine quadruplet tuples (12 positives, 11 negatives, 1 other negative).
    #[arg(long)]
    pub quadruplet: bool,
    /// Hard positives off (the paper's no-HP baseline).
    #[arg(long)]
    pub no_hp: bool,
    /// Pairwise negatives off (the paper's no-PN baseline).
    #[arg(long)]
    pub no_pn: bool,
    /// Positive radius, metres (default: the store's, else 10).
    #[arg(long)]
    pub r1: Option<f64>,
    /// Negative radius, metres (default: the store's, else 25).
    #[arg(long)]
    pub r2: Option<f64>,
    /// Heading limit of positives, degrees (default: the store's, else 30).
    #[arg(long)]
    pub max_yaw_deg: Option<f64>,
    /// The released reference code's behaviour (1000 of 1250 ranked, positives with replacement, no yaw wrap).
    #[arg(long)]
    pub compat: bool,
    /// Also write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Scoring route of the whole-cache feature search.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SearchRoute {
    /// bf16 on AMX where present, else f32.
    Auto,
    /// f32 GEMM.
    F32,
    /// bf16 through libtorch.
    Bf16,
}

/// `quarry bench store`.
#[derive(Debug, Args)]
pub struct BenchStoreArgs {
    /// Store directory.
    pub store: PathBuf,
    /// Random reads per measurement.
    #[arg(long, default_value_t = 4000)]
    pub reads: usize,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the random access order.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Also measure reads from a cold page cache (the store's pages evicted before each round,
    /// as on a store larger than memory), with and without read-ahead of each tuple's records.
    #[arg(long)]
    pub cold: bool,
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    use super::*;

    fn help(path: &[&str]) -> String {
        let mut cmd = Cli::command();
        for p in path {
            cmd = cmd.find_subcommand(p).unwrap_or_else(|| panic!("no subcommand {p}")).clone();
        }
        cmd.render_long_help().to_string()
    }

    #[test]
    fn the_demo_help_says_it_trains_and_evaluates_and_for_how_long() {
        let h = help(&["demo"]);
        for words in ["train for 5,000 steps", "evaluate again", "TensorBoard", "~2"] {
            assert!(h.contains(words), "`quarry demo --help` lacks {words:?}: {h}");
        }
        assert!(!help(&["store"]).contains("Build,"), "there is no `store build`");
        assert!(help(&["launch"]).contains("TensorBoard") && help(&["eval"]).contains("TensorBoard"));
    }
}
