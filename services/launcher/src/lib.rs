//! The launcher behind `quarry launch deploy/<spec>.toml`: starts every process of a run
//! (feature cache, trainer, decoders, miners) as `quarry serve <role>`, wires them by run id,
//! supervises them, shows progress and writes a metrics file, and cleans up shared memory.
//!
//! # Layout
//! - [`spec`]: the TOML spec, validated into [`Launch`] before anything starts.
//! - [`proc`]: child processes (spawn into a log file, CPU time, terminate).
//! - [`run`]: the supervision loop. Every process sends heartbeats on the run's lossy control
//!   service; the trainer's carries its position (steps done, the mining batch of its last
//!   step and that batch's first step).
//!
//! # Restarts
//! Miners and decoders hold only soft state: the plans and batches queued in their shared
//! memory. When one of them dies, the launcher restarts the whole data plane (every miner and
//! decoder) from the trainer's last reported position: miners start at that mining batch,
//! decoders number its steps from its first step and publish from the trainer's next step.
//! The trainer drops a batch it already has, so a late heartbeat costs a little repeated work,
//! never a duplicate or a gap. A crashed feature cache is restarted alone; a crashed trainer
//! ends the run (its last checkpoint is what it wrote last).
//!
//! # Shared memory and trust
//! Each user's runs live in that user's own iceoryx2 namespace (`quarry_ipc::namespace`: root
//! path `/tmp/quarry-<uid>/iceoryx2`, mode 0700, file prefix `iox2_q<uid>_`); iceoryx2 creates
//! its files owner-read-write only, and
//! the run's own directory (feature snapshots, pid file) is `/dev/shm/quarry-<uid>-<run>`,
//! mode 0700: other users cannot attach to the run's services, read pixels, or inject plans
//! or features. Every process of a run dies with its launcher (`PR_SET_PDEATHSIG`), even
//! when the launcher is killed with `kill -9`; the run's pid file stays locked while any of
//! them lives, and what they leave is cleaned at the next start with that id.

pub mod proc;
pub mod spec;

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use quarry_ipc::{control_qos, Receiver};
use quarry_proto::{check_version, control, control_service, process, Control};

pub use proc::{own_exe, Child, Role};
pub use spec::{Hosts, Launch, Spec, SpecError, TrainerKind};

/// Why a launch failed.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The spec is unusable.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The store cannot give the run's epochs (no anchors, or none with a positive).
    #[error("store {}: {detail}", store.display())]
    Epoch {
        /// The store.
        store: PathBuf,
        /// What is wrong and what to change.
        detail: String,
    },
    /// The store named by the spec does not open.
    #[error("store of {spec}: {source}")]
    Store {
        /// Spec file.
        spec: PathBuf,
        /// Why.
        source: quarry_store::StoreOpenError,
    },
    /// The same run id is running now.
    #[error("run `{run_id}` is already running (launcher pid {pid}); pick another id with --run-id")]
    AlreadyRunning {
        /// Run id.
        run_id: String,
        /// Its launcher's pid.
        pid: u32,
    },
    /// A file or process operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// OS error.
        source: std::io::Error,
    },
    /// The control channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// A peer speaks another layout.
    #[error(transparent)]
    Version(#[from] quarry_proto::VersionMismatch),
    /// The trainer failed: the run is over.
    #[error("the trainer failed ({status}); its log: {log}")]
    TrainerFailed {
        /// Exit status.
        status: String,
        /// Its log file.
        log: PathBuf,
    },
    /// A trainer sent no heartbeat for `hang_s` (stopped, or frozen): the run is over, since
    /// its peers and the data plane can only wait for it.
    #[error(
        "{role} (pid {pid}) sent no heartbeat for {secs:.0} s: hung (stopped or frozen); the run is ended. Resume \
         from its last checkpoint with --resume; its log: {log}"
    )]
    TrainerHung {
        /// Which rank.
        role: String,
        /// Its pid.
        pid: u32,
        /// The silence, seconds.
        secs: f64,
        /// Its log file.
        log: PathBuf,
    },
    /// A rank found another host of the run lost (it exited with
    /// [`quarry_ipc::EXIT_HOST_LOST`]): this host's run is over too.
    #[error(
        "{last}. This host's run is ended; once every host is back, launch every host again with --resume (the \
         latest checkpoint: {checkpoint}). The rank's log: {log}"
    )]
    HostLost {
        /// The rank's own message (which host, how long silent).
        last: String,
        /// The checkpoint `--resume` starts from.
        checkpoint: String,
        /// Its log file.
        log: PathBuf,
    },
    /// Too many restarts.
    #[error("{role} failed {restarts} times within {window_s} s ({status}); giving up. Its log: {log}")]
    TooManyRestarts {
        /// Which process.
        role: String,
        /// Restarts made within the window.
        restarts: u32,
        /// The window, seconds ([supervise] restart_window_s).
        window_s: u64,
        /// Last exit status.
        status: String,
        /// Its log file.
        log: PathBuf,
    },
    /// Ctrl-C or SIGTERM.
    #[error("interrupted: every process of the run was stopped and its shared memory removed")]
    Interrupted,
    /// A process failed in a way a restart would only repeat (it exited with
    /// [`quarry_ipc::EXIT_FATAL`]).
    #[error("{role} cannot run: {last}; not restarting it. Its log: {log}")]
    Fatal {
        /// Which process.
        role: String,
        /// The last line of its log (its error).
        last: String,
        /// Its log file.
        log: PathBuf,
    },
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LaunchError {
    let what = what.into();
    move |source| LaunchError::Io { what, source }
}

/// Runtime knobs of a launch (the spec says what runs; these say how it is shown and logged).
#[derive(Clone, Debug)]
pub struct Options {
    /// The `quarry` executable to start services with (`<exe> serve <role> ...`); [`own_exe`]
    /// for the running one.
    pub exe: PathBuf,
    /// Directory of the process logs and the metrics file.
    pub log_dir: PathBuf,
    /// Live progress bar (off: a plain line every 5 s).
    pub progress: bool,
    /// Continue from the trainer's latest checkpoint (weights, optimizer, data position).
    pub resume: bool,
    /// Start afresh even when the checkpoint directory holds an earlier run's checkpoints
    /// (they are removed).
    pub force: bool,
}

/// The run's outcome.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    /// Run id.
    pub run_id: String,
    /// Steps the trainer finished.
    pub steps: u64,
    /// Tuples trained on.
    pub tuples: u64,
    /// Seconds from launch to the end.
    pub wall_s: f64,
    /// Trainer's input-stall fraction (the slowest rank's).
    pub stall: f64,
    /// Per data-parallel rank of this host: (its global rank, input-stall fraction, steps/s).
    pub ranks: Vec<(u32, f64, f64)>,
    /// Steps per second as the trainer measured them (from its first batch on; with several
    /// ranks, the sum of their rates).
    pub trainer_steps_per_s: f64,
    /// Data-plane restarts.
    pub restarts: u32,
    /// Feature-cache restarts.
    pub cache_restarts: u32,
    /// CPU seconds per role.
    pub cpu_s: Vec<(String, f64)>,
    /// Metrics file.
    pub metrics: PathBuf,
    /// Shared-memory resources of dead processes cleaned at start.
    pub cleaned_at_start: usize,
    /// Seconds from launch to the trainer's first step: the start-up (store checks, geo index,
    /// windows, cache, the first mined and decoded batch); None when no step was trained.
    pub first_step_s: Option<f64>,
    /// Resident memory per process, by name (a restarted process's largest).
    pub memory: Vec<(String, proc::Memory)>,
    /// Most shared memory (`/dev/shm`) in use during the run beyond what was in use at its start, MiB.
    pub shm_peak_mib: f64,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "run {}: {} steps, {} tuples in {:.1} s", self.run_id, self.steps, self.tuples, self.wall_s)?;
        writeln!(
            f,
            "  training: {:.1} tuples/s, {:.2} steps/s (trainer's clock), input stall {:.1}%",
            self.trainer_steps_per_s * self.tuples as f64 / self.steps.max(1) as f64,
            self.trainer_steps_per_s,
            100.0 * self.stall
        )?;
        if self.ranks.len() > 1 {
            let per: Vec<String> = self
                .ranks
                .iter()
                .map(|(r, stall, sps)| format!("rank {r} {sps:.2} steps/s, stall {:.1}%", 100.0 * stall))
                .collect();
            writeln!(f, "  ranks: {}", per.join("; "))?;
        }
        writeln!(f, "  restarts: data plane {}, feature cache {}", self.restarts, self.cache_restarts)?;
        let cpu: Vec<String> = self.cpu_s.iter().map(|(r, s)| format!("{r} {s:.1}")).collect();
        writeln!(f, "  CPU seconds: {}", cpu.join(", "))?;
        if let Some(t) = self.first_step_s {
            writeln!(f, "  start-up: first step {t:.1} s after launch")?;
        }
        if !self.memory.is_empty() {
            let mem: Vec<String> = self
                .memory
                .iter()
                .map(|(n, m)| format!("{n} {:.0}/{:.0}", m.peak_kib as f64 / 1024.0, m.anon_kib as f64 / 1024.0))
                .collect();
            writeln!(
                f,
                "  memory, MiB peak RSS / private: {}; shared memory {:.0} MiB",
                mem.join(", "),
                self.shm_peak_mib
            )?;
        }
        write!(f, "  metrics: {}", self.metrics.display())
    }
}

/// What the launcher knows of the run from heartbeats.
#[derive(Default)]
struct State {
    /// The newest heartbeat of each trainer rank.
    trainers: HashMap<u32, Control>,
    /// Data-parallel ranks of the run.
    ranks: usize,
    decoders: HashMap<u32, Control>,
    miners: HashMap<u32, Control>,
    cache: Option<Control>,
    refreshers: HashMap<u32, Control>,
    /// The miners' staleness bound, steps.
    max_age: Option<u64>,
    /// Position the run started from (a resumed checkpoint's), until the trainer reports.
    start: (u64, u64, u64),
    /// When each process (by pid) was last heard from: a silent one is hung.
    last_seen: HashMap<u32, Instant>,
    /// A trainer rank's request to re-send a step lost in transit: (rank, step).
    resync: Option<(u32, u64)>,
    /// The last step each rank's request was acted on (a request repeats until the step comes).
    resynced: HashMap<u32, u64>,
    /// Heartbeats of another message layout refused, by sender pid.
    foreign: HashMap<u32, u64>,
    /// When the trainer first reported a step past the start.
    first_step: Option<Instant>,
    /// Bytes in use on `/dev/shm`: at the start, now, and the most seen.
    shm: (u64, u64, u64),
}

impl State {
    /// Takes a heartbeat of this build's layout; refuses (counts, and names once) one of another
    /// layout: a process of another quarry build must not end the run, nor steer it.
    fn receive(&mut self, c: Control, bar: &progress::Bar) {
        if let Err(e) =
            check_version(&format!("pid {} (process kind {}, worker {})", c.pid, c.process, c.worker), c.layout_version)
        {
            let n = self.foreign.entry(c.pid).or_insert(0);
            *n += 1;
            if *n == 1 {
                bar.println(&format!("heartbeat refused: {e}"));
            }
            return;
        }
        self.absorb(c);
    }

    fn absorb(&mut self, c: Control) {
        self.last_seen.insert(c.pid, Instant::now());
        match c.process {
            // Keep the furthest position: an older heartbeat never moves it back.
            process::TRAINER if c.kind == control::RESYNC => {
                if self.resynced.get(&c.worker) != Some(&c.step) {
                    self.resync = Some((c.worker, c.step));
                }
                if self.trainers.get(&c.worker).is_none_or(|t| c.step >= t.step) {
                    self.trainers.insert(c.worker, c);
                }
            }
            process::TRAINER if self.trainers.get(&c.worker).is_none_or(|t| c.step >= t.step) => {
                if c.step > self.start.2 && self.first_step.is_none() {
                    self.first_step = Some(Instant::now());
                }
                self.trainers.insert(c.worker, c);
            }
            process::TRAINER => {}
            process::DECODER => {
                self.decoders.insert(c.worker, c);
            }
            process::MINER => {
                self.miners.insert(c.worker, c);
            }
            process::CACHE => self.cache = Some(c),
            process::REFRESHER => {
                self.refreshers.insert(c.worker, c);
            }
            _ => {}
        }
    }

    /// The trainer as far as the run has got: the rank furthest behind (None until every rank
    /// has reported). Its next step is the first one some rank still needs.
    fn trainer(&self) -> Option<Control> {
        if self.trainers.len() < self.ranks.max(1) {
            return None;
        }
        self.trainers.values().min_by_key(|t| t.step).copied()
    }

    /// Where a restarted data plane resumes: (mining batch, its first step, next step). With
    /// several ranks, the slowest rank's position: the others drop the steps they have.
    fn resume_point(&self) -> (u64, u64, u64) {
        match self.trainer() {
            Some(t) if t.step > self.start.2 => (t.batch, t.batch_first_step, t.step),
            _ => self.start,
        }
    }

    fn steps(&self) -> u64 {
        self.trainer().map_or(self.start.2, |t| t.step)
    }
}

/// The name of the run's pid file in its shared-memory directory, locked for the run's life.
const PID_FILE: &str = "launcher.pid";

/// Takes the run id `run_id`: creates its shared-memory directory and locks its pid file
/// (`flock`) for as long as any process of the run lives (the lock's descriptor is inherited by
/// every process the launcher starts). Refuses while another launcher or any process of an
/// earlier run with this id is alive. With the lock, removes what a killed run left behind
/// (its files, the dead processes' iceoryx2 resources); returns the lock and what was cleaned.
pub fn lock_run(run_id: &str) -> Result<(std::fs::File, usize), LaunchError> {
    use std::io::{Read, Seek};
    use std::os::fd::AsRawFd;
    let dir = quarry_ipc::create_run_dir(run_id).map_err(io("creating the run's shared-memory directory"))?;
    let pid_path = dir.join(PID_FILE);
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&pid_path)
        .map_err(io(format!("opening {}", pid_path.display())))?;
    let mut text = String::new();
    let _ = file.read_to_string(&mut text);
    let old_pid = text.trim().parse::<u32>().ok();
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let pid = old_pid.unwrap_or(0);
        return Err(if proc::alive(pid) {
            LaunchError::AlreadyRunning { run_id: run_id.to_string(), pid }
        } else {
            LaunchError::Io {
                what: format!(
                    "run `{run_id}` is already running: its launcher (pid {pid}) is gone but some of its processes are \
                     still alive and dying with it; try again in a few seconds, or pick another id with --run-id"
                ),
                source: std::io::Error::from(std::io::ErrorKind::WouldBlock),
            }
        });
    }
    let mut cleaned = 0;
    // A pid in an unlocked file: that launcher was killed before it could clean up.
    if old_pid.is_some() {
        tracing::warn!(dir = %dir.display(), "removing shared memory left by a killed run");
        cleaned += 1;
    }
    for e in std::fs::read_dir(&dir).map_err(io(format!("reading {}", dir.display())))?.flatten() {
        if e.file_name() != PID_FILE {
            let p = e.path();
            let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
            r.map_err(io(format!("removing {}", p.display())))?;
        }
    }
    let (nodes, failed) = quarry_ipc::cleanup_dead_nodes();
    if failed > 0 {
        // iceoryx2 0.10 keeps a dead node whose directory still holds a port or service tag
        // (eclipse-iceoryx/iceoryx2#1967): such leftovers are listed and retried at each start.
        // SAFETY: getuid cannot fail and has no preconditions.
        let left = quarry_ipc::user_dir(unsafe { libc::getuid() }).join("iceoryx2").join("nodes");
        tracing::warn!(
            failed,
            "dead iceoryx2 nodes left by killed processes could not be removed: harmless (retried at each start); \
             to drop them, remove {} while no quarry run of this user is active",
            left.display()
        );
    }
    file.set_len(0).map_err(io("writing the pid file"))?;
    file.rewind().map_err(io("writing the pid file"))?;
    file.write_all(std::process::id().to_string().as_bytes()).map_err(io("writing the pid file"))?;
    // Children inherit the locked descriptor: the lock lasts while any process of the run does.
    // SAFETY: fcntl on a descriptor this function owns.
    unsafe { libc::fcntl(file.as_raw_fd(), libc::F_SETFD, 0) };
    Ok((file, cleaned + nodes))
}

/// Removes every checkpoint in `dir` and its `latest` pointer (`--force`).
fn remove_checkpoints(dir: &Path) -> Result<(), LaunchError> {
    for e in std::fs::read_dir(dir).map_err(io(format!("reading {}", dir.display())))?.flatten() {
        if e.file_name().to_string_lossy().starts_with("step-") {
            std::fs::remove_dir_all(e.path()).map_err(io(format!("removing {}", e.path().display())))?;
        }
    }
    std::fs::remove_file(dir.join("latest")).map_err(io(format!("removing {}/latest", dir.display())))
}

/// Process logs of the run go here.
fn log_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.log"))
}

/// The running processes of a run.
struct Fleet<'a> {
    launch: &'a Launch,
    opts: &'a Options,
    /// The trainer's ranks (one unless a python trainer has several).
    trainers: Vec<Child>,
    cache: Option<Child>,
    refreshers: Vec<Child>,
    data: Vec<Child>,
    /// CPU seconds of processes that have exited, per role name.
    cpu_done: HashMap<&'static str, f64>,
    /// Resident memory of processes that have exited, per process name.
    mem_done: HashMap<String, proc::Memory>,
}

impl<'a> Fleet<'a> {
    /// Starts the trainer's ranks.
    fn spawn_trainers(&mut self, resume: (u64, u64, u64)) -> Result<(), LaunchError> {
        let t = &self.launch.spec.trainer;
        if self.launch.trainer != TrainerKind::Python {
            for r in 0..self.launch.local_ranks() {
                let c = self.spawn(Role::Trainer(r), resume)?;
                self.trainers.push(c);
            }
            return Ok(());
        }
        let master = match &self.launch.hosts.master {
            Some((addr, port)) => (addr.clone(), *port),
            None => ("127.0.0.1".to_string(), proc::rendezvous_port(t.master_port)?),
        };
        let env = proc::RankEnv { master, resume };
        for r in 0..t.ranks {
            let role = Role::Trainer(r);
            let cmd = proc::python_rank(self.launch, r, &self.opts.log_dir, &env);
            let c = Child::spawn_command(cmd, role, t.threads, &log_path(&self.opts.log_dir, &role.name()))?;
            self.trainers.push(c);
        }
        Ok(())
    }

    fn spawn(&self, role: Role, resume: (u64, u64, u64)) -> Result<Child, LaunchError> {
        let mut args = proc::service_args(self.launch, role, &self.opts.log_dir, resume);
        if let Role::Decoder(_) = role {
            // Ranks that have finished take nothing more: a restarted decoder must not wait for
            // them (what it would re-send them, they already trained).
            let done: Vec<String> = self
                .trainers
                .iter()
                .filter_map(|c| match (c.role, c.status()) {
                    (Role::Trainer(r), Some(s)) if s.success() => Some(self.launch.global_rank(r).to_string()),
                    _ => None,
                })
                .collect();
            if !done.is_empty() {
                args.extend(["--done-ranks".to_string(), done.join(",")]);
            }
        }
        let threads = match role {
            Role::Miner(_) => self.launch.spec.miners.threads,
            _ => 1,
        };
        Child::spawn(&self.opts.exe, role, &args, threads, &log_path(&self.opts.log_dir, &role.name()))
    }

    fn spawn_data_plane(&mut self, resume: (u64, u64, u64)) -> Result<(), LaunchError> {
        let s = &self.launch.spec;
        let roles: Vec<Role> =
            (0..s.decoders.count).map(Role::Decoder).chain((0..s.miners.count).map(Role::Miner)).collect();
        for r in roles {
            let c = self.spawn(r, resume)?;
            self.data.push(c);
        }
        Ok(())
    }

    fn retire(&mut self, c: &mut Child) {
        *self.cpu_done.entry(c.role.kind()).or_default() += c.cpu_s();
        let m = self.mem_done.entry(c.role.name()).or_default();
        *m = m.max(c.memory());
    }

    fn stop_data_plane(&mut self) {
        let mut data = std::mem::take(&mut self.data);
        proc::terminate_all(&mut data);
        for c in &mut data {
            self.retire(c);
        }
    }

    /// Every process of the run, the trainer last.
    fn every_process(&mut self) -> impl Iterator<Item = &mut Child> {
        self.data
            .iter_mut()
            .chain(self.cache.iter_mut())
            .chain(self.refreshers.iter_mut())
            .chain(self.trainers.iter_mut())
    }

    fn cpu_by_kind(&mut self) -> Vec<(String, f64)> {
        let mut by: HashMap<&'static str, f64> = self.cpu_done.clone();
        for c in self.every_process() {
            *by.entry(c.role.kind()).or_default() += c.cpu_s();
        }
        let mut v: Vec<(String, f64)> = by.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn memory_by_process(&mut self) -> Vec<(String, proc::Memory)> {
        let mut by = self.mem_done.clone();
        for c in self.every_process() {
            let m = by.entry(c.role.name()).or_default();
            *m = m.max(c.memory());
        }
        let mut v: Vec<(String, proc::Memory)> = by.into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn shutdown(&mut self) {
        self.stop_data_plane();
        let mut rest: Vec<Child> = self.cache.take().into_iter().chain(std::mem::take(&mut self.refreshers)).collect();
        proc::terminate_all(&mut rest);
        for c in &mut rest {
            self.retire(c);
        }
        proc::terminate_all(&mut self.trainers);
    }
}

/// Opens the run's store and checks what its spacing allows an epoch under the run's mining
/// radii ([`quarry_geo::check_epoch`]): a store that cannot give anchors with positives is
/// refused before any process starts, with what to change.
pub fn check_store(launch: &Launch) -> Result<quarry_geo::EpochCheck, LaunchError> {
    let spec = &launch.spec;
    // SAFETY: quarry never modifies a committed store in place; opened only to check it.
    let store = unsafe { quarry_store::Store::open(&spec.run.store) }
        .map_err(|source| LaunchError::Store { spec: launch.spec_path.clone(), source })?;
    let m = &spec.mining;
    let geo = quarry_geo::GeoConfig { other_traversal: m.other_traversal, ..quarry_geo::GeoConfig::of_store(&store) }
        .with(quarry_geo::Radii { r1: m.r1, r2: m.r2, max_yaw_deg: m.max_yaw_deg });
    quarry_geo::check_epoch(&store, &geo, spec.run.seed, m.negatives, m.pn)
        .map_err(|detail| LaunchError::Epoch { store: spec.run.store.clone(), detail })
}

/// Launches the run and supervises it to the end (trainer done), a fatal failure, or `stop`.
pub fn run(launch: &Launch, opts: &Options, stop: &AtomicBool) -> Result<Summary, LaunchError> {
    let t0 = Instant::now();
    let spec = &launch.spec;
    let check = check_store(launch)?;
    println!("store {}: {check}", spec.run.store.display());
    let ckpt = proc::checkpoint_dir(launch, &opts.log_dir);
    if launch.trainer != TrainerKind::Null && !opts.resume && ckpt.join("latest").is_file() {
        if !opts.force {
            return Err(LaunchError::Io {
                what: format!(
                    "{} already holds checkpoints of an earlier run: continue it with --resume, start afresh with --force \
                     (its checkpoints are removed), or pick another --log-dir",
                    ckpt.display()
                ),
                source: std::io::Error::from(std::io::ErrorKind::AlreadyExists),
            });
        }
        remove_checkpoints(&ckpt)?;
    }
    let (lock, cleaned_at_start) = lock_run(&launch.run_id)?;
    if !opts.resume {
        // A new run's cache starts from its own network: an earlier run's rows (another
        // network's embeddings, stamped with that run's steps) would pass for fresh ones.
        let snapshot = opts.log_dir.join("features.snapshot");
        match std::fs::remove_file(&snapshot) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(io(format!("removing an earlier run's {}", snapshot.display()))(e));
            }
            _ => {}
        }
    }
    let dir = quarry_ipc::run_dir(&launch.run_id);
    let _dir_guard = RunDirGuard(dir.clone(), lock);
    std::fs::create_dir_all(&opts.log_dir).map_err(io(format!("creating {}", opts.log_dir.display())))?;
    let metrics_path = opts.log_dir.join("metrics.jsonl");
    // A resumed run appends to its metrics; a new one starts the file afresh.
    let file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(opts.resume)
        .truncate(!opts.resume)
        .open(&metrics_path)
        .map_err(io(format!("creating {}", metrics_path.display())))?;
    let tensorboard = tensorboard_writer(&opts.log_dir, opts.resume);
    let mut metrics = MetricsSink { jsonl: std::io::BufWriter::new(file), tensorboard };
    let node = quarry_ipc::node("launcher")?;
    let heartbeats: Receiver<Control> = Receiver::open(&node, &control_service(&launch.run_id), control_qos())?;

    let mut fleet = Fleet {
        launch,
        opts,
        trainers: Vec::new(),
        cache: None,
        refreshers: Vec::new(),
        data: Vec::new(),
        cpu_done: HashMap::new(),
        mem_done: HashMap::new(),
    };
    let result = supervise(&mut fleet, &heartbeats, &mut metrics, stop, t0);
    // Sampled before the processes stop (a reaped one has no /proc entry to read).
    let memory = fleet.memory_by_process();
    fleet.shutdown();
    let _ = metrics.jsonl.flush();
    drop(heartbeats);
    drop(node);
    quarry_ipc::cleanup_dead_nodes();
    let (state, restarts, cache_restarts) = result?;
    let steps = state.steps();
    let stall = state.trainer().map_or(0.0, |t| t.figures[0] as f64);
    let mut ranks: Vec<(u32, f64, f64)> =
        state.trainers.iter().map(|(r, t)| (*r, t.figures[0] as f64, t.figures[4] as f64)).collect();
    ranks.sort_by_key(|r| r.0);
    Ok(Summary {
        run_id: launch.run_id.clone(),
        steps,
        tuples: steps * spec.run.tuples_per_step as u64,
        wall_s: t0.elapsed().as_secs_f64(),
        stall,
        // The run's rate: each rank trains its own share of the steps.
        trainer_steps_per_s: if ranks.len() > 1 {
            ranks.iter().map(|r| r.2).sum()
        } else {
            state.trainer().map_or(0.0, |t| t.figures[4] as f64)
        },
        ranks,
        restarts,
        cache_restarts,
        cpu_s: fleet.cpu_by_kind(),
        metrics: metrics_path,
        cleaned_at_start,
        first_step_s: state.first_step.map(|t| t.duration_since(t0).as_secs_f64()),
        memory,
        shm_peak_mib: state.shm.2.saturating_sub(state.shm.0) as f64 / (1024.0 * 1024.0),
    })
}

/// Bytes in use on `/dev/shm` (iceoryx2's services and the feature cache live there; tmpfs
/// counts only the pages written); 0 where it cannot be read.
fn shm_used() -> u64 {
    let path = c"/dev/shm";
    // SAFETY: statvfs is plain old data; an all-zero value is valid and is overwritten.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `path` is NUL-terminated and `st` is a valid place to write to.
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return 0;
    }
    (st.f_blocks.saturating_sub(st.f_bfree) as u64).saturating_mul(st.f_frsize as u64)
}

/// Removes the run's shared-memory directory however the launch ends (then drops the lock).
struct RunDirGuard(PathBuf, #[allow(dead_code)] std::fs::File);

impl Drop for RunDirGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Where each metrics record goes: `metrics.jsonl`, and TensorBoard scalars beside it.
struct MetricsSink {
    jsonl: std::io::BufWriter<std::fs::File>,
    /// None once a write failed: TensorBoard is a view, and a run does not end for it.
    tensorboard: Option<quarry_tensorboard::ScalarWriter>,
}

impl MetricsSink {
    /// Appends one record to the metrics file (a failure ends the run: the file is the run's
    /// record) and to the event file (a failure is logged once and TensorBoard stops).
    fn record(&mut self, json: &serde_json::Value) -> Result<(), LaunchError> {
        writeln!(self.jsonl, "{json}").map_err(io("writing the metrics file"))?;
        self.jsonl.flush().map_err(io("writing the metrics file"))?;
        if let Some(tb) = self.tensorboard.as_mut() {
            if let Err(e) = tb.metrics_record(json) {
                tracing::warn!("{e}; TensorBoard scalars stop here, metrics.jsonl goes on");
                self.tensorboard = None;
            }
        }
        Ok(())
    }
}

/// The run's TensorBoard event file in `log_dir`. A fresh launch first removes an earlier
/// run's event files there (as it starts `metrics.jsonl` afresh), so TensorBoard does not mix
/// two runs' steps; a resumed one adds a file beside them. None, with a warning, when the file
/// cannot be made: the run goes on without TensorBoard.
fn tensorboard_writer(log_dir: &Path, resume: bool) -> Option<quarry_tensorboard::ScalarWriter> {
    let w = if resume {
        quarry_tensorboard::ScalarWriter::create(log_dir)
    } else {
        quarry_tensorboard::ScalarWriter::create_fresh(log_dir)
    };
    w.map_err(|e| tracing::warn!("{e}; the run goes on without TensorBoard scalars")).ok()
}

/// Heartbeats older than this mark a process as silent in the progress line.
const PROGRESS_PERIOD: Duration = Duration::from_secs(1);

fn supervise(
    fleet: &mut Fleet<'_>,
    heartbeats: &Receiver<Control>,
    metrics: &mut MetricsSink,
    stop: &AtomicBool,
    t0: Instant,
) -> Result<(State, u32, u32), LaunchError> {
    let spec = &fleet.launch.spec;
    let start = if fleet.opts.resume {
        let p = proc::checkpoint_position(&proc::checkpoint_dir(fleet.launch, &fleet.opts.log_dir))?;
        tracing::info!(step = p.2, batch = p.0, "resuming from the latest checkpoint");
        p
    } else {
        (0, 0, 0)
    };
    let ranks = fleet.launch.local_ranks();
    let shm = shm_used();
    let mut state = State { start, ranks, max_age: spec.cache.max_age_steps, shm: (shm, shm, shm), ..State::default() };
    fleet.cache = Some(fleet.spawn(Role::Cache, start)?);
    fleet.spawn_trainers(start)?;
    for k in 0..spec.refreshers.count {
        let c = fleet.spawn(Role::Refresher(k), start)?;
        fleet.refreshers.push(c);
    }
    fleet.spawn_data_plane(start)?;
    let (mut restarts, mut cache_restarts) = (0u32, 0u32);
    let window = Duration::from_secs(spec.supervise.restart_window_s);
    let (mut data_budget, mut cache_budget) = (
        RestartBudget::new(spec.supervise.max_restarts, window),
        RestartBudget::new(spec.supervise.max_restarts, window),
    );
    let mut refresh_budget = RestartBudget::new(spec.supervise.max_restarts, window);
    let mut refresher_restarts = 0u32;
    let mut warned_slow_refresh = false;
    let bar = progress::Bar::new(spec.run.steps, fleet.opts.progress);
    let mut last_tick = Instant::now();
    let mut last_steps = (Instant::now(), 0u64);
    loop {
        while let Some(c) = heartbeats.recv_timeout(Duration::from_millis(50))? {
            state.receive(c, &bar);
        }
        if stop.load(Ordering::Relaxed) {
            bar.finish("interrupted");
            return Err(LaunchError::Interrupted);
        }
        // A failed rank ends the run (its peers would wait for it in every collective); the run
        // is done when every rank has finished.
        let failed =
            fleet.trainers.iter_mut().find_map(|c| c.exited().filter(|s| !s.success()).map(|s| (s, c.log.clone())));
        if let Some((status, log)) = failed {
            if status.code() == Some(quarry_ipc::EXIT_HOST_LOST as i32) {
                bar.finish("host lost");
                let checkpoint = latest_checkpoint_name(&proc::checkpoint_dir(fleet.launch, &fleet.opts.log_dir));
                return Err(LaunchError::HostLost { last: last_line(&log, &status), checkpoint, log });
            }
            bar.finish("trainer failed");
            return Err(LaunchError::TrainerFailed { status: status.to_string(), log });
        }
        if fleet.trainers.iter_mut().all(|c| c.exited().is_some()) {
            // Read what the trainer said last before judging.
            while let Some(c) = heartbeats.recv_timeout(Duration::ZERO)? {
                state.receive(c, &bar);
            }
            let line = progress::Line::new(&state, 0.0, restarts, &fleet.cpu_percent());
            metrics.record(&line.json(t0.elapsed().as_secs_f64(), state.steps()))?;
            bar.finish("done");
            return Ok((state, restarts, cache_restarts));
        }
        if let Some(c) = fleet.cache.as_mut() {
            if let Some(status) = c.exited().filter(|s| !s.success()) {
                if let Some(e) = fatal(c, &status) {
                    return Err(e);
                }
                cache_restarts += 1;
                if !cache_budget.allow() {
                    return Err(too_many(c, &cache_budget, &status));
                }
                tracing::warn!(%status, "feature cache died; restarting it");
                let mut old = fleet.cache.take().expect("present");
                fleet.retire(&mut old);
                std::thread::sleep(backoff(spec.supervise.backoff_ms, cache_restarts));
                fleet.cache = Some(fleet.spawn(Role::Cache, state.resume_point())?);
            }
        }
        // A dead refresher is restarted alone: it holds no state (the cache re-sends its work).
        if let Some(i) = fleet.refreshers.iter_mut().position(|c| c.exited().is_some_and(|s| !s.success())) {
            let status = fleet.refreshers[i].exited().expect("exited");
            refresher_restarts += 1;
            if !refresh_budget.allow() {
                return Err(too_many(&fleet.refreshers[i], &refresh_budget, &status));
            }
            let role = fleet.refreshers[i].role;
            bar.println(&format!("{} died ({status}); restarting it (restart {refresher_restarts})", role.name()));
            let mut old = fleet.refreshers.remove(i);
            fleet.retire(&mut old);
            std::thread::sleep(backoff(spec.supervise.backoff_ms, refresher_restarts));
            let c = fleet.spawn(role, state.resume_point())?;
            fleet.refreshers.insert(i, c);
        }
        if !warned_slow_refresh && spec.refreshers.count > 0 {
            if let Some(note) = progress::refresh_shortfall(&state, spec.cache.max_age_steps, spec.refreshers.count, t0)
            {
                bar.println(&note);
                warned_slow_refresh = true;
            }
        }
        if spec.supervise.hang_s > 0.0 {
            let limit = Duration::from_secs_f64(spec.supervise.hang_s);
            for c in fleet.data.iter_mut().chain(fleet.cache.iter_mut()).chain(fleet.refreshers.iter_mut()) {
                let Some(pid) = c.pid() else { continue };
                if state.last_seen.get(&pid).is_some_and(|t| t.elapsed() > limit) {
                    bar.println(&format!(
                        "{} (pid {pid}) sent no heartbeat for {:.0} s: hung; killing it to restart it",
                        c.role.name(),
                        limit.as_secs_f64()
                    ));
                    state.last_seen.remove(&pid);
                    c.kill();
                }
            }
        }
        if spec.supervise.hang_s > 0.0 {
            // A trainer beats while it waits and while it computes: silence is a stopped or
            // frozen process, which no restart of the data plane can help.
            let limit = Duration::from_secs_f64(spec.supervise.hang_s);
            for c in fleet.trainers.iter_mut() {
                let Some(pid) = c.pid() else { continue };
                if state.last_seen.get(&pid).is_some_and(|t| t.elapsed() > limit) {
                    let (role, log) = (c.role.name(), c.log.clone());
                    bar.println(&format!(
                        "{role} (pid {pid}) sent no heartbeat for {:.0} s: hung",
                        limit.as_secs_f64()
                    ));
                    bar.finish("trainer hung");
                    c.kill();
                    return Err(LaunchError::TrainerHung { role, pid, secs: limit.as_secs_f64(), log });
                }
            }
        }
        if let Some((rank, step)) = state.resync.take() {
            // A batch was lost between a decoder and a trainer rank: the decoders cannot send
            // it again by themselves, a restart at the trainer's position does.
            state.resynced.insert(rank, step);
            restarts += 1;
            if !data_budget.allow() {
                return Err(LaunchError::TooManyRestarts {
                    role: format!("the data plane (rank {rank} kept missing steps)"),
                    restarts: data_budget.times.len() as u32,
                    window_s: data_budget.window.as_secs(),
                    status: format!("step {step} lost in transit"),
                    log: log_path(&fleet.opts.log_dir, &Role::Trainer(0).name()),
                });
            }
            let why = format!("rank {rank} never received step {step} (lost in transit)");
            restart_data_plane(fleet, &mut state, heartbeats, &bar, &why, restarts)?;
            continue;
        }
        let failed = fleet.data.iter_mut().position(|c| c.exited().is_some_and(|s| !s.success()));
        if let Some(i) = failed {
            let c = &mut fleet.data[i];
            let (role, status) = (c.role, c.exited().expect("exited"));
            if let Some(e) = fatal(c, &status) {
                return Err(e);
            }
            restarts += 1;
            if !data_budget.allow() {
                return Err(too_many(c, &data_budget, &status));
            }
            restart_data_plane(
                fleet,
                &mut state,
                heartbeats,
                &bar,
                &format!("{} died ({status})", role.name()),
                restarts,
            )?;
        }
        if last_tick.elapsed() >= PROGRESS_PERIOD {
            last_tick = Instant::now();
            let steps = state.steps();
            let dt = last_steps.0.elapsed().as_secs_f64().max(1e-9);
            let rate = (steps - last_steps.1.min(steps)) as f64 / dt * spec.run.tuples_per_step as f64;
            last_steps = (Instant::now(), steps);
            let cpu = fleet.cpu_percent();
            let shm = shm_used();
            state.shm = (state.shm.0, shm, state.shm.2.max(shm));
            let line = progress::Line::new(&state, rate, restarts, &cpu);
            bar.update(steps, &line.text());
            metrics.record(&line.json(t0.elapsed().as_secs_f64(), steps))?;
        }
    }
}

/// Stops every miner and decoder and starts them again at the trainer's position (`why`, the
/// cause, goes into the run's output with that position and the restart count).
fn restart_data_plane(
    fleet: &mut Fleet<'_>,
    state: &mut State,
    heartbeats: &Receiver<Control>,
    bar: &progress::Bar,
    why: &str,
    restarts: u32,
) -> Result<(), LaunchError> {
    fleet.stop_data_plane();
    // A dead process's ports hold slots in the services until cleaned.
    quarry_ipc::cleanup_dead_nodes();
    while let Some(c) = heartbeats.recv_timeout(Duration::ZERO)? {
        state.receive(c, bar);
    }
    let resume = state.resume_point();
    bar.println(&format!(
        "{why}; restarting miners and decoders at mining batch {}, step {} (restart {restarts})",
        resume.0, resume.2
    ));
    state.decoders.clear();
    state.miners.clear();
    std::thread::sleep(backoff(fleet.launch.spec.supervise.backoff_ms, restarts));
    fleet.spawn_data_plane(resume)
}

/// The run's end when `c` exited with [`quarry_ipc::EXIT_FATAL`]: its error, not a restart.
fn fatal(c: &Child, status: &std::process::ExitStatus) -> Option<LaunchError> {
    (status.code() == Some(quarry_ipc::EXIT_FATAL as i32)).then(|| LaunchError::Fatal {
        role: c.role.name(),
        last: last_line(&c.log, status),
        log: c.log.clone(),
    })
}

/// The last non-empty line of a process's log (its error), else its exit status.
fn last_line(log: &Path, status: &std::process::ExitStatus) -> String {
    std::fs::read_to_string(log)
        .ok()
        .and_then(|t| t.lines().rev().find(|l| !l.trim().is_empty()).map(str::to_string))
        .unwrap_or_else(|| status.to_string())
}

/// The name `latest` gives in a checkpoint directory, or a word saying there is none yet.
fn latest_checkpoint_name(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("latest"))
        .map(|s| dir.join(s.trim()).display().to_string())
        .unwrap_or_else(|_| format!("none yet in {}", dir.display()))
}

/// Restarts allowed per time window: a week-long run survives occasional faults, a process
/// that keeps failing still ends the run.
struct RestartBudget {
    max: u32,
    window: Duration,
    times: std::collections::VecDeque<Instant>,
}

impl RestartBudget {
    fn new(max: u32, window: Duration) -> Self {
        Self { max, window, times: Default::default() }
    }

    /// Records a restart; false when it is over the budget of its window.
    fn allow(&mut self) -> bool {
        let now = Instant::now();
        while self.times.front().is_some_and(|t| now.duration_since(*t) > self.window) {
            self.times.pop_front();
        }
        self.times.push_back(now);
        self.times.len() as u32 <= self.max
    }
}

fn too_many(c: &Child, budget: &RestartBudget, status: &std::process::ExitStatus) -> LaunchError {
    LaunchError::TooManyRestarts {
        role: c.role.name(),
        restarts: budget.times.len() as u32,
        window_s: budget.window.as_secs(),
        status: status.to_string(),
        log: c.log.clone(),
    }
}

/// Restart delay: `base` doubled per restart, at most 10 s.
fn backoff(base_ms: u64, restarts: u32) -> Duration {
    Duration::from_millis(base_ms.saturating_mul(1 << restarts.saturating_sub(1).min(16)).min(10_000))
}

impl Fleet<'_> {
    /// CPU use per role kind since the last call, percent of one core.
    fn cpu_percent(&mut self) -> Vec<(&'static str, f64)> {
        let mut by: Vec<(&'static str, f64)> = Vec::new();
        for c in self.every_process() {
            let p = c.cpu_percent();
            match by.iter_mut().find(|(k, _)| *k == c.role.kind()) {
                Some((_, v)) => *v += p,
                None => by.push((c.role.kind(), p)),
            }
        }
        by
    }
}

mod progress;
pub use progress::{terminal, TerminalLog, PLAIN_PERIOD};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_resume_point_is_the_trainers_last_batch_and_backoff_doubles() {
        let mut s = State { ranks: 1, ..State::default() };
        assert_eq!(s.resume_point(), (0, 0, 0));
        let mut c = Control::heartbeat(process::TRAINER, 0);
        (c.step, c.batch, c.batch_first_step) = (17, 3, 12);
        s.absorb(c);
        (c.step, c.batch) = (15, 2);
        s.absorb(c);
        assert_eq!(s.resume_point(), (3, 12, 17), "an older heartbeat never moves the position back");
        let mut two = State { ranks: 2, start: (1, 4, 6), ..State::default() };
        two.absorb(c);
        assert_eq!(two.resume_point(), (1, 4, 6), "until every rank reports, the start holds");
        let mut c1 = Control::heartbeat(process::TRAINER, 1);
        (c1.step, c1.batch, c1.batch_first_step) = (14, 2, 12);
        two.absorb(c1);
        assert_eq!(two.resume_point(), (2, 12, 14), "the slowest rank's position");
        assert_eq!(two.steps(), 14);
        let mut r = Control::heartbeat(process::TRAINER, 1);
        (r.kind, r.step, r.batch, r.batch_first_step) = (control::RESYNC, 15, 2, 12);
        two.absorb(r);
        assert_eq!(two.resync.take(), Some((1, 15)), "a lost step asks for a restart");
        two.resynced.insert(1, 15);
        two.absorb(r);
        assert_eq!(two.resync, None, "the same request again is not a second restart");
        assert_eq!(two.resume_point(), (2, 12, 15), "the restart starts where the asking rank waits");
        assert_eq!(backoff(250, 1), Duration::from_millis(250));
        assert_eq!(backoff(250, 3), Duration::from_millis(1000));
        assert_eq!(backoff(250, 30), Duration::from_secs(10));
    }
}
