//! `quarry launch` end to end through the real binary: a tiny run with every service; `kill -9`
//! of a miner and of a decoder mid-run (the run finishes with the same steps as an
//! uninterrupted one); two runs at once; bad specs; Ctrl-C leaves no shared memory; a run
//! killed outright is cleaned at the next start; another user cannot attach to a run.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::RwLock;
use std::time::{Duration, Instant};

use quarry_store::{BuildOptions, Codec, EncodeOptions};
use quarry_world::{World, WorldConfig};

/// Tests that compare /dev/shm before and after take it for writing, every other launch for
/// reading: other launches run in parallel, never beside a before/after comparison.
static SHM: RwLock<()> = RwLock::new(());

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    SHM.read().unwrap_or_else(|e| e.into_inner())
}

fn exclusive() -> std::sync::RwLockWriteGuard<'static, ()> {
    SHM.write().unwrap_or_else(|e| e.into_inner())
}

const ROLE: &str = "QUARRY_LAUNCH_TEST_ROLE";

fn quarry() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quarry"));
    c.env("RUST_LOG", "warn");
    c
}

fn build_store(dir: &Path) {
    let world = World::generate(WorldConfig::new(3, 700));
    let opts = BuildOptions {
        encode: EncodeOptions { codec: Codec::Jpeg, ..Default::default() },
        metadata_only: false,
        source: "launch test".into(),
    };
    world.write_store(dir, opts, false, &|_, _| {}).unwrap();
}

/// A tiny world and a spec for it in a temporary directory.
struct Fixture {
    tmp: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        build_store(&tmp.path().join("store"));
        Self { tmp }
    }

    /// A spec with the null trainer at `step_ms`; `extra` goes into `[mining]`.
    fn spec(&self, name: &str, steps: u64, step_ms: u64, extra: &str) -> PathBuf {
        self.spec_with(name, steps, extra, &format!("kind = \"null\"\nstep_ms = {step_ms}\n"))
    }

    /// A spec with `trainer` as the body of its `[trainer]` section.
    fn spec_with(&self, name: &str, steps: u64, extra: &str, trainer: &str) -> PathBuf {
        let store = self.tmp.path().join("store");
        let text = format!(
            "[run]\nstore = \"{}\"\nsteps = {steps}\n\n[mining]\nnegatives = 4\nhard_negatives = 2\n{extra}\n\
             [miners]\ncount = 2\n\n[decoders]\ncount = 2\nprefetch = 2\n\n[cache]\ndim = 16\npublish_ms = 200\n\n\
             [trainer]\n{trainer}\n[supervise]\nbackoff_ms = 50\n",
            store.display()
        );
        let p = self.tmp.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    }

    fn logs(&self, run: &str) -> PathBuf {
        self.tmp.path().join("logs").join(run)
    }

    fn launch(&self, spec: &Path, run: &str) -> Command {
        let mut c = quarry();
        c.arg("launch").arg(spec).args(["--run-id", run, "--no-progress", "--log-dir"]).arg(self.logs(run));
        c
    }
}

fn unique(name: &str) -> String {
    format!("t{}-{name}", std::process::id())
}

fn output(mut c: Command) -> Output {
    c.output().expect("quarry runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The trainer's per-step digests (its `steps.jsonl`).
fn digests(logs: &Path) -> Vec<String> {
    let t = std::fs::read_to_string(logs.join("steps.jsonl")).expect("the trainer wrote its step log");
    t.lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["digest"].as_str().unwrap().to_string())
        .collect()
}

/// The latest step in the metrics file (0 before the first record).
fn metrics_step(logs: &Path) -> u64 {
    std::fs::read_to_string(logs.join("metrics.jsonl"))
        .ok()
        .and_then(|t| t.lines().last().and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok()))
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

fn wait_for_step(logs: &Path, child: &mut Child, step: u64) {
    let t = Instant::now();
    while metrics_step(logs) < step {
        assert!(child.try_wait().unwrap().is_none(), "the launch ended before step {step}");
        assert!(t.elapsed() < Duration::from_secs(120), "watchdog: no step {step} after 120 s");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Pids of the launch's processes of one role (`quarry serve <role> ... --run-id <run> --worker <w>`).
fn pids_of(run: &str, role: &str, worker: usize) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let has = |k: &str, v: &str| args.windows(2).any(|w| w[0] == k && w[1] == v);
        if args.get(1).is_some_and(|a| a == "serve")
            && args.get(2).is_some_and(|a| a == role)
            && has("--run-id", run)
            && has("--worker", &worker.to_string())
        {
            out.push(pid);
        }
    }
    out
}

fn kill9(run: &str, role: &str, worker: usize) {
    let pids = pids_of(run, role, worker);
    assert_eq!(pids.len(), 1, "one {role} {worker} of run {run}");
    // SAFETY: plain kill(2) of a process this test started (through the launcher).
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
}

fn shm_files() -> BTreeSet<String> {
    std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()
}

#[test]
fn a_tiny_launch_runs_every_service_and_reports() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("tiny");
    let spec = fx.spec("tiny", 60, 5, "");
    let o = output(fx.launch(&spec, &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains(&format!("run {run}: 60 steps, 120 tuples")), "{t}");
    assert!(t.contains("restarts: data plane 0"), "{t}");
    let logs = fx.logs(&run);
    assert_eq!(digests(&logs).len(), 60);
    let metrics = std::fs::read_to_string(logs.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().expect("metrics written")).unwrap();
    for key in ["tuples_per_s", "input_stall", "cache_version", "cpu_percent", "restarts"] {
        assert!(last.get(key).is_some(), "metrics lack {key}: {last}");
    }
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(
        cache.contains("rows written") && !cache.contains(" 0 rows written"),
        "the trainer's features reached the cache: {cache}"
    );
    assert!(!quarry_ipc::run_dir(&run).exists(), "the run directory is removed at the end");
}

#[test]
fn killed_miner_and_decoder_are_restarted_and_every_step_arrives_once() {
    let _g = shared();
    let fx = Fixture::new();
    // Without the feature cache the tuple stream is a pure function of the seed, so the killed
    // run must deliver exactly the steps of an uninterrupted one.
    let spec = fx.spec("kill", 150, 25, "use_cache = false\n");
    let clean = unique("clean");
    let o = output(fx.launch(&spec, &clean));
    assert!(o.status.success(), "{}", text(&o));
    let run = unique("kill");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 20);
    kill9(&run, "miner", 1);
    wait_for_step(&logs, &mut child, 80);
    kill9(&run, "decoder", 0);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("miner-1 died") && t.contains("decoder-0 died"), "{t}");
    assert!(t.contains("restarts: data plane 2"), "{t}");
    assert_eq!(digests(&logs), digests(&fx.logs(&clean)), "the same steps, each once, in order");
}

#[test]
fn two_launches_at_once_do_not_interfere_and_one_id_cannot_run_twice() {
    let _g = shared();
    let fx = Fixture::new();
    let spec = fx.spec("two", 80, 10, "use_cache = false\n");
    let (a, b) = (unique("a"), unique("b"));
    let mut ca = fx.launch(&spec, &a).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let cb = fx.launch(&spec, &b).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&fx.logs(&a), &mut ca, 1);
    let dup = output(fx.launch(&spec, &a));
    assert!(!dup.status.success() && text(&dup).contains("already running"), "{}", text(&dup));
    for c in [ca, cb] {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", text(&o));
    }
    assert_eq!(digests(&fx.logs(&a)), digests(&fx.logs(&b)));
}

#[test]
fn bad_specs_and_missing_stores_give_clear_errors() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        ("[run]\nstore = \"x\"\nsteps = 5\n[decoders]\ncount = 2\nprefech = 3\n", "unknown field `prefech`"),
        ("[run]\nstore = \"x\"\n", "missing field `steps`"),
        ("[run]\nstore = \"/nonexistent/store\"\nsteps = 5\n", "/nonexistent/store"),
    ];
    for (i, (spec, needle)) in cases.iter().enumerate() {
        let p = tmp.path().join(format!("bad{i}.toml"));
        std::fs::write(&p, spec).unwrap();
        let o = output({
            let mut c = quarry();
            c.arg("launch").arg(&p).arg("--no-progress");
            c
        });
        let t = text(&o);
        assert!(!o.status.success() && t.contains(needle) && t.contains(&format!("bad{i}.toml")), "{needle}: {t}");
    }
    let o = output({
        let mut c = quarry();
        c.args(["launch", "/nonexistent/spec.toml"]);
        c
    });
    assert!(text(&o).contains("reading launch spec /nonexistent/spec.toml"), "{}", text(&o));
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_no_shared_memory() {
    let _g = exclusive();
    let fx = Fixture::new();
    let run = unique("ctrlc");
    let spec = fx.spec("ctrlc", 100_000, 20, "");
    let before = shm_files();
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let logs = fx.logs(&run);
    wait_for_step(&logs, &mut child, 5);
    assert!(shm_files().len() > before.len(), "a running launch holds shared memory");
    // SAFETY: plain kill(2) of our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(!o.status.success() && t.contains("interrupted"), "{t}");
    let left: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(left.is_empty(), "shared memory left after Ctrl-C: {left:?}");
    assert!(!quarry_ipc::run_dir(&run).exists());
    for role in ["miner", "decoder"] {
        assert!(pids_of(&run, role, 0).is_empty(), "a {role} survived Ctrl-C");
    }
}

#[test]
fn a_run_killed_outright_is_cleaned_at_the_next_start() {
    let _g = exclusive();
    let fx = Fixture::new();
    let run = unique("stale");
    let spec = fx.spec("stale", 100_000, 20, "");
    let before = shm_files();
    let mut c = fx.launch(&spec, &run);
    std::os::unix::process::CommandExt::process_group(&mut c, 0);
    let mut child = c.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    wait_for_step(&fx.logs(&run), &mut child, 5);
    // SAFETY: kill(2) of the process group this test created: the launcher and its children.
    unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
    child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert!(quarry_ipc::run_dir(&run).exists(), "a killed run leaves its directory");
    assert!(shm_files().len() > before.len(), "and iceoryx2 files");
    let short = fx.spec("stale2", 10, 0, "");
    let o = output(fx.launch(&short, &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("cleaned") && t.contains("killed run"), "{t}");
    let left: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(left.is_empty(), "shared memory left: {left:?}");
}

#[test]
fn a_torch_launch_trains_checkpoints_resumes_and_evaluates() {
    let _g = shared();
    let fx = Fixture::new();
    let torch = "kind = \"torch\"\narch = \"small\"\nlr = 1e-4\ncheckpoint_every = 3\nrefresh_per_step = 4\n";
    let spec_for = |steps: u64| fx.spec_with(&format!("torch-{steps}"), steps, "", torch);
    let run = unique("torch");
    let o = output(fx.launch(&spec_for(6), &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let logs = fx.logs(&run);
    let trainer = std::fs::read_to_string(logs.join("trainer.log")).unwrap();
    assert!(trainer.contains("steps 0..6"), "{trainer}");
    let ckpts = logs.join("checkpoints");
    assert_eq!(std::fs::read_to_string(ckpts.join("latest")).unwrap().trim(), "step-00000006");
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(
        cache.contains("rows written") && !cache.contains(" 0 rows written"),
        "embeddings reached the cache: {cache}"
    );
    // Resume: the same run id and log directory, more steps.
    let mut c = fx.launch(&spec_for(9), &run);
    c.arg("--resume");
    let o = output(c);
    assert!(o.status.success(), "{}", text(&o));
    let trainer = std::fs::read_to_string(logs.join("trainer.log")).unwrap();
    assert!(trainer.contains("steps 6..9"), "the resumed trainer continues at step 6: {trainer}");
    // Evaluation of the untrained and the trained network beside raw pixels.
    let out_dir = fx.tmp.path().join("eval");
    let mut e = quarry();
    e.args(["eval", "--untrained", "small", "--pca-images", "150", "--max-queries", "40", "--threads", "1", "--store"])
        .arg(fx.tmp.path().join("store"))
        .arg("--checkpoint")
        .arg(&ckpts)
        .arg("--out")
        .arg(&out_dir);
    let o = output(e);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    for row in ["raw pixels", "untrained small", "trained small", "upper bound", "mean (cross)"] {
        assert!(t.contains(row), "eval prints the {row} row: {t}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["table"]["rows"].as_array().unwrap().len(), 4);
    assert!(out_dir.join("eval.png").exists());
    assert!(out_dir.join("eval-1-raw-pixels.png").exists(), "one chart per row");
}

/// Re-executed as another user: try to attach to the run's plan service.
fn intruder_if_child() {
    let Ok(run) = std::env::var(ROLE) else { return };
    quarry_ipc::quiet_logs();
    let attached = quarry_ipc::node("intruder").and_then(|node| {
        quarry_ipc::Receiver::<quarry_proto::TuplePlan>::open(
            &node,
            &quarry_proto::plan_service(&run, 0),
            quarry_ipc::plans_qos(1),
        )
        .map(|_| ())
    });
    match attached {
        Ok(()) => {
            println!("ATTACHED");
            std::process::exit(0)
        }
        Err(e) => {
            println!("REFUSED: {e}");
            std::process::exit(3)
        }
    }
}

#[test]
fn another_user_cannot_attach_to_a_run() {
    intruder_if_child();
    let _g = shared();
    // SAFETY: getuid has no preconditions.
    if unsafe { libc::getuid() } != 0 {
        eprintln!("skipped: switching to a second user needs root");
        return;
    }
    quarry_ipc::quiet_logs();
    let run = unique("trust");
    let node = quarry_ipc::node("owner").unwrap();
    let _plans: quarry_ipc::Sender<quarry_proto::TuplePlan> =
        quarry_ipc::Sender::open(&node, &quarry_proto::plan_service(&run, 0), quarry_ipc::plans_qos(1)).unwrap();
    // The test binary lives under root's home; a copy in a world-readable directory lets the
    // second user execute it.
    let dir = tempfile::Builder::new().prefix("quarry-trust").tempdir_in("/tmp").unwrap();
    let exe = dir.path().join("intruder");
    std::fs::copy(std::env::current_exe().unwrap(), &exe).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
    let attempt = |uid: Option<u32>| {
        let mut c = Command::new(&exe);
        c.args(["--exact", "another_user_cannot_attach_to_a_run", "--nocapture", "--test-threads=1"]).env(ROLE, &run);
        if let Some(u) = uid {
            std::os::unix::process::CommandExt::uid(&mut c, u);
            std::os::unix::process::CommandExt::gid(&mut c, u);
        }
        let o = c.output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned())
    };
    // The same probe as the owner attaches: the refusal below is about the user, not the probe.
    let (code, out) = attempt(None);
    assert_eq!(code, Some(0), "the owner attaches: {out}");
    let (code, out) = attempt(Some(65534));
    assert_eq!(code, Some(3), "user nobody must be refused: {out}");
    assert!(out.contains("REFUSED"), "{out}");
}
