//! `quarry launch` end to end through the real binary: a tiny run with every service; `kill -9`
//! of a miner and of a decoder mid-run (the run finishes with the same steps as an
//! uninterrupted one); two runs at once; bad specs; Ctrl-C leaves no shared memory; a run
//! whose launcher is killed outright dies with it and is cleaned at the next start; a second
//! launcher is refused while the run lives; a slow trainer holds its producers back without
//! killing them; hung processes are restarted; another user runs beside a run and cannot
//! touch it; TensorBoard (its own reader, in the project's venv) reads back the run's and the
//! evaluation's scalars.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::RwLock;
use std::time::{Duration, Instant};

mod common;
use common::{kill9, metrics_step, pids_of, wait_for_step};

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
    common::tiny_store(dir);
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
        self.spec_cache(name, steps, extra, "", trainer)
    }

    /// The same with `cache` added to its `[cache]` section (which may open `[refreshers]`).
    fn spec_cache(&self, name: &str, steps: u64, extra: &str, cache: &str, trainer: &str) -> PathBuf {
        let store = self.tmp.path().join("store");
        let text = format!(
            "[run]\nstore = \"{}\"\nsteps = {steps}\n\n[mining]\nnegatives = 4\nhard_negatives = 2\n{extra}\n\
             [miners]\ncount = 2\n\n[decoders]\ncount = 2\nprefetch = 2\n\n[cache]\ndim = 16\n{cache}\n\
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

fn shm_files() -> BTreeSet<String> {
    std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect()
}

/// /dev/shm before a run. iceoryx2 creates a global management file at the first use of a
/// namespace on a host and keeps it; on a fresh machine that first use would otherwise fall
/// inside the test's before/after window, so the namespace is used once here first.
fn shm_before() -> BTreeSet<String> {
    quarry_ipc::quiet_logs();
    drop(quarry_ipc::node("baseline").expect("a node in this user's namespace"));
    shm_files()
}

/// Waits (at most `limit`) until no process of run `run` is left; returns the ones left.
fn wait_until_gone(run: &str, limit: Duration) -> Vec<i32> {
    let t = Instant::now();
    loop {
        let left: Vec<i32> = ["miner", "decoder", "feature-cache", "refresher", "null-trainer", "trainer"]
            .iter()
            .flat_map(|r| (0..4).flat_map(move |w| pids_of(run, r, w)))
            .collect();
        if left.is_empty() || t.elapsed() > limit {
            return left;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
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
    // What a run at scale is judged by: start-up, each process's memory, the shared memory.
    let mem = t.lines().find(|l| l.contains("memory, MiB peak RSS / private:")).unwrap_or_else(|| panic!("{t}"));
    for p in ["decoder-0 ", "miner-0 ", "feature-cache ", "trainer "] {
        assert!(mem.contains(p), "{p}: {mem}");
    }
    assert!(mem.contains("shared memory") && t.contains("start-up: first step "), "{t}");
    let logs = fx.logs(&run);
    assert_eq!(digests(&logs).len(), 60);
    let metrics = std::fs::read_to_string(logs.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().expect("metrics written")).unwrap();
    for key in ["tuples_per_s", "input_stall", "cache_version", "cpu_percent", "shm_mib", "restarts"] {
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
    let (t, logs, clean, _) = clean_and_killed(&fx, &spec, &spec, "kill", &[(20, "miner", 1), (80, "decoder", 0)]);
    assert!(t.contains("miner-1 died") && t.contains("decoder-0 died"), "{t}");
    assert!(t.contains("restarts: data plane 2"), "{t}");
    assert_eq!(digests(&logs), digests(&clean), "the same steps, each once, in order");
}

#[test]
fn a_rebuild_that_deletes_the_executable_mid_run_does_not_stop_a_restart() {
    let _g = shared();
    let fx = Fixture::new();
    // The launch runs from a copy, which is then deleted as `cargo build` replaces a binary:
    // the launcher must still start the killed miner again, with the code it started with.
    let bin = fx.tmp.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    let exe = bin.join("quarry");
    std::fs::copy(env!("CARGO_BIN_EXE_quarry"), &exe).unwrap();
    let spec = fx.spec("rebuilt", 150, 25, "use_cache = false\n");
    let run = unique("rebuilt");
    let mut c = Command::new(&exe);
    c.env("RUST_LOG", "warn").arg("launch").arg(&spec);
    c.args(["--run-id", &run, "--no-progress", "--log-dir"]).arg(fx.logs(&run));
    let mut child = c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&fx.logs(&run), &mut child, 20);
    std::fs::remove_file(&exe).unwrap();
    kill9(&run, "miner", 0);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("miner-0 died") && t.contains("restarts: data plane 1"), "{t}");
    assert_eq!(digests(&fx.logs(&run)).len(), 150, "every step arrived: {t}");
}

/// Runs `clean` uninterrupted, then `spec` with `kill -9` of each (role, worker) once the
/// metrics reach its step: the killed run's output, its logs, the clean run's logs, its run id.
fn clean_and_killed(
    fx: &Fixture,
    clean: &Path,
    spec: &Path,
    name: &str,
    kills: &[(u64, &str, usize)],
) -> (String, PathBuf, PathBuf, String) {
    let clean_run = unique(&format!("{name}-clean"));
    let o = output(fx.launch(clean, &clean_run));
    assert!(o.status.success(), "{}", text(&o));
    let run = unique(name);
    let logs = fx.logs(&run);
    let mut child = fx.launch(spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    for &(step, role, worker) in kills {
        wait_for_step(&logs, &mut child, step);
        kill9(&run, role, worker);
    }
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    (t, logs, fx.logs(&clean_run), run)
}

/// A rank's step log (`steps.jsonl` or `steps-<r>.jsonl`): step → digest.
fn rank_steps(logs: &Path, file: &str) -> Vec<(u64, String)> {
    let t = std::fs::read_to_string(logs.join(file)).expect("the rank wrote its step log");
    t.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["digest"].as_str().unwrap().to_string())
        })
        .collect()
}

#[test]
fn data_parallel_ranks_share_the_steps_once_each_even_after_a_killed_decoder() {
    let _g = shared();
    let fx = Fixture::new();
    // 3 decoders for 2 ranks: every decoder feeds both ranks.
    let spec = |name: &str, ranks: usize| {
        let p = fx.spec_with(
            name,
            120,
            "use_cache = false\n",
            &format!("kind = \"null\"\nstep_ms = 20\nranks = {ranks}\n"),
        );
        let t = std::fs::read_to_string(&p).unwrap().replace("[decoders]\ncount = 2", "[decoders]\ncount = 3");
        std::fs::write(&p, t).unwrap();
        p
    };
    let (one, two) = (spec("one", 1), spec("two", 2));
    let (t, logs, clean, run) = clean_and_killed(&fx, &one, &two, "ranks", &[(40, "decoder", 1)]);
    assert!(t.contains(": 120 steps") && t.contains("decoder-1 died"), "{t}");
    assert!(t.contains("ranks: rank 0") && t.contains("rank 1"), "{t}");
    let (r0, r1) = (rank_steps(&logs, "steps.jsonl"), rank_steps(&logs, "steps-1.jsonl"));
    assert!(r0.iter().all(|(s, _)| s % 2 == 0) && r1.iter().all(|(s, _)| s % 2 == 1), "rank r trains s mod 2 = r");
    let mut both: Vec<(u64, String)> = r0.into_iter().chain(r1).collect();
    both.sort();
    let steps: Vec<u64> = both.iter().map(|(s, _)| *s).collect();
    assert_eq!(steps, (0..120).collect::<Vec<_>>(), "every step once between the ranks");
    let digests: Vec<String> = both.into_iter().map(|(_, d)| d).collect();
    assert_eq!(digests, self::digests(&clean), "the same tuple stream as one rank's");
    assert!(!quarry_ipc::run_dir(&run).exists());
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
fn a_planted_run_directory_is_refused_and_nothing_it_points_to_is_deleted() {
    let _g = shared();
    let fx = Fixture::new();
    let spec = fx.spec("planted", 20, 0, "");
    // A symlink where the run's directory goes, pointing at someone's files.
    let run = unique("planted");
    let victim = fx.tmp.path().join("victim");
    std::fs::create_dir_all(&victim).unwrap();
    std::fs::write(victim.join("precious.txt"), "keep me").unwrap();
    let dir = quarry_ipc::run_dir(&run);
    std::os::unix::fs::symlink(&victim, &dir).unwrap();
    let o = output(fx.launch(&spec, &run));
    let t = text(&o);
    std::fs::remove_file(&dir).unwrap();
    assert!(!o.status.success() && t.contains("symlink"), "{t}");
    assert_eq!(std::fs::read_to_string(victim.join("precious.txt")).unwrap(), "keep me", "{t}");
    // A directory of another user (root can plant one for any uid).
    // SAFETY: geteuid cannot fail and has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let run = unique("foreign");
        let dir = quarry_ipc::run_dir(&run);
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("theirs.txt"), "not yours").unwrap();
        std::os::unix::fs::chown(&dir, Some(54_321), None).unwrap();
        let o = output(fx.launch(&spec, &run));
        let t = text(&o);
        let kept = dir.join("theirs.txt").is_file();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(!o.status.success() && t.contains("belongs to uid 54321"), "{t}");
        assert!(kept, "a foreign directory's files were deleted: {t}");
    }
}

/// Imports a CSV store of `traversals` traversals of `places` places `spacing` metres apart
/// along easting (each traversal 2 m beside the last), 64 × 48 pictures, into `tmp`/`name`.
fn csv_store(tmp: &Path, name: &str, traversals: u32, places: u32, spacing: f64) -> PathBuf {
    let images = tmp.join(format!("{name}-img"));
    std::fs::create_dir_all(&images).unwrap();
    let mut csv = String::from("name,easting,northing,yaw,timestamp,sequence,condition\n");
    for seq in 0..traversals {
        for k in 0..places {
            let file = format!("{seq}-{k}.png");
            let img = image::RgbImage::from_fn(64, 48, |x, y| {
                image::Rgb([(x * 4 + k * 37) as u8, (y * 5 + k * 11) as u8, (40 * seq + (x ^ y) * (k % 7)) as u8])
            });
            img.save(images.join(&file)).unwrap();
            csv += &format!("{file},{},{},0,{},s{seq},c{seq}\n", spacing * k as f64, 2 * seq, 1_000_000 * k + seq);
        }
    }
    let list = tmp.join(format!("{name}.csv"));
    std::fs::write(&list, csv).unwrap();
    let store = tmp.join(name);
    let o = quarry()
        .args(["store", "import", "csv"])
        .arg(&list)
        .arg("--images")
        .arg(&images)
        .arg("--out")
        .arg(&store)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    store
}

#[test]
fn a_store_too_small_for_its_negatives_is_refused_before_any_process_starts() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    // Places 1 m apart over 60 m: anchors and positives, but no room for negatives beyond
    // r2 = 40 m, which no restart can change (every anchor would be skipped, the trainer starved).
    let store = csv_store(tmp.path(), "dense", 2, 60, 1.0);
    let spec = tmp.path().join("dense.toml");
    std::fs::write(
        &spec,
        format!(
            "[run]\nstore = \"{}\"\nsteps = 10\n\n[mining]\nnegatives = 2\nhard_negatives = 1\nr2 = 40.0\n\n[trainer]\nkind = \"null\"\n",
            store.display()
        ),
    )
    .unwrap();
    let run = unique("dense");
    let mut c = quarry();
    c.arg("launch").arg(&spec).args(["--run-id", &run, "--no-progress", "--log-dir"]).arg(tmp.path().join("logs"));
    let o = output(c);
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(
        t.contains("no anchor has room for 2 negatives beyond r2 = 40 m")
            && t.contains("lower [mining] negatives or r2"),
        "{t}"
    );
    assert!(!t.contains("miner-0") && !t.contains("the trainer failed"), "no process started: {t}");
}

#[test]
fn a_store_of_places_100_m_apart_trains_and_one_that_cannot_is_refused_before_it_starts() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    // Nordland-like: two traversals of 60 places 100 m apart, the only positive of an anchor
    // its own place in the other traversal (copied into every positive slot).
    let store = csv_store(tmp.path(), "sparse", 2, 60, 100.0);
    let spec = tmp.path().join("sparse.toml");
    let body = |trainer: &str, extra: &str| {
        format!(
            "[run]\nstore = \"{}\"\nsteps = 24\ntuples_per_step = 2\n\n[mining]\npositives = 4\nhard_positives = 2\nnegatives = 4\nhard_negatives = 2\n{extra}\n\
             [cache]\ndim = 16\n\n[trainer]\n{trainer}",
            store.display()
        )
    };
    let torch = format!("{TORCH_SMALL}loss = \"volume\"\nvolume_form = \"log\"\n");
    std::fs::write(&spec, body(&torch, "")).unwrap();
    let run = unique("sparse");
    let logs = tmp.path().join("logs");
    let mut c = quarry();
    c.arg("launch").arg(&spec).args(["--run-id", &run, "--no-progress", "--log-dir"]).arg(&logs);
    let o = output(c);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("100.0 m apart (median)") && t.contains("100% with a positive within r1 = 10 m"), "{t}");
    assert!(t.contains(": 24 steps"), "{t}");
    // The volume loss stays a few units from zero with one true positive per anchor (without
    // distinct positives its log ran to −160 within 2,000 steps on Nordland).
    let losses: Vec<f64> = metrics(&logs).iter().filter_map(|m| m["loss"].as_f64()).collect();
    assert!(!losses.is_empty() && losses.iter().all(|l| l.is_finite() && l.abs() < 20.0), "{losses:?}");
    // r1 below the 2 m between the traversals: no anchor has a positive; refused at once.
    std::fs::write(&spec, body("kind = \"null\"\n", "r1 = 1.0\nr2 = 30.0\n")).unwrap();
    let mut c = quarry();
    c.arg("launch").arg(&spec).args(["--run-id", &unique("sparse-r1"), "--no-progress", "--log-dir"]).arg(&logs);
    let o = output(c);
    let t = text(&o);
    assert!(!o.status.success() && t.contains("no anchor has a positive") && t.contains("raise [mining] r1"), "{t}");
    assert!(!t.contains("miner-0") && !t.contains("the trainer failed"), "no process started: {t}");
}

#[test]
fn a_heartbeat_of_another_layout_is_refused_and_the_run_goes_on() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("foreignbeat");
    let spec = fx.spec("foreignbeat", 300, 5, "");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 20);
    // A process of another build on the run's control service (it once ended the launch).
    let node = quarry_ipc::node("foreign-build").unwrap();
    let tx = quarry_ipc::Sender::<quarry_proto::Control>::open(
        &node,
        &quarry_proto::control_service(&run),
        quarry_ipc::control_qos(),
    )
    .unwrap();
    let mut c = quarry_proto::Control::heartbeat(quarry_proto::process::TRAINER, 0);
    c.layout_version = quarry_proto::LAYOUT_VERSION + 1;
    c.step = 1 << 40;
    for _ in 0..5 {
        tx.publish(c).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("heartbeat refused") && t.contains(&format!("pid {}", std::process::id())), "{t}");
    assert_eq!(metrics_step(&logs), 300, "the run's position is its trainer's, not the foreign heartbeat's: {t}");
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_no_shared_memory() {
    let _g = exclusive();
    let fx = Fixture::new();
    let run = unique("ctrlc");
    let spec = fx.spec("ctrlc", 100_000, 20, "");
    let before = shm_before();
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let logs = fx.logs(&run);
    wait_for_step(&logs, &mut child, 5);
    assert!(shm_files().len() > before.len(), "a running launch holds shared memory");
    // SAFETY: plain kill(2) of our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(t.contains("interrupted"), "{t}");
    assert_eq!(o.status.code(), Some(130), "Ctrl-C ends with 128 + SIGINT: {t}");
    let left: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(left.is_empty(), "shared memory left after Ctrl-C: {left:?}");
    assert!(!quarry_ipc::run_dir(&run).exists());
    for role in ["miner", "decoder"] {
        assert!(pids_of(&run, role, 0).is_empty(), "a {role} survived Ctrl-C");
    }
}

#[test]
fn a_run_stopped_and_continued_as_by_ctrl_z_and_fg_trains_on_to_its_end() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("tstp");
    let spec = fx.spec("tstp", 200, 20, "");
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let logs = fx.logs(&run);
    wait_for_step(&logs, &mut child, 5);
    // Ctrl-Z and `fg` (or `kill -STOP` and `kill -CONT`): every process of the run stopped and
    // continued. The waits the stop cuts short (EINTR) are no request to stop.
    let mut pids = vec![child.id() as i32];
    for role in ["miner", "decoder", "feature-cache", "null-trainer"] {
        for w in 0..2 {
            pids.extend(pids_of(&run, role, w));
        }
    }
    assert!(pids.len() >= 6, "launcher, 2 miners, 2 decoders, cache, trainer: {pids:?}");
    for sig in [libc::SIGSTOP, libc::SIGCONT] {
        for &p in &pids {
            // SAFETY: kill(2) of processes of the run this test started.
            unsafe { libc::kill(p, sig) };
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success() && !t.contains("interrupted"), "{t}");
    assert!(t.contains("restarts: data plane 0, feature cache 0"), "{t}");
    assert_eq!(digests(&logs).len(), 200, "every step trained: {t}");
}

#[test]
fn a_launcher_killed_outright_takes_its_run_with_it_and_the_next_start_is_clean() {
    let _g = exclusive();
    let fx = Fixture::new();
    let run = unique("stale");
    let spec = fx.spec("stale", 100_000, 20, "");
    let before = shm_before();
    let mut child = fx.launch(&spec, &run).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    wait_for_step(&fx.logs(&run), &mut child, 5);
    assert!(!pids_of(&run, "decoder", 0).is_empty(), "the run is up");
    // SAFETY: kill(2) of the launcher this test started; its children are left to themselves.
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    let left = wait_until_gone(&run, Duration::from_secs(2));
    assert!(left.is_empty(), "processes of the run outlived their launcher by 2 s: {left:?}");
    assert!(quarry_ipc::run_dir(&run).exists(), "a killed launcher leaves its directory");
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
fn a_second_launcher_is_refused_while_the_runs_processes_live() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("locked");
    let spec = fx.spec("locked", 100_000, 20, "use_cache = false\n");
    let mut child = fx.launch(&spec, &run).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    wait_for_step(&fx.logs(&run), &mut child, 3);
    // The launcher is stopped (not dead): its children live on and hold the run's lock.
    // SAFETY: kill(2) of the launcher this test started.
    unsafe { libc::kill(child.id() as i32, libc::SIGSTOP) };
    let o = output(fx.launch(&fx.spec("locked2", 5, 0, ""), &run));
    let t = text(&o);
    assert!(!o.status.success() && t.contains("already running"), "{t}");
    assert!(!t.contains("removing shared memory"), "nothing of a live run is cleaned: {t}");
    assert!(!pids_of(&run, "miner", 0).is_empty(), "the refused launch left the live run alone");
    // SAFETY: as above.
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    assert!(wait_until_gone(&run, Duration::from_secs(2)).is_empty());
    // A killed launcher leaves its directory for the next start with the id to clean: this
    // test's own next start does, so a test run leaves nothing in /dev/shm.
    let o = output(fx.launch(&fx.spec("locked3", 2, 0, ""), &run));
    assert!(o.status.success(), "{}", text(&o));
    assert!(!quarry_ipc::run_dir(&run).exists(), "the run's directory is gone after its clean start and end");
}

#[test]
fn a_slow_trainer_holds_the_producers_back_without_killing_them() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("slow");
    // Two 40 s steps: miners and decoders wait on full queues far longer than the hang limit,
    // and must keep beating (and be left alone) all the while. The limit is 25 s, still well
    // below a step: a full suite on 2 cores, with both chaos tests running beside this one,
    // twice saw the cache's heartbeats pause (5 s, then 15 s: the cache killed); alone it passes.
    let spec = fx.spec_with("slow", 2, "use_cache = false\n", "kind = \"null\"\nstep_ms = 40000\ntimeout_s = 120\n");
    supervise(&spec, "hang_s = 25");
    let o = output(fx.launch(&spec, &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("restarts: data plane 0, feature cache 0") && !t.contains("hung"), "{t}");
    assert_eq!(digests(&fx.logs(&run)).len(), 2);
}

/// Adds `line` to the `[supervise]` table of the spec at `spec` (the table ends the file).
fn supervise(spec: &Path, line: &str) {
    let text = std::fs::read_to_string(spec).unwrap();
    assert!(text.contains("[supervise]"), "{text}");
    std::fs::write(spec, format!("{text}{line}\n")).unwrap();
}

fn stop_signal(pid: i32) {
    // SAFETY: kill(2) of a process of a run this test started.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
}

#[test]
fn a_stopped_trainer_is_found_hung_and_the_run_ends_saying_so() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("trainerhang");
    // 2.5 s steps: the null trainer beats through each (a step longer than hang_s is work,
    // not a hang), and is only found hung once it is stopped.
    let spec = fx.spec_with("trainerhang", 100_000, "use_cache = false\n", "kind = \"null\"\nstep_ms = 2500\n");
    supervise(&spec, "hang_s = 2");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 3);
    let trainer = pids_of(&run, "null-trainer", 0);
    assert_eq!(trainer.len(), 1);
    stop_signal(trainer[0]);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(t.contains(&format!("trainer (pid {}) sent no heartbeat", trainer[0])) && t.contains("hung"), "{t}");
    assert!(!t.contains("miner-0 (pid") && !t.contains("decoder-0 (pid"), "the data plane waits, not hung: {t}");
    assert!(wait_until_gone(&run, Duration::from_secs(2)).is_empty());
}

#[test]
fn a_hung_decoder_is_outwaited_by_the_trainer_with_the_default_timeouts() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("defaulthang");
    // Default [supervise] hang_s (60 s) and [trainer] timeout_s: the trainer once gave up at
    // the very moment the launcher restarted the decoder, and the run ended.
    let spec = fx.spec("defaulthang", 200, 5, "use_cache = false\n");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 20);
    let decoder = pids_of(&run, "decoder", 0);
    assert_eq!(decoder.len(), 1);
    stop_signal(decoder[0]);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("decoder-0 (pid") && t.contains("hung") && t.contains("restarts: data plane 1"), "{t}");
    assert_eq!(metrics_step(&logs), 200);
}

#[test]
fn hung_decoder_and_cache_are_killed_and_restarted_and_every_step_arrives_once() {
    let _g = shared();
    let fx = Fixture::new();
    let spec = fx.spec("hang", 150, 25, "use_cache = false\n");
    supervise(&spec, "hang_s = 2");
    let clean = unique("hang-clean");
    let o = output(fx.launch(&spec, &clean));
    assert!(o.status.success(), "{}", text(&o));
    let run = unique("hang");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 20);
    let decoder = pids_of(&run, "decoder", 1);
    assert_eq!(decoder.len(), 1);
    stop_signal(decoder[0]);
    wait_for_step(&logs, &mut child, 80);
    let cache = pids_of(&run, "feature-cache", 0);
    assert_eq!(cache.len(), 1);
    stop_signal(cache[0]);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("decoder-1 (pid") && t.contains("feature-cache (pid") && t.contains("hung"), "{t}");
    assert!(t.contains("restarts: data plane 1, feature cache 1"), "{t}");
    assert_eq!(digests(&logs), digests(&fx.logs(&clean)), "the same steps, each once, in order");
}

#[test]
fn a_torch_launch_trains_checkpoints_resumes_and_evaluates() {
    let _g = shared();
    let fx = Fixture::new();
    let torch = "kind = \"torch\"\narch = \"small\"\nlr = 1e-4\ncheckpoint_every = 3\nrefresh_per_step = 4\ndiagnostics_every = 2\n";
    // At a size of its own (the store's is 240 x 180): the checkpoints record it.
    let spec_for = |steps: u64| {
        let p = fx.spec_with(&format!("torch-{steps}"), steps, "", torch);
        let t = std::fs::read_to_string(&p).unwrap().replace("prefetch = 2\n", "prefetch = 2\nsize = [96, 72]\n");
        std::fs::write(&p, t).unwrap();
        p
    };
    let input_size = |ckpt: PathBuf| -> serde_json::Value {
        let s = std::fs::read_to_string(ckpt.join("state.json")).unwrap();
        serde_json::from_str::<serde_json::Value>(&s).unwrap()["input_size"].clone()
    };
    let run = unique("torch");
    let o = output(fx.launch(&spec_for(6), &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let logs = fx.logs(&run);
    let trainer = std::fs::read_to_string(logs.join("trainer.log")).unwrap();
    assert!(trainer.contains("steps 0..6"), "{trainer}");
    let ckpts = logs.join("checkpoints");
    assert_eq!(std::fs::read_to_string(ckpts.join("latest")).unwrap().trim(), "step-00000006");
    assert_eq!(input_size(ckpts.join("step-00000006")), serde_json::json!([96, 72]));
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(
        cache.contains("rows written") && !cache.contains(" 0 rows written"),
        "embeddings reached the cache: {cache}"
    );
    the_tensorboard_scalars_match_the_metrics(&logs);
    // The per-condition diagnostics: a record every 2 steps, each anchor's figures finite, and
    // the same losses in TensorBoard.
    let diag: Vec<serde_json::Value> = std::fs::read_to_string(logs.join("conditions/conditions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(diag.iter().map(|r| r["step"].as_u64().unwrap()).collect::<Vec<_>>(), [2, 4, 6]);
    let anchors = diag[0]["anchors"].as_object().unwrap();
    assert_eq!(anchors.values().map(|a| a["tuples"].as_u64().unwrap()).sum::<u64>(), 4, "2 tuples a step");
    for a in anchors.values() {
        assert!(a["loss"].as_f64().unwrap().is_finite() && a["d_an"].as_f64().unwrap() > 0.0, "{a}");
    }
    let tb = tensorboard_scalars(&logs.join("conditions"));
    let (name, a) = anchors.iter().next().unwrap();
    let got = &tb[&format!("condition/{name}/loss")];
    assert!((got[0].1 - a["loss"].as_f64().unwrap()).abs() < 1e-4 && got[0].0 == 2, "{got:?} vs {a}");
    // Resume: the same run id and log directory, more steps.
    let mut c = fx.launch(&spec_for(9), &run);
    c.arg("--resume");
    let o = output(c);
    assert!(o.status.success(), "{}", text(&o));
    let trainer = std::fs::read_to_string(logs.join("trainer.log")).unwrap();
    assert!(trainer.contains("steps 6..9"), "the resumed trainer continues at step 6: {trainer}");
    assert_eq!(input_size(ckpts.join("step-00000009")), serde_json::json!([96, 72]));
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
    let png = image::open(out_dir.join("eval.png")).unwrap().to_rgb8();
    let ink = png.pixels().filter(|p| p.0 != [255, 255, 255]).count() as f64 / png.len() as f64 * 3.0;
    assert!(
        png.width() >= 800 && (0.03..0.5).contains(&ink),
        "{}x{}, {:.1}% ink",
        png.width(),
        png.height(),
        100.0 * ink
    );
    // TensorBoard reads the table's numbers, at the checkpoint's step for the trained row.
    let eval = tensorboard_scalars(&out_dir);
    let mean10 = |row: &str| {
        json["means"].as_array().unwrap().iter().find(|m| m["name"] == row).unwrap()["mean"][1].as_f64().unwrap()
    };
    for (row, step) in [("raw pixels", 0), ("untrained small", 0), ("trained small", 9)] {
        let got = &eval[&format!("eval/{row}/mean within 10 m")];
        assert_eq!(got.len(), 1, "{row}: {got:?}");
        assert_eq!(got[0].0, step, "{row}");
        assert!((got[0].1 - 100.0 * mean10(row)).abs() < 1e-3, "{row}: {got:?} vs {}", mean10(row));
    }
    // A fresh launch into the same checkpoints refuses; with --force it starts afresh, and its
    // own checkpoints (lower step numbers than the earlier run's) are the ones kept.
    let o = output(fx.launch(&spec_for(4), &run));
    assert!(!o.status.success() && text(&o).contains("already holds checkpoints"), "{}", text(&o));
    assert!(ckpts.join("step-00000009").is_dir(), "nothing was touched");
    let mut c = fx.launch(&spec_for(4), &run);
    c.arg("--force");
    let o = output(c);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(ckpts.join("latest")).unwrap().trim(), "step-00000004");
    assert!(ckpts.join("step-00000004").is_dir() && !ckpts.join("step-00000009").exists());
}

/// The venv's python (made by `.ci/setup`), which has TensorBoard.
fn python() -> PathBuf {
    common::python()
}

/// Every scalar TensorBoard's own reader finds in `dir`: tag -> (step, value).
fn tensorboard_scalars(dir: &Path) -> std::collections::BTreeMap<String, Vec<(u64, f64)>> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/py/tensorboard_scalars.py");
    let o = Command::new(python()).arg(script).arg(dir).output().expect("python runs");
    assert!(o.status.success(), "reading {}: {}", dir.display(), String::from_utf8_lossy(&o.stderr));
    let v: std::collections::BTreeMap<String, Vec<(u64, f64)>> = serde_json::from_slice(&o.stdout).unwrap();
    v
}

/// Each metrics field TensorBoard gets is read back with the same steps and values, in order.
fn the_tensorboard_scalars_match_the_metrics(logs: &Path) {
    let records = metrics(logs);
    let tb = tensorboard_scalars(logs);
    for &(field, tag) in quarry_tensorboard::METRICS_TAGS {
        let want: Vec<(u64, f32)> =
            records.iter().filter_map(|r| Some((r["step"].as_u64()?, r[field].as_f64()? as f32))).collect();
        let got: Vec<(u64, f32)> = tb.get(tag).map_or(vec![], |v| v.iter().map(|&(s, x)| (s, x as f32)).collect());
        assert_eq!(got, want, "{tag} (metrics field {field})");
    }
    for tag in
        ["train/loss", "train/lr", "pipeline/tuples_per_s", "pipeline/input_stall", "cache/rows", "cache/age_max_steps"]
    {
        assert!(tb.get(tag).is_some_and(|v| !v.is_empty()), "{tag} missing: {:?}", tb.keys());
    }
}

/// Every metrics record of a run so far.
fn metrics(logs: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(logs.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

const TORCH_SMALL: &str =
    "kind = \"torch\"\narch = \"small\"\nlr = 1e-4\ncheckpoint_every = 1000\nrefresh_per_step = 0\nweights_every = 5\n";

#[test]
fn a_killed_cache_restarts_with_its_rows() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("cachekill");
    let spec = fx.spec_cache("cachekill", 400, "", "snapshot_s = 1\n", "kind = \"null\"\nstep_ms = 20\n");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 120);
    let before = metrics(&logs).last().unwrap()["cache_rows"].as_u64().unwrap();
    assert!(before > 0, "rows before the kill");
    kill9(&run, "feature-cache", 0);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("restarts: data plane 0, feature cache 1"), "{t}");
    let log = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    let starts: Vec<u64> = log
        .lines()
        .filter(|l| l.contains("feature cache ready"))
        .filter_map(|l| l.split("present=").nth(1)?.split_whitespace().next()?.parse().ok())
        .collect();
    assert_eq!(starts.len(), 2, "started twice: {log}");
    assert!(starts[1] >= before, "the restarted cache kept its rows: {} < {before}: {log}", starts[1]);
}

#[test]
fn refreshers_keep_the_whole_cache_fresh_and_a_killed_one_is_restarted() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("refresh");
    let spec = fx.spec_cache(
        "refresh",
        400,
        "",
        "policy = \"whole\"\nmax_age_steps = 60\n\n[refreshers]\ncount = 1\n",
        TORCH_SMALL,
    );
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 150);
    let m = metrics(&logs);
    let rows = m.last().unwrap()["cache_rows"].as_u64().unwrap();
    assert!(m.iter().any(|r| r["refresh_rows_per_s"].as_f64().unwrap_or(0.0) > 0.0), "refreshers delivered rows");
    kill9(&run, "refresher", 0);
    let killed_at = metrics(&logs).len();
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("refresher-0 died") && t.contains("restarting it"), "{t}");
    // After the restart the refreshers deliver again and rows come back within the bound.
    let after = &metrics(&logs)[killed_at..];
    assert!(after.iter().any(|r| r["refresh_rows_per_s"].as_f64().unwrap_or(0.0) > 0.0), "refreshing resumed");
    let fresh = after.last().unwrap()["cache_fresh_rows"].as_u64().unwrap();
    assert!(rows > 100 && fresh * 10 >= rows * 9, "the bound recovered: {fresh} of {rows} rows within it");
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(cache.lines().last().is_some_and(|l| l.contains("by refreshers")), "{cache}");
}

/// A step log's (step, the stamp of its oldest hard row, the miners' bound on its step).
fn trained_rows(logs: &Path) -> Vec<(u64, Option<u64>, Option<u64>)> {
    let t = std::fs::read_to_string(logs.join("steps.jsonl")).expect("the trainer wrote its step log");
    t.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["oldest_row_step"].as_u64(), v["train_step_bound"].as_u64())
        })
        .collect()
}

/// Every trained step's oldest hard row lies within `max_age` of the step that trained it, and
/// no step came later than its miners promised; returns the steps trained on hard rows.
fn assert_trained_within(logs: &Path, max_age: u64) -> Vec<u64> {
    let rows = trained_rows(logs);
    let mut hard = Vec::new();
    for &(step, oldest, bound) in &rows {
        let bound = bound.unwrap_or_else(|| panic!("step {step} carries no bound on its trained step"));
        assert!(step <= bound, "step {step} trained after its miners' bound {bound}");
        if let Some(o) = oldest {
            assert!(
                step - o <= max_age,
                "step {step} trained on a row of step {o}: {} steps old > {max_age}",
                step - o
            );
            hard.push(step);
        }
    }
    hard
}

#[test]
fn the_staleness_bound_holds_at_the_trained_step_and_a_future_stamp_is_refused() {
    let _g = shared();
    let fx = Fixture::new();
    // A tight bound, miners held to 16 steps ahead: hard rows are found, each within the bound
    // of the step that trains it (read from the batches the trainer received).
    let run = unique("clock");
    let spec = fx.spec_cache(
        "clock",
        900,
        "",
        "max_age_steps = 80
",
        "kind = \"null\"\nstep_ms = 5\n",
    );
    let body = std::fs::read_to_string(&spec).unwrap();
    std::fs::write(&spec, body.replace("[miners]\ncount = 2\n", "[miners]\ncount = 2\nmax_lead_steps = 16\n")).unwrap();
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 300);
    // A far-future stamp, as a buggy client could send one: refused, and hard mining goes on
    // (it used to make every row stale for the rest of the run).
    let node = quarry_ipc::node("future-stamp").unwrap();
    let tx = quarry_ipc::SliceSender::<quarry_proto::FeatureUpdateHeader>::open_slice(
        &node,
        &quarry_proto::features_service(&run),
        quarry_ipc::features_qos(),
        16 * 2,
    )
    .unwrap();
    let mut h = quarry_proto::FeatureUpdateHeader { n_rows: 1, dim: 16, step: 1 << 40, ..Default::default() };
    h.ids[0] = 0;
    let at = metrics_step(&logs);
    tx.send_with(16 * 2, |hd, px| {
        *hd = h;
        px.fill(0);
    })
    .unwrap();
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let hard = assert_trained_within(&logs, 80);
    assert!(hard.len() >= 90, "hard rows found in {} of 900 steps", hard.len());
    assert!(
        hard.iter().filter(|&&s| s > at + 100).count() >= 30,
        "hard mining went on after the stamp of step 2^40 (sent at step {at}): {hard:?}"
    );
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(cache.contains("1 of them stamped ahead of the trainer's clock"), "{cache}");
    assert!(t.contains("at most 16 steps ahead of the trainer"), "the lead is shown: {t}");
    // Miners allowed far ahead: the bound still holds where the rows are trained.
    let run = unique("clockfar");
    let body = std::fs::read_to_string(&spec).unwrap();
    std::fs::write(&spec, body.replace("max_lead_steps = 16", "max_lead_steps = 100000")).unwrap();
    let o = output(fx.launch(&spec, &run));
    assert!(o.status.success(), "{}", text(&o));
    assert_trained_within(&fx.logs(&run), 80);
}

#[test]
fn a_resumed_run_drops_the_rows_its_discarded_trajectory_stamped() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("resumerows");
    let trainer = TORCH_SMALL.replace("checkpoint_every = 1000", "checkpoint_every = 50");
    let spec = fx.spec_cache("resumerows", 200, "", "snapshot_s = 0.5\n", &trainer);
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let ckpts = logs.join("checkpoints");
    let snapshot = logs.join("features.snapshot");
    // The launcher dies (kill -9) once the snapshot holds rows of steps after the checkpoint of
    // step 50: the steps it trained since are a trajectory the resume discards.
    let t = Instant::now();
    let after = |ckpt: u64| {
        let mut after = 0;
        quarry_features::read_snapshot(&snapshot, None, |_, step, _| {
            after += usize::from(step > ckpt as i64);
            Ok(())
        })
        .ok()?;
        Some(after)
    };
    loop {
        assert!(
            child.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(240),
            "no checkpoint and rows after it"
        );
        if ckpts.join("latest").is_file() && after(50).is_some_and(|n| n > 0) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // Its processes die with it; the cache may write a last snapshot on the way out.
    let t = Instant::now();
    while !pids_of(&run, "feature-cache", 0).is_empty() || !pids_of(&run, "trainer", 0).is_empty() {
        assert!(t.elapsed() < Duration::from_secs(30), "the run's processes outlived their launcher");
        std::thread::sleep(Duration::from_millis(20));
    }
    let latest = std::fs::read_to_string(ckpts.join("latest")).unwrap();
    let ckpt: u64 = latest.trim().trim_start_matches("step-").parse().unwrap();
    let discarded = after(ckpt).unwrap();
    assert!(discarded > 0, "the snapshot holds rows stamped after step {ckpt}");
    // The processes die with their launcher; the resume waits for the run to be free.
    let t = Instant::now();
    let o = loop {
        let mut c = fx.launch(&spec, &run);
        c.arg("--resume");
        let o = output(c);
        if o.status.success() || !text(&o).contains("already running") || t.elapsed() > Duration::from_secs(30) {
            break o;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(o.status.success(), "{}", text(&o));
    let cache = std::fs::read_to_string(logs.join("feature-cache.log")).unwrap();
    assert!(
        cache.contains(&format!("({discarded} dropped: stamped after the start)")),
        "the resumed cache dropped the {discarded} rows stamped after step {ckpt}: {cache}"
    );
}

#[test]
fn the_paper_policy_trains_each_window_on_rows_no_older_than_paper_refresh_steps() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("paper");
    // Miners allowed far ahead of the trainer, weights published rarely: neither may make the
    // rows a window's steps train on older than the bound.
    let spec = fx.spec_cache(
        "paper",
        400,
        "",
        "policy = \"paper\"\n\n[refreshers]\ncount = 1\n",
        &TORCH_SMALL.replace("weights_every = 5", "weights_every = 1000"),
    );
    let body = std::fs::read_to_string(&spec).unwrap();
    std::fs::write(&spec, body.replace("[miners]\ncount = 2\n", "[miners]\ncount = 2\nmax_lead_steps = 2000\n"))
        .unwrap();
    let o = output(fx.launch(&spec, &run));
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let m = metrics(&fx.logs(&run));
    let last = m.last().unwrap();
    // 400 steps of 2 tuples: anchors of at least three windows of 250.
    assert!(last["paper_windows"].as_u64().unwrap() >= 3, "{last}");
    assert!(last["hard_fallback"].as_f64().unwrap() < 0.5, "hard examples came from the windows: {last}");
    // The age of the rows the trainer trained on, at the steps that trained them (from the
    // tuples it received): at most paper_refresh_steps (125) on every line of the run.
    let ages: Vec<f64> = m.iter().filter_map(|l| l["trained_row_age_max"].as_f64()).filter(|&a| a >= 0.0).collect();
    assert!(!ages.is_empty(), "no trained row ages: {last}");
    assert!(ages.iter().all(|&a| a <= 125.0), "trained-row ages {ages:?}");
    let cache = std::fs::read_to_string(fx.logs(&run).join("feature-cache.log")).unwrap();
    assert!(!cache.contains("older than paper_refresh_steps allows"), "{cache}");
}

#[test]
#[cfg_attr(quarry_not_root, ignore = "mounting a small tmpfs needs root")]
fn a_full_checkpoint_disk_keeps_the_previous_checkpoint_and_says_so() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("ckptfull");
    let disk = common::Tmpfs::mount(&fx.tmp.path().join("ckdisk"), "4m");
    let ckpts = disk.path().join("checkpoints");
    let trainer = format!(
        "kind = \"torch\"\narch = \"small\"\nlr = 1e-4\ncheckpoint_every = 3\nrefresh_per_step = 0\ncheckpoint_dir = \"{}\"\n",
        ckpts.display()
    );
    let spec = fx.spec_with("ckptfull", 4, "", &trainer);
    // Room for the checkpoint of step 3, not for a second one beside it.
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let t = Instant::now();
    while !ckpts.join("latest").is_file() {
        assert!(child.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(120), "no first checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    let filler = disk.fill(10_000);
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    let log = std::fs::read_to_string(fx.logs(&run).join("trainer.log")).unwrap();
    assert!(log.contains("final checkpoint at step 4 failed") && log.contains("stays loadable"), "{log}");
    assert!(log.contains("No space left") || log.contains("os error 28"), "{log}");
    assert_eq!(std::fs::read_to_string(ckpts.join("latest")).unwrap().trim(), "step-00000003");
    assert!(ckpts.join("step-00000003/state.json").is_file() && !ckpts.join("step-00000004.tmp").exists());
    drop(filler);
}

#[test]
#[cfg_attr(quarry_not_root, ignore = "mounting a small tmpfs needs root")]
fn a_full_shared_memory_directory_is_one_clear_error_not_a_restart_storm() {
    let _g = shared();
    let fx = Fixture::new();
    let run = unique("shmfull");
    let disk = common::Tmpfs::mount(&fx.tmp.path().join("shm"), "1m");
    // 4096-d rows of every train image: megabytes, more than the 1 MB directory holds.
    let spec = fx.spec("shmfull", 50, 0, "");
    let text_spec = std::fs::read_to_string(&spec).unwrap().replace("[cache]\ndim = 16\n", "[cache]\ndim = 4096\n");
    std::fs::write(&spec, text_spec).unwrap();
    let mut c = fx.launch(&spec, &run);
    c.env(quarry_ipc::SHM_DIR_VAR, disk.path());
    let o = output(c);
    let t = text(&o);
    assert!(!o.status.success(), "{t}");
    assert!(t.contains("feature-cache cannot run") && t.contains("full"), "{t}");
    assert!(!t.contains("died") && !t.contains("(restart "), "no restarts: {t}");
}

#[test]
fn chaos_random_kills_leave_every_step_once_no_shared_memory_and_no_orphans() {
    let _g = exclusive();
    let secs: u64 = std::env::var("QUARRY_SOAK_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(40);
    let fx = Fixture::new();
    let before = shm_before();
    // The stream without the cache is a pure function of the seed: the clean run (beside it)
    // says what every step must be.
    let steps = secs * 1000 / 15;
    let spec = fx.spec("chaos", steps, 10, "use_cache = false\n");
    supervise(&spec, "max_restarts = 1000\nrestart_window_s = 60");
    let (clean, run) = (unique("chaos-clean"), unique("chaos"));
    let cc = fx.launch(&spec, &clean).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 10);
    let mut rng = XorShift(0x5EED ^ secs);
    let mut kills = 0;
    while child.try_wait().unwrap().is_none() && metrics_step(&logs) + 200 < steps {
        std::thread::sleep(Duration::from_millis(1500 + rng.next() % 2000));
        let (role, worker) = [("miner", 0), ("miner", 1), ("decoder", 0), ("decoder", 1), ("feature-cache", 0)]
            [(rng.next() % 5) as usize];
        if let [pid] = pids_of(&run, role, worker)[..] {
            // SAFETY: kill(2) of a process of the run this test started.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            kills += 1;
        }
    }
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(kills >= 3, "the chaos killed {kills} processes");
    let oc = cc.wait_with_output().unwrap();
    assert!(oc.status.success(), "{}", text(&oc));
    let (got, want) = (digests(&logs), digests(&fx.logs(&clean)));
    let first = got.iter().zip(&want).position(|(a, b)| a != b);
    let warnings: String = ["decoder-0", "decoder-1", "miner-0", "miner-1", "null-trainer", "trainer"]
        .iter()
        .filter_map(|n| std::fs::read_to_string(logs.join(format!("{n}.log"))).ok().map(|t| (n, t)))
        .flat_map(|(n, t)| {
            t.lines()
                .filter(|l| l.contains("WARN") || l.contains("error"))
                .map(|l| format!("{n}: {l}\n"))
                .collect::<Vec<_>>()
        })
        .collect();
    if got != want {
        // Kept for a post-mortem: the step logs carry each step's batch and anchors.
        let keep = Path::new(env!("CARGO_TARGET_TMPDIR")).join("chaos-failed");
        let _ = std::fs::remove_dir_all(&keep);
        for (name, dir) in [("chaos", &logs), ("clean", &fx.logs(&clean))] {
            let to = keep.join(name);
            std::fs::create_dir_all(&to).unwrap();
            for e in std::fs::read_dir(dir).unwrap().flatten().filter(|e| e.path().is_file()) {
                let _ = std::fs::copy(e.path(), to.join(e.file_name()));
            }
        }
        eprintln!("chaos: logs kept in {}", keep.display());
    }
    assert!(
        got == want,
        "every step once, in order, after {kills} kills: {} vs {} steps, first difference at {first:?}\n{t}\n{warnings}",
        got.len(),
        want.len()
    );
    assert!(wait_until_gone(&run, Duration::from_secs(2)).is_empty(), "no orphan process");
    let left: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(left.is_empty(), "shared memory left: {left:?}");
    eprintln!("chaos: {kills} processes killed over {steps} steps");
}

#[test]
fn chaos_with_a_refresher_and_the_torch_trainer_keeps_training_in_order() {
    let _g = exclusive();
    let secs: u64 = std::env::var("QUARRY_SOAK_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(40) / 2;
    let fx = Fixture::new();
    let before = shm_before();
    // The torch trainer refuses a step out of order ("steps were skipped") and drops duplicates,
    // so a run that ends well trained every step once, in order; the time budget ends it.
    let trainer = format!("{TORCH_SMALL}max_minutes = {}\n", secs as f64 / 60.0);
    let cache = "policy = \"whole\"\nmax_age_steps = 200\n\n[refreshers]\ncount = 1\n";
    let spec = fx.spec_cache("chaos-torch", 1_000_000, "", cache, &trainer);
    supervise(&spec, "max_restarts = 1000\nrestart_window_s = 60");
    let run = unique("chaos-torch");
    let logs = fx.logs(&run);
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&logs, &mut child, 20);
    let t0 = Instant::now();
    let mut rng = XorShift(0x70C4 ^ secs);
    // Each role once first (so the refresher is always among them), then at random.
    let roles = [("refresher", 0), ("miner", 0), ("decoder", 0), ("feature-cache", 0)];
    let (mut kills, mut killed, mut refresher_killed_at) = (0usize, BTreeSet::new(), None);
    while child.try_wait().unwrap().is_none() && t0.elapsed() < Duration::from_secs(secs.saturating_sub(6)) {
        std::thread::sleep(Duration::from_millis(1500 + rng.next() % 2000));
        let (role, worker) = roles[if kills < roles.len() { kills } else { (rng.next() % 4) as usize }];
        if let [pid] = pids_of(&run, role, worker)[..] {
            // SAFETY: kill(2) of a process of the run this test started.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            kills += 1;
            killed.insert(role);
            if role == "refresher" && refresher_killed_at.is_none() {
                refresher_killed_at = Some(metrics(&logs).len());
            }
        }
    }
    let o = child.wait_with_output().unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(killed.contains("refresher") && kills >= 4, "the chaos killed {kills} processes ({killed:?})");
    assert!(t.contains("refresher-0 died"), "{t}");
    let trainer = std::fs::read_to_string(logs.join("trainer.log")).unwrap();
    let done = trainer.lines().find_map(|l| l.split("steps 0..").nth(1)).and_then(|r| r.split(',').next());
    let steps: u64 = done.and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(steps > 20, "the trainer went on training through {kills} kills: {trainer}");
    let after = metrics(&logs).split_off(refresher_killed_at.unwrap_or(0));
    assert!(
        after.iter().any(|r| r["refresh_rows_per_s"].as_f64().unwrap_or(0.0) > 0.0),
        "the restarted refresher delivered rows again"
    );
    assert!(wait_until_gone(&run, Duration::from_secs(2)).is_empty(), "no orphan process");
    let left: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(left.is_empty(), "shared memory left: {left:?}");
    eprintln!("chaos (torch, refresher): {kills} processes killed ({killed:?}), {steps} steps trained in order");
}

/// A tiny deterministic generator for the chaos schedule (xorshift).
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// Re-executed as user nobody beside a live run of root's: runs a channel of its own in its
/// own namespace, then tries root's namespace and every file of root's run. Prints one line per
/// attempt; exits 0 when its own channel worked and every attempt on root's run was refused
/// with a permission error, 3 otherwise.
fn intruder_if_child() {
    let Ok(run) = std::env::var(ROLE) else { return };
    quarry_ipc::quiet_logs();
    let mut ok = true;
    // Its own pipeline: a plan sent and received in nobody's namespace (what a fresh user on a
    // host where root ran first could not do before: iceoryx2's shared root was root's, 0750).
    let own = (|| -> Result<u64, quarry_ipc::IpcError> {
        let node = quarry_ipc::node("nobody")?;
        let name = quarry_proto::plan_service(&format!("{run}-own"), 0);
        let rx = quarry_ipc::Receiver::<quarry_proto::TuplePlan>::open(&node, &name, quarry_ipc::plans_qos(1))?;
        let tx = quarry_ipc::Sender::<quarry_proto::TuplePlan>::open(&node, &name, quarry_ipc::plans_qos(1))?;
        rx.recv_timeout(Duration::from_millis(10))?; // connects to the producer
        tx.send(quarry_proto::TuplePlan::skip(0, 41, 0))?;
        Ok(rx.recv_timeout(Duration::from_secs(5))?.map_or(0, |p| p.index))
    })();
    match own {
        Ok(41) => println!("OWN: a plan went through nobody's own namespace"),
        other => {
            println!("OWN FAILED: {other:?}");
            ok = false
        }
    }
    // Root's namespace: its directory is root's, mode 0700, so the OS refuses it (iceoryx2
    // reports that refusal as an internal error of its own, hence the direct check first).
    match std::fs::read_dir(quarry_ipc::user_dir(0)) {
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {}
        other => {
            println!("NAMESPACE DIRECTORY NOT REFUSED: {:?}", other.map(|_| ()));
            ok = false
        }
    }
    let root_ns = quarry_ipc::namespace_of(0).expect("a namespace config");
    match quarry_ipc::node_in(&root_ns, "intruder") {
        Ok(_) => {
            println!("NAMESPACE OPENED: root's iceoryx2 namespace took a node");
            ok = false
        }
        Err(e) => println!("NAMESPACE refused: {e}"),
    }
    // Every file of root's run: iceoryx2's shared memory (plans, batches, features, control
    // services) and the run's own directory (feature snapshot, pid file).
    let mut files: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("iox2_q0_")))
        .collect();
    files.push(PathBuf::from(format!("/dev/shm/quarry-0-{run}/launcher.pid")));
    files.push(quarry_ipc::user_dir(0).join("iceoryx2"));
    println!("FILES: {}", files.len());
    for f in &files {
        let r = std::fs::OpenOptions::new().read(true).open(f).and_then(|f| {
            // A file that opens must also refuse a shared mapping.
            // SAFETY: the map is dropped at once and never read.
            unsafe { memmap2::Mmap::map(&f) }.map(drop)
        });
        match r {
            Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {}
            other => {
                println!("FILE {} NOT REFUSED: {other:?}", f.display());
                ok = false
            }
        }
    }
    std::process::exit(if ok { 0 } else { 3 })
}

#[test]
#[cfg_attr(quarry_not_root, ignore = "switching to user nobody needs root")]
fn another_user_runs_beside_a_run_and_cannot_touch_it() {
    intruder_if_child();
    let _g = shared();
    // SAFETY: getuid has no preconditions.
    assert_eq!(unsafe { libc::getuid() }, 0, "built as root (see build.rs), so run as root");
    let fx = Fixture::new();
    let run = unique("trust");
    let spec = fx.spec("trust", 200, 20, "");
    let mut child = fx.launch(&spec, &run).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_for_step(&fx.logs(&run), &mut child, 5);
    // The test binary lives under root's home; a copy in a world-readable directory lets the
    // second user execute it.
    let dir = tempfile::Builder::new().prefix("quarry-trust").tempdir_in("/tmp").unwrap();
    let exe = dir.path().join("intruder");
    std::fs::copy(std::env::current_exe().unwrap(), &exe).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut c = Command::new(&exe);
    c.args(["--exact", "another_user_runs_beside_a_run_and_cannot_touch_it", "--nocapture", "--test-threads=1"])
        .args(["--include-ignored"])
        .env(ROLE, &run)
        .env("TMPDIR", "/tmp");
    std::os::unix::process::CommandExt::uid(&mut c, 65534);
    std::os::unix::process::CommandExt::gid(&mut c, 65534);
    let o = c.output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert_eq!(o.status.code(), Some(0), "nobody: {out}{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("OWN: a plan went through") && out.contains("NAMESPACE refused"), "{out}");
    let n: usize = out.lines().find_map(|l| l.strip_prefix("FILES: ")).unwrap().parse().unwrap();
    assert!(n >= 6, "root's run has shared-memory files to try: {out}");
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "root's run finishes beside nobody's: {}", text(&o));
}

#[test]
fn a_fresh_launch_starts_its_cache_empty_instead_of_reloading_an_earlier_runs_rows() {
    let _g = exclusive();
    let fx = Fixture::new();
    let spec = fx.spec("fresh", 60, 0, "");
    let run = unique("fresh");
    let reloaded = || {
        let log = std::fs::read_to_string(fx.logs(&run).join("feature-cache.log")).unwrap();
        let line = log.lines().rev().find(|l| l.contains("reloaded at start")).map(str::to_string);
        line.unwrap_or_else(|| panic!("no summary line in the cache's log:\n{log}"))
    };
    for k in 0..2 {
        let o = output(fx.launch(&spec, &run));
        assert!(o.status.success(), "{}", text(&o));
        // The second launch finds the first one's snapshot in the same log directory.
        assert!(reloaded().contains(" 0 reloaded at start"), "launch {k}: {}", reloaded());
    }
}

#[test]
fn an_ablation_repeats_each_recipe_with_its_own_seeds_reports_the_spread_and_resumes() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let spec = |name: &str, loss: &str| {
        let p = tmp.path().join(format!("{name}.toml"));
        let text = format!(
            "[run]\nstore = \"unused\"\nsteps = 6\nseed = 1\n\n[mining]\nnegatives = 4\nhard_negatives = 2\n\n\
             [cache]\ndim = 16\n\n[trainer]\n{TORCH_SMALL}loss = \"{loss}\"\n"
        );
        std::fs::write(&p, text).unwrap();
        p
    };
    let (a, b) = (spec("a", "triplet"), spec("b", "volume"));
    let dir = tmp.path().join("abl");
    let ablate = |extra: &[&str]| {
        let mut c = quarry();
        c.args(["ablate", "--preset", "tiny", "--worlds", "3", "--repeats", "2", "--pca-images", "300", "--dir"]);
        c.arg(&dir).arg("--spec").arg(&a).arg("--spec").arg(&b).args(extra);
        output(c)
    };
    let o = ablate(&[]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("= 4 runs, 0 finished, 4 to run") && t.contains("ablate run 4/4"), "{t}");
    assert!(t.contains("recipe b, world 3, training seed 2"), "{t}");
    assert!(t.contains("world 3") && t.contains("b: trained small (volume"), "{t}");
    assert!(t.contains("b - a on 3: ") && t.contains("2+2 runs"), "{t}");
    assert!(t.contains("bar on the means over runs") && t.contains("of 2 runs met it alone"), "{t}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ablate.json")).unwrap()).unwrap();
    let seeds: Vec<u64> = report["runs"].as_array().unwrap().iter().map(|r| r["seed"].as_u64().unwrap()).collect();
    assert_eq!(seeds, [1, 2, 1, 2]);
    // Each seed has its own untrained network: the two runs' untrained rows differ somewhere.
    let group = &report["reports"][0]["ablation"]["groups"][0]["runs"];
    let rows: Vec<&str> = group["rows"].as_array().unwrap().iter().map(|r| r.as_str().unwrap()).collect();
    let u = rows.iter().position(|r| r.starts_with("untrained")).unwrap();
    let cells = group["acc"][u].as_array().unwrap();
    assert!(cells.iter().any(|runs| runs[0] != runs[1]), "seeds 1 and 2 gave one untrained network: {cells:?}");

    // A second call reuses every finished run; a changed recipe is refused, not overwritten.
    let o = ablate(&["--report-only"]);
    let t2 = text(&o);
    assert!(o.status.success() && t2.contains("4 finished, 0 to run") && !t2.contains("=== ablate run"), "{t2}");
    // The validation report evaluates each finished run's checkpoint once, then reuses the table.
    let o = ablate(&["--report-only", "--split", "val"]);
    let tv = text(&o);
    let evaluated = |t: &str| t.matches("on its world's validation split into").count();
    assert!(o.status.success() && evaluated(&tv) == 4 && tv.contains("b: trained small (volume"), "{tv}");
    let val: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ablate-val.json")).unwrap()).unwrap();
    assert_eq!((val["split"].as_str(), val["runs"].as_array().map(Vec::len)), (Some("val"), Some(4)));
    assert!(dir.join("world-3/b/seed-2/eval-val/eval.json").is_file());
    let o = ablate(&["--report-only", "--split", "val"]);
    let tv2 = text(&o);
    assert!(o.status.success() && evaluated(&tv2) == 0, "{tv2}");
    std::fs::write(&b, std::fs::read_to_string(&b).unwrap().replace("steps = 6", "steps = 7")).unwrap();
    let o = ablate(&[]);
    let t3 = text(&o);
    assert!(!o.status.success() && t3.contains("holds a finished run of another recipe"), "{t3}");
    assert!(t3.contains("seed-1"), "names the directory: {t3}");
}
