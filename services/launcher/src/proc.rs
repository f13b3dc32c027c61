//! Child processes of a run: each is `quarry serve <role> <flags>`, its stdout and stderr
//! appended to a log file, its CPU time read from `/proc`.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::spec::{Launch, TrainerKind};
use crate::LaunchError;

/// The kernel's name for the running executable's image.
const SELF_EXE: &str = "/proc/self/exe";

/// The running executable as a path that stays valid for the whole run: `/proc/self/exe` names
/// the image this process runs, not a directory entry, so a rebuild that replaces or deletes
/// the file mid-run (`cargo build`) cannot stop the launcher from starting or restarting its
/// processes with the code it was started with. Elsewhere than Linux, the file's path.
pub fn own_exe() -> std::io::Result<PathBuf> {
    match Path::new(SELF_EXE).exists() {
        true => Ok(PathBuf::from(SELF_EXE)),
        false => std::env::current_exe(),
    }
}

/// What a child process does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Miner k.
    Miner(usize),
    /// Decoder j.
    Decoder(usize),
    /// The feature cache.
    Cache,
    /// Refresher k.
    Refresher(usize),
    /// The trainer (data-parallel rank r of a python trainer; 0 otherwise).
    Trainer(usize),
    /// Not started yet.
    None,
}

impl Role {
    /// Kind name (for CPU totals).
    pub fn kind(self) -> &'static str {
        match self {
            Role::Miner(_) => "miners",
            Role::Decoder(_) => "decoders",
            Role::Cache => "cache",
            Role::Refresher(_) => "refreshers",
            Role::Trainer(_) => "trainer",
            Role::None => "none",
        }
    }

    /// Process name, e.g. `miner-1` (also the log file's name).
    pub fn name(self) -> String {
        match self {
            Role::Miner(k) => format!("miner-{k}"),
            Role::Decoder(j) => format!("decoder-{j}"),
            Role::Cache => "feature-cache".into(),
            Role::Refresher(k) => format!("refresher-{k}"),
            // Rank 0's log keeps the one-trainer name.
            Role::Trainer(0) => "trainer".into(),
            Role::Trainer(r) => format!("trainer-{r}"),
            Role::None => "none".into(),
        }
    }
}

/// One supervised process.
pub struct Child {
    /// What it does.
    pub role: Role,
    /// Its log file.
    pub log: PathBuf,
    child: Option<std::process::Child>,
    status: Option<ExitStatus>,
    cpu_last: (f64, Instant),
    cpu_final: f64,
    mem: Memory,
}

/// Resident memory of one process, the largest seen while it ran.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Memory {
    /// Peak resident set (VmHWM: private memory, mapped store pages and shared memory it touched), KiB.
    pub peak_kib: u64,
    /// Largest private anonymous part seen (RssAnon: what it costs beyond the shared pages), KiB.
    pub anon_kib: u64,
}

impl Memory {
    /// Reads `/proc/<pid>/status` (None once the process is gone).
    fn of(pid: u32) -> Option<Self> {
        let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let kib = |key: &str| -> Option<u64> {
            let v = s.lines().find_map(|l| l.strip_prefix(key))?;
            v.trim().trim_end_matches("kB").trim().parse().ok()
        };
        Some(Self { peak_kib: kib("VmHWM:")?, anon_kib: kib("RssAnon:").unwrap_or(0) })
    }

    /// The larger of each figure.
    pub fn max(self, o: Self) -> Self {
        Self { peak_kib: self.peak_kib.max(o.peak_kib), anon_kib: self.anon_kib.max(o.anon_kib) }
    }
}

/// Clock ticks per second of `/proc/<pid>/stat` times.
fn ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// CPU seconds (user + system) of a live process, from `/proc/<pid>/stat`.
fn cpu_of(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces; fields after its closing ')' are fixed.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let (u, s) = (f.get(11)?.parse::<f64>().ok()?, f.get(12)?.parse::<f64>().ok()?);
    Some((u + s) / ticks_per_s())
}

/// True when process `pid` exists (and is not a zombie).
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => s.rfind(')').and_then(|i| s.get(i + 2..i + 3)).is_some_and(|st| st != "Z"),
        Err(_) => false,
    }
}

impl Child {
    /// A slot for a process not started yet.
    pub fn placeholder() -> Self {
        Self {
            role: Role::None,
            log: PathBuf::new(),
            child: None,
            status: None,
            cpu_last: (0.0, Instant::now()),
            cpu_final: 0.0,
            mem: Memory::default(),
        }
    }

    /// Starts `exe serve <role> args`, output appended to `log`.
    pub fn spawn(exe: &Path, role: Role, args: &[String], threads: usize, log: &Path) -> Result<Self, LaunchError> {
        let mut cmd = Command::new(exe);
        if exe == Path::new(SELF_EXE) {
            // `ps` and the logs show the file's name, not the kernel's alias for it.
            if let Ok(name) = std::env::current_exe() {
                let name = name.to_string_lossy().into_owned();
                std::os::unix::process::CommandExt::arg0(&mut cmd, name.trim_end_matches(" (deleted)"));
            }
        }
        cmd.arg("serve").args(args);
        Self::spawn_command(cmd, role, threads, log)
    }

    /// Starts `cmd` as `role`, output appended to `log`; it dies with the launcher.
    pub fn spawn_command(mut cmd: Command, role: Role, threads: usize, log: &Path) -> Result<Self, LaunchError> {
        let program = cmd.get_program().to_string_lossy().into_owned();
        let what = || format!("starting {} ({program})", role.name());
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .map_err(|source| LaunchError::Io { what: format!("opening log {}", log.display()), source })?;
        let err = out.try_clone().map_err(|source| LaunchError::Io { what: what(), source })?;
        let launcher = std::process::id();
        // SAFETY: the closure runs in the forked child before exec and only makes
        // async-signal-safe calls (prctl, getppid).
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut cmd, move || {
                // Every process of a run dies with its launcher, even one killed by SIGKILL.
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The launcher may have died between fork and prctl: nothing would signal us then.
                if libc::getppid() as u32 != launcher {
                    return Err(std::io::Error::other("the launcher exited while starting this process"));
                }
                Ok(())
            })
        };
        let child = cmd
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            // libgomp's busy-waiting threads would steal the other processes' cores.
            .env("OMP_WAIT_POLICY", "PASSIVE")
            // One thread per process unless the spec says otherwise: processes, not thread
            // pools, are the unit of scaling, so workers do not fight over cores in bursts.
            .env("RAYON_NUM_THREADS", threads.to_string())
            .spawn()
            .map_err(|source| LaunchError::Io { what: what(), source })?;
        tracing::debug!(role = role.name(), pid = child.id(), "started");
        Ok(Self {
            role,
            log: log.to_path_buf(),
            child: Some(child),
            status: None,
            cpu_last: (0.0, Instant::now()),
            cpu_final: 0.0,
            mem: Memory::default(),
        })
    }

    /// Its pid while running.
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().filter(|_| self.status.is_none()).map(|c| c.id())
    }

    /// The exit status once it has exited (reaped), else None.
    pub fn status(&self) -> Option<ExitStatus> {
        self.status
    }

    /// Whether it has exited (reaped now if so), and how.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            let pid = self.pid();
            if let Some(c) = self.child.as_mut() {
                let cpu = pid.and_then(cpu_of);
                if let Ok(Some(st)) = c.try_wait() {
                    self.cpu_final = cpu.unwrap_or(self.cpu_last.0);
                    self.status = Some(st);
                }
            }
        }
        self.status
    }

    /// CPU seconds used so far.
    pub fn cpu_s(&mut self) -> f64 {
        if self.exited().is_some() {
            return self.cpu_final;
        }
        self.pid().and_then(cpu_of).unwrap_or(self.cpu_final)
    }

    /// Its resident memory, the largest seen so far (sampled here and by [`Child::cpu_percent`],
    /// once a second: VmHWM is itself a peak, so only the last moments before it exits escape).
    pub fn memory(&mut self) -> Memory {
        if let Some(m) = self.pid().and_then(Memory::of) {
            self.mem = self.mem.max(m);
        }
        self.mem
    }

    /// CPU use since the last call, percent of one core.
    pub fn cpu_percent(&mut self) -> f64 {
        self.memory();
        let now = self.cpu_s();
        let (prev, t) = self.cpu_last;
        self.cpu_last = (now, Instant::now());
        let dt = t.elapsed().as_secs_f64();
        if dt > 0.0 {
            100.0 * (now - prev).max(0.0) / dt
        } else {
            0.0
        }
    }

    /// Kills it outright (SIGKILL; it is reaped by [`Child::exited`]).
    pub fn kill(&self) {
        self.signal(libc::SIGKILL);
    }

    fn signal(&self, sig: libc::c_int) {
        if let Some(pid) = self.pid() {
            // SAFETY: kill has no memory preconditions; the pid is our unreaped child.
            unsafe { libc::kill(pid as libc::pid_t, sig) };
        }
    }
}

/// How long processes get to exit after SIGTERM before SIGKILL.
const GRACE: Duration = Duration::from_secs(3);

/// The feature cache's grace: it writes its last snapshot on the way out (754k rows are a
/// 400 MB file and an fsync; at 3 s a 1M-image run killed it mid-write, and a resumed run would
/// have started from the snapshot 10 s older).
const CACHE_GRACE: Duration = Duration::from_secs(30);

/// How long `role` gets after SIGTERM.
fn grace(role: Role) -> Duration {
    if role == Role::Cache {
        CACHE_GRACE
    } else {
        GRACE
    }
}

/// Stops every process: SIGTERM, then SIGKILL once its grace period is over; reaps them all.
pub fn terminate_all(children: &mut [Child]) {
    for c in children.iter_mut() {
        if c.exited().is_none() {
            c.signal(libc::SIGTERM);
        }
    }
    let t = Instant::now();
    loop {
        let mut waiting = false;
        for c in children.iter_mut() {
            if c.child.is_none() || c.exited().is_some() {
                continue;
            }
            let g = grace(c.role);
            if t.elapsed() < g {
                waiting = true;
                continue;
            }
            tracing::warn!(role = c.role.name(), "did not stop within {g:?}; killing it");
            // Its CPU time, read while it still runs: reaped by `wait` below, its /proc entry
            // is gone, and the run's CPU summary would count it as 0.
            c.cpu_final = c.cpu_s();
            c.memory();
            c.signal(libc::SIGKILL);
            if let Some(ch) = c.child.as_mut() {
                c.status = ch.wait().ok();
            }
        }
        if !waiting {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The null trainer's step log of `rank`: `steps.jsonl` for rank 0, `steps-<r>.jsonl` for others.
pub fn steps_log(rank: usize) -> String {
    if rank == 0 {
        "steps.jsonl".into()
    } else {
        format!("steps-{rank}.jsonl")
    }
}

/// The trainer's checkpoint directory: the spec's, else `<log dir>/checkpoints`.
pub fn checkpoint_dir(launch: &Launch, log_dir: &Path) -> PathBuf {
    launch.spec.trainer.checkpoint_dir.clone().unwrap_or_else(|| log_dir.join("checkpoints"))
}

/// Where a run resumes from the latest checkpoint in `dir`: (mining batch, its first step,
/// next step), read from the checkpoint's `state.json`.
pub fn checkpoint_position(dir: &Path) -> Result<(u64, u64, u64), LaunchError> {
    let bad = |what: String| LaunchError::Io { what, source: std::io::Error::other("unreadable") };
    let name = std::fs::read_to_string(dir.join("latest")).map_err(|source| LaunchError::Io {
        what: format!("--resume: no checkpoint in {} (latest)", dir.display()),
        source,
    })?;
    let state_path = dir.join(name.trim()).join("state.json");
    let text = std::fs::read_to_string(&state_path)
        .map_err(|source| LaunchError::Io { what: format!("--resume: reading {}", state_path.display()), source })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("--resume: {}: {e}", state_path.display())))?;
    let get = |k: &str| v[k].as_u64().ok_or_else(|| bad(format!("--resume: {} has no `{k}`", state_path.display())));
    Ok((get("batch")?, get("batch_first_step")?, get("step")?))
}

/// The shared matrix of the run's feature cache, in its shared-memory directory.
pub fn shared_matrix(launch: &Launch) -> PathBuf {
    quarry_ipc::run_dir(&launch.run_id).join("features.shm")
}

/// Where the trainer publishes weights for the refreshers.
pub fn weights_dir(launch: &Launch) -> PathBuf {
    quarry_ipc::run_dir(&launch.run_id).join("weights")
}

/// The `serve` arguments of `role` for this launch; `resume` = (mining batch, its first step,
/// next step) for a restarted data plane.
pub fn service_args(launch: &Launch, role: Role, log_dir: &Path, resume: (u64, u64, u64)) -> Vec<String> {
    let s = &launch.spec;
    let snapshot = shared_matrix(launch);
    let refreshing = s.cache.policy != "trainer";
    let (batch, first, next) = resume;
    let mut flags: Vec<(&str, String)> =
        vec![("store", s.run.store.display().to_string()), ("run-id", launch.run_id.clone())];
    let mut switches: Vec<&str> = Vec::new();
    let name = match role {
        Role::Miner(k) => {
            flags.extend([
                ("worker", k.to_string()),
                ("workers", s.miners.count.to_string()),
                ("decoders", s.decoders.count.to_string()),
                ("seed", s.run.seed.to_string()),
                ("anchors", s.mining.anchors.clone()),
                ("positives", s.mining.positives.to_string()),
                ("hard-positives", s.mining.hard_positives.to_string()),
                ("negatives", s.mining.negatives.to_string()),
                ("hard-negatives", s.mining.hard_negatives.to_string()),
                ("start-batch", batch.to_string()),
                ("search", s.miners.search.clone()),
                ("max-lead-steps", s.miners.lead_steps(s.run.tuples_per_step, s.cache.max_age_steps).to_string()),
                ("tuples-per-step", s.run.tuples_per_step.to_string()),
            ]);
            if s.mining.use_cache {
                flags.push(("features", snapshot.display().to_string()));
                if let Some(a) = s.cache.max_age_steps {
                    flags.push(("max-age-steps", a.to_string()));
                }
                if s.cache.policy == "paper" {
                    switches.push("--paper");
                }
            }
            for (k, v) in [("r1", s.mining.r1), ("r2", s.mining.r2), ("max-yaw-deg", s.mining.max_yaw_deg)] {
                if let Some(v) = v {
                    flags.push((k, v.to_string()));
                }
            }
            let m = &s.mining;
            for (on, sw) in [
                (!m.hp, "--no-hp"),
                (!m.pn, "--no-pn"),
                (m.other_traversal, "--other-traversal"),
                (m.quadruplet, "--quadruplet"),
                (m.compat, "--compat"),
            ] {
                if on {
                    switches.push(sw);
                }
            }
            "miner"
        }
        Role::Decoder(j) => {
            flags.extend([
                ("worker", j.to_string()),
                ("workers", s.decoders.count.to_string()),
                ("miners", s.miners.count.to_string()),
                ("ranks", launch.world_ranks().to_string()),
                ("nodes", launch.hosts.nodes.to_string()),
                ("node-rank", launch.hosts.node_rank.to_string()),
                ("tuples-per-step", s.run.tuples_per_step.to_string()),
                ("steps", s.run.steps.to_string()),
                ("prefetch", s.decoders.prefetch.to_string()),
                ("start-batch", batch.to_string()),
                ("start-step", first.to_string()),
                ("publish-from", next.to_string()),
            ]);
            if let Some([w, h]) = s.decoders.size {
                flags.push(("size", format!("{w}x{h}")));
            }
            if s.decoders.augment > 0.0 {
                flags.push(("augment", s.decoders.augment.to_string()));
            }
            if s.decoders.clutter > 0.0 {
                flags.push(("clutter", s.decoders.clutter.to_string()));
            }
            if s.decoders.fog > 0.0 {
                flags.push(("fog", s.decoders.fog.to_string()));
                if s.decoders.fog_density != 1.0 {
                    flags.push(("fog-density", s.decoders.fog_density.to_string()));
                }
            }
            if !s.run.read_ahead {
                switches.push("--no-read-ahead");
            }
            "decoder"
        }
        Role::Cache => {
            flags.extend([
                ("dim", s.cache.dim.to_string()),
                ("shared", snapshot.display().to_string()),
                ("snapshot", log_dir.join("features.snapshot").display().to_string()),
                ("snapshot-s", s.cache.snapshot_s.to_string()),
                ("policy", s.cache.policy.clone()),
                ("refreshers", s.refreshers.count.to_string()),
                ("seed", s.run.seed.to_string()),
                ("anchors", s.mining.anchors.clone()),
                ("tuples-per-step", s.run.tuples_per_step.to_string()),
                ("paper-refresh-steps", s.cache.paper_refresh_steps.to_string()),
                ("refresh-margin", s.cache.refresh_margin.to_string()),
                ("start-batch", batch.to_string()),
                ("start-first-step", first.to_string()),
                ("start-step", next.to_string()),
                ("max-lead-steps", s.miners.lead_steps(s.run.tuples_per_step, s.cache.max_age_steps).to_string()),
            ]);
            if let Some(a) = s.cache.max_age_steps {
                flags.push(("max-age-steps", a.to_string()));
            }
            "feature-cache"
        }
        Role::Refresher(k) => {
            flags.extend([
                ("worker", k.to_string()),
                ("arch", s.trainer.arch.clone()),
                ("seed", s.run.seed.to_string()),
                ("cache-dim", s.cache.dim.to_string()),
                ("weights-dir", weights_dir(launch).display().to_string()),
                ("device", s.refreshers.device.clone()),
                ("threads", s.refreshers.threads.to_string()),
            ]);
            // The rows are embedded at the scale the network trains at.
            if let Some([w, h]) = s.decoders.size {
                flags.push(("size", format!("{w}x{h}")));
            }
            if !s.run.read_ahead {
                switches.push("--no-read-ahead");
            }
            "refresher"
        }
        Role::Trainer(rank) => match launch.trainer {
            TrainerKind::Null => {
                flags.extend([
                    ("decoders", s.decoders.count.to_string()),
                    ("steps", s.run.steps.to_string()),
                    ("prefetch", s.decoders.prefetch.to_string()),
                    ("step-ms", s.trainer.step_ms.to_string()),
                    ("timeout-s", s.trainer.timeout_s.to_string()),
                    ("feature-dim", s.cache.dim.to_string()),
                    ("rank", launch.global_rank(rank).to_string()),
                    ("ranks", launch.world_ranks().to_string()),
                    ("nodes", launch.hosts.nodes.to_string()),
                    ("log", log_dir.join(steps_log(rank)).display().to_string()),
                ]);
                "null-trainer"
            }
            TrainerKind::Torch => {
                let t = &s.trainer;
                let ckpt = checkpoint_dir(launch, log_dir);
                flags.extend([
                    ("decoders", s.decoders.count.to_string()),
                    ("steps", s.run.steps.to_string()),
                    ("prefetch", s.decoders.prefetch.to_string()),
                    ("timeout-s", s.trainer.timeout_s.to_string()),
                    ("arch", t.arch.clone()),
                    ("loss", t.loss.clone()),
                    ("volume-form", t.volume_form.clone()),
                    ("triplet-weight", t.triplet_weight.to_string()),
                    ("margin", t.margin.to_string()),
                    ("lr", t.lr.to_string()),
                    ("lr-schedule", t.lr_schedule.clone()),
                    ("lr-decay", t.lr_decay.to_string()),
                    ("lr-decay-steps", t.lr_decay_steps.to_string()),
                    ("lr-steps", t.lr_steps.unwrap_or(s.run.steps).to_string()),
                    ("lr-min", t.lr_min.to_string()),
                    ("seed", s.run.seed.to_string()),
                    ("cache-dim", s.cache.dim.to_string()),
                    ("device", t.device.clone()),
                    ("threads", t.threads.to_string()),
                    ("checkpoint-dir", ckpt.display().to_string()),
                    ("checkpoint-every", t.checkpoint_every.to_string()),
                    ("refresh-per-step", t.refresh_per_step.to_string()),
                    ("diagnostics-dir", log_dir.join("conditions").display().to_string()),
                    ("diagnostics-every", t.diagnostics_every.to_string()),
                ]);
                if let Some(m) = t.max_minutes {
                    flags.push(("max-minutes", m.to_string()));
                }
                if refreshing {
                    flags.push(("weights-dir", weights_dir(launch).display().to_string()));
                    flags.push(("weights-every", t.weights_every.to_string()));
                }
                if let Some(w) = &t.weights {
                    flags.push(("weights", w.display().to_string()));
                }
                // The paper's windows are embedded by the refreshers, each with one network:
                // the trainer's rows are not wanted (the cache would drop them anyway).
                if s.cache.policy == "paper" {
                    switches.push("--no-publish");
                }
                if next > 0 {
                    switches.push("--resume");
                }
                "trainer"
            }
            // Not a `quarry serve` process: see [`python_rank`].
            TrainerKind::Python => return Vec::new(),
        },
        Role::None => return Vec::new(),
    };
    let mut args = vec![name.to_string()];
    for (k, v) in flags {
        args.push(format!("--{k}"));
        args.push(v);
    }
    args.extend(switches.into_iter().map(String::from));
    args
}

/// The interpreter a leading `python` in a python trainer's command means: `$QUARRY_PYTHON`,
/// else the project's venv (`~/.cache/quarry/venv`, made by `.ci/setup`, where the client is
/// installed), else `python3` from `PATH`.
pub fn python_exe() -> PathBuf {
    if let Some(p) = std::env::var_os("QUARRY_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache/quarry/venv/bin/python"));
    venv.filter(|p| p.is_file()).unwrap_or_else(|| PathBuf::from("python3"))
}

/// What a python rank is told, beside its command: the run (for `quarry.attach()`) and the
/// `torch.distributed` rendezvous, as `torchrun` sets it.
pub struct RankEnv {
    /// The ranks' rendezvous: address and port.
    pub master: (String, u16),
    /// (mining batch, its first step, next step) the run starts from.
    pub resume: (u64, u64, u64),
}

/// The command of python rank `rank`: the spec's `command` with the environment the Python
/// client and `torch.distributed` read (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`,
/// `MASTER_PORT`, and `QUARRY_*`: run id, store, decoders, steps, checkpoints, resume point).
pub fn python_rank(launch: &Launch, rank: usize, log_dir: &Path, env: &RankEnv) -> Command {
    let s = &launch.spec;
    let t = &s.trainer;
    let (program, rest) = t.command.split_first().expect("validated: a python trainer has a command");
    let mut cmd = Command::new(if program == "python" { python_exe() } else { PathBuf::from(program) });
    cmd.args(rest);
    let (batch, first, next) = env.resume;
    let vars: Vec<(&str, String)> = vec![
        ("QUARRY_RUN_ID", launch.run_id.clone()),
        ("QUARRY_LAYOUT_VERSION", quarry_proto::LAYOUT_VERSION.to_string()),
        ("QUARRY_SPEC", launch.spec_path.display().to_string()),
        ("QUARRY_STORE", s.run.store.display().to_string()),
        ("QUARRY_DECODERS", s.decoders.count.to_string()),
        ("QUARRY_STEPS", s.run.steps.to_string()),
        ("QUARRY_PREFETCH", s.decoders.prefetch.to_string()),
        ("QUARRY_TIMEOUT_S", t.timeout_s.to_string()),
        ("QUARRY_HOST_TIMEOUT_S", t.host_timeout_s.to_string()),
        ("QUARRY_TUPLES_PER_STEP", s.run.tuples_per_step.to_string()),
        ("QUARRY_CACHE_DIM", s.cache.dim.to_string()),
        ("QUARRY_SEED", s.run.seed.to_string()),
        ("QUARRY_LOG_DIR", log_dir.display().to_string()),
        ("QUARRY_CHECKPOINT_DIR", checkpoint_dir(launch, log_dir).display().to_string()),
        ("QUARRY_CHECKPOINT_EVERY", t.checkpoint_every.to_string()),
        ("QUARRY_RESUME", if next > 0 { "1" } else { "0" }.into()),
        ("QUARRY_START", format!("{batch},{first},{next}")),
        ("QUARRY_NODES", launch.hosts.nodes.to_string()),
        ("QUARRY_NODE_RANK", launch.hosts.node_rank.to_string()),
        ("RANK", launch.global_rank(rank).to_string()),
        ("WORLD_SIZE", launch.world_ranks().to_string()),
        ("LOCAL_RANK", rank.to_string()),
        ("LOCAL_WORLD_SIZE", t.ranks.to_string()),
        ("GROUP_RANK", launch.hosts.node_rank.to_string()),
        ("MASTER_ADDR", env.master.0.clone()),
        ("MASTER_PORT", env.master.1.to_string()),
        ("OMP_NUM_THREADS", t.threads.to_string()),
        // Output line by line, so the rank's log shows where it is.
        ("PYTHONUNBUFFERED", "1".into()),
    ];
    cmd.envs(vars);
    cmd
}

/// A free TCP port on 127.0.0.1 for the ranks' rendezvous (the spec's, unless it says 0).
pub fn rendezvous_port(spec_port: u16) -> Result<u16, LaunchError> {
    if spec_port != 0 {
        return Ok(spec_port);
    }
    let l = std::net::TcpListener::bind(("127.0.0.1", 0))
        .map_err(|source| LaunchError::Io { what: "finding a free port for the ranks' rendezvous".into(), source })?;
    l.local_addr()
        .map(|a| a.port())
        .map_err(|source| LaunchError::Io { what: "finding a free port for the ranks' rendezvous".into(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_arguments_follow_the_spec_and_the_resume_point() {
        let text = "[run]\nstore = \"s\"\nsteps = 9\n[mining]\npn = false\nother_traversal = true\nnegatives = 4\nhard_negatives = 2\nr2 = 4.5\nanchors = \"condition-balanced\"\n[miners]\ncount = 3\n";
        let l = Launch::from_str(Path::new("t.toml"), text, None).unwrap();
        let a = service_args(&l, Role::Miner(2), Path::new("/l"), (5, 40, 43)).join(" ");
        assert!(a.starts_with("miner --store s --run-id t --worker 2 --workers 3"), "{a}");
        assert!(
            a.contains("--negatives 4 --hard-negatives 2")
                && a.contains("--start-batch 5")
                && a.ends_with("--no-pn --other-traversal"),
            "{a}"
        );
        assert!(a.contains("--features /dev/shm/") && a.contains("--r2 4.5") && !a.contains("--r1"), "{a}");
        // The cache computes the paper's windows from the same epochs as the miners.
        let c = service_args(&l, Role::Cache, Path::new("/l"), (5, 40, 43)).join(" ");
        assert!(a.contains("--anchors condition-balanced") && c.contains("--anchors condition-balanced"), "{c}");
        let d = service_args(&l, Role::Decoder(0), Path::new("/l"), (5, 40, 43)).join(" ");
        assert!(d.contains("--miners 3") && d.contains("--start-batch 5 --start-step 40 --publish-from 43"), "{d}");
        assert!(!d.contains("read-ahead"), "read-ahead is the default: {d}");
        let no_ra = Launch::from_str(
            Path::new("t.toml"),
            &text.replace("steps = 9\n", "steps = 9\nread_ahead = false\n"),
            None,
        )
        .unwrap();
        let d = service_args(&no_ra, Role::Decoder(0), Path::new("/l"), (5, 40, 43)).join(" ");
        assert!(d.ends_with("--no-read-ahead"), "{d}");
        let r = service_args(&no_ra, Role::Refresher(0), Path::new("/l"), (5, 40, 43)).join(" ");
        assert!(r.ends_with("--no-read-ahead") && !r.contains("--size"), "{r}");
        // A training size: the refreshers embed at the size the decoders give the trainer.
        let sized = Launch::from_str(
            Path::new("t.toml"),
            &text.replace("[miners]", "[decoders]\nsize = [120, 90]\n[miners]"),
            None,
        )
        .unwrap();
        for role in [Role::Decoder(0), Role::Refresher(0)] {
            let a = service_args(&sized, role, Path::new("/l"), (5, 40, 43)).join(" ");
            assert!(a.contains("--size 120x90"), "{a}");
        }
        assert!(alive(std::process::id()) && !alive(u32::MAX - 1));
        assert!(cpu_of(std::process::id()).is_some());
    }

    #[test]
    fn a_process_killed_for_ignoring_sigterm_keeps_its_cpu_seconds() {
        let dir = tempfile::tempdir().unwrap();
        let exe = dir.path().join("busy");
        std::fs::write(&exe, "#!/bin/sh\ntrap '' TERM\nwhile :; do :; done\n").unwrap();
        std::fs::set_permissions(&exe, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
        let mut c = vec![Child::spawn(&exe, Role::Miner(0), &[], 1, &dir.path().join("busy.log")).unwrap()];
        std::thread::sleep(Duration::from_millis(600));
        c[0].cpu_percent();
        let mem = c[0].memory();
        assert!(mem.peak_kib > 0 && mem.anon_kib > 0 && mem.anon_kib <= mem.peak_kib, "{mem:?}");
        terminate_all(&mut c);
        assert!(c[0].exited().is_some(), "killed and reaped");
        let cpu = c[0].cpu_s();
        assert!(cpu > 0.1, "a busy process that was killed reports {cpu} CPU seconds");
        assert!(c[0].memory().peak_kib >= mem.peak_kib, "its memory is kept once it is gone");
    }
}
