//! The Python client through `quarry launch` (`[trainer] kind = "python"`): a rank's images are
//! the shared-memory sample itself; one rank trains (its loss goes down), checkpoints, and a
//! resumed run continues at the right step with the same tuples and parameters as an
//! uninterrupted one; two DDP ranks (Gloo) train every step exactly once between them with
//! identical parameters after every step, equal (within float tolerance) to one process
//! training the same tuples two steps at a time.
//!
//! The client is the workspace's `quarry-python` cdylib, which `.ci/setup` links into the
//! venv's `quarry` package; the test build rebuilds it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

fn repo() -> PathBuf {
    // The run-time variable: a moved clone may reuse a test binary built at the old path.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("../..")
}

/// Newest modification time of the files under `dir`.
fn newest(dir: &Path) -> std::time::SystemTime {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                newest(&p)
            } else {
                e.metadata().and_then(|m| m.modified()).unwrap_or(std::time::UNIX_EPOCH)
            }
        })
        .max()
        .unwrap_or(std::time::UNIX_EPOCH)
}

/// Checks that the venv's client is built from the current sources: `cargo test` does not build
/// the cdylib (only `.ci/setup` and `cargo build -p quarry-python` do), and a stale one would
/// test old code.
fn client_is_fresh() {
    let so = repo().join("shared/python/python/quarry/_native.abi3.so");
    let built = std::fs::metadata(&so).and_then(|m| m.modified()).unwrap_or_else(|e| {
        panic!("{}: {e}: run `bash .ci/setup` (it builds the Python client and links it there)", so.display())
    });
    for src in ["shared/python/src", "shared/ipc/src", "proto/src", "shared/store/src", "shared/features/src"] {
        assert!(
            newest(&repo().join(src)) <= built,
            "the Python client is older than {src}: rebuild it with `cargo build --release -p quarry-python` (or `bash .ci/setup`)"
        );
    }
}

/// A tiny store and specs for python launches in a temporary directory.
struct Fixture {
    tmp: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        client_is_fresh();
        let tmp = tempfile::tempdir().unwrap();
        common::tiny_store(&tmp.path().join("store"));
        Self { tmp }
    }

    /// A spec whose `[trainer]` runs `script` on `ranks` ranks, `python` its `[python]` table.
    /// Mining ignores the feature cache, so the tuple stream is a function of the seed alone and
    /// runs can be compared step by step.
    fn spec(&self, name: &str, steps: u64, ranks: usize, script: &Path, python: &str) -> PathBuf {
        let text = format!(
            "[run]\nstore = \"{}\"\nsteps = {steps}\nseed = 1\n\n[mining]\nnegatives = 4\nhard_negatives = 2\nuse_cache = false\n\n\
             [miners]\ncount = 1\n\n[decoders]\ncount = 2\nprefetch = 2\n\n[cache]\ndim = 16\n\n\
             [trainer]\nkind = \"python\"\ncommand = [\"python\", \"{}\"]\nranks = {ranks}\nthreads = 1\ncheckpoint_every = 10\n\n\
             [supervise]\nbackoff_ms = 50\n\n[python]\n{python}",
            self.tmp.path().join("store").display(),
            script.display()
        );
        let p = self.tmp.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    }

    fn logs(&self, name: &str) -> PathBuf {
        self.tmp.path().join("logs").join(name)
    }

    /// The run id of launch `name`.
    fn run_id(name: &str) -> String {
        format!("t{}-{name}", std::process::id())
    }

    /// `quarry launch spec` as run `name` (its own run id and log directory), not started.
    fn command(&self, spec: &Path, name: &str, extra: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_quarry"));
        c.env("RUST_LOG", "warn")
            .env("QUARRY_PYTHON", common::python())
            .arg("launch")
            .arg(spec)
            .args(["--run-id", &Self::run_id(name), "--no-progress", "--log-dir"])
            .arg(self.logs(name))
            .args(extra);
        c
    }

    /// Runs launch `name` to its end; it must succeed (the failure shows the ranks' logs).
    fn launch(&self, spec: &Path, name: &str, extra: &[&str]) -> Output {
        let o = self.command(spec, name, extra).output().expect("quarry runs");
        self.succeeded(&o, name);
        o
    }

    fn succeeded(&self, o: &Output, name: &str) {
        let logs = self.logs(name);
        let rank_logs: String = ["trainer.log", "trainer-1.log"]
            .iter()
            .filter_map(|f| std::fs::read_to_string(logs.join(f)).ok().map(|t| format!("--- {f}\n{t}")))
            .collect();
        assert!(
            o.status.success(),
            "launch {name} failed:\n{}{}\n{rank_logs}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

const TRAIN: &str = "arch = \"small\"\nloss = \"volume-log\"\nlr = 1e-3\ndevice = \"cpu\"\nparam_log = true\n";

fn example() -> PathBuf {
    repo().join("deploy/train_netvlad.py")
}

/// One record of a rank's `python-<rank>.jsonl`.
#[derive(Debug, Clone)]
struct Rec {
    step: u64,
    loss: f64,
    ids: Vec<u64>,
    params: String,
}

fn records(logs: &Path, rank: usize) -> Vec<Rec> {
    let t = std::fs::read_to_string(logs.join(format!("python-{rank}.jsonl"))).expect("the rank logged its steps");
    t.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            Rec {
                step: v["step"].as_u64().unwrap(),
                loss: v["loss"].as_f64().unwrap(),
                ids: v["ids"].as_array().unwrap().iter().map(|i| i.as_u64().unwrap()).collect(),
                params: v["params"].as_str().unwrap_or_default().to_string(),
            }
        })
        .collect()
}

/// Largest absolute difference between two `torch.save`d state dicts (the venv's torch).
fn param_difference(a: &Path, b: &Path) -> f64 {
    let code = "import sys, torch\na, b = torch.load(sys.argv[1]), torch.load(sys.argv[2])\nassert a.keys() == b.keys()\nprint(max((a[k] - b[k]).abs().max().item() for k in a))";
    let o = Command::new(common::python()).args(["-c", code]).arg(a).arg(b).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).trim().parse().unwrap()
}

#[test]
fn a_ranks_images_are_the_shared_memory_sample_and_the_borrowing_rule_holds() {
    let fx = Fixture::new();
    let spec = fx.spec("checks", 6, 2, &repo().join("tests/py/client_checks.py"), "");
    fx.launch(&spec, "checks", &[]);
    for rank in 0..2 {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fx.logs("checks").join(format!("checks-{rank}.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(v["steps"], serde_json::json!((0..6).filter(|s| s % 2 == rank).collect::<Vec<_>>()), "{v}");
        assert_eq!(v["zero_copy"], true, "images.data_ptr() is the sample's address: {v}");
        for m in v["maps"].as_array().unwrap() {
            let m = m.as_str().unwrap_or("");
            assert!(m.contains("/dev/shm/") && m.contains("iox2_q"), "the pixels lie in iceoryx2 shared memory: {m}");
        }
        assert_eq!(
            (&v["release_with_view"], &v["view_still_reads"]),
            (&serde_json::json!(false), &serde_json::json!(true)),
            "{v}"
        );
        assert_eq!(v["release_without_view"], true, "{v}");
        assert_eq!(
            v["in_place_refused"],
            serde_json::json!(["div_", "view zero_", "setitem", "out=", "permuted fill_", "+="]),
            "every in-place write into the pixels is a clear error: {v}"
        );
        assert_eq!(
            (&v["numpy_writeable"], &v["pixels_unchanged"], &v["copy_writes"], &v["warning_filter_global"]),
            (&serde_json::json!(false), &serde_json::json!(true), &serde_json::json!(true), &serde_json::json!(false)),
            "{v}"
        );
        assert!(
            v["native_release_with_view"].as_str().unwrap().contains("view(s) of its pixels are alive"),
            "the native release refuses while a tensor views the pixels: {v}"
        );
        assert_eq!(
            (&v["release_with_only_a_view_of_a_view"], &v["view_of_view_reads"]),
            (&serde_json::json!(false), &serde_json::json!(true)),
            "{v}"
        );
        assert!(v["after_release"].as_str().unwrap().contains("released"), "{v}");
        // 2 tuples of anchor + 12 positives + 4 negatives.
        assert_eq!(v["split"], serde_json::json!([[2, 64], [2, 12, 64], [2, 4, 64], true, [2, 12]]), "{v}");
        assert_eq!(v["rows_sent"], 34, "{v}");
        assert_eq!(v["state"]["step"], 6, "every step before 6 is trained: {v}");
    }
}

#[test]
fn one_rank_trains_checkpoints_and_resumes_where_it_stopped() {
    let fx = Fixture::new();
    let whole = fx.spec("whole", 40, 1, &example(), TRAIN);
    fx.launch(&whole, "whole", &[]);
    let all = records(&fx.logs("whole"), 0);
    assert_eq!(all.iter().map(|r| r.step).collect::<Vec<_>>(), (0..40).collect::<Vec<_>>());
    let mean = |r: &[Rec]| r.iter().map(|r| r.loss).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&all[..10]), mean(&all[30..]));
    assert!(last < first, "the loss goes down: first ten steps {first:.3}, last ten {last:.3}");
    let metrics = std::fs::read_to_string(fx.logs("whole").join("metrics.jsonl")).unwrap();
    let last_metrics: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last_metrics["step"], 40, "{last_metrics}");
    assert!(last_metrics["loss"].as_f64().is_some_and(f64::is_finite), "report() feeds the metrics: {last_metrics}");
    // The same run stopped at step 20 (its checkpoint) and resumed to 40.
    let half = fx.spec("half", 20, 1, &example(), TRAIN);
    fx.launch(&half, "parts", &[]);
    let ckpts = fx.logs("parts").join("checkpoints");
    assert_eq!(std::fs::read_to_string(ckpts.join("latest")).unwrap().trim(), "step-00000020");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpts.join("step-00000020/state.json")).unwrap()).unwrap();
    assert_eq!(state["step"], 20, "{state}");
    fx.launch(&whole, "parts", &["--resume"]);
    let parts = records(&fx.logs("parts"), 0);
    assert_eq!(parts.iter().map(|r| r.step).collect::<Vec<_>>(), (0..40).collect::<Vec<_>>(), "resumed at step 20");
    for (a, b) in all.iter().zip(&parts) {
        assert_eq!(a.ids, b.ids, "step {}: the same tuples", a.step);
        assert_eq!(a.params, b.params, "step {}: the same parameters (weights and Adam restored)", a.step);
    }
}

#[test]
fn two_ddp_ranks_train_every_step_once_with_the_parameters_of_one_process() {
    let fx = Fixture::new();
    let two = fx.spec("two", 24, 2, &example(), TRAIN);
    let o = fx.launch(&two, "two", &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("ranks: rank 0") && out.contains("rank 1"), "per-rank figures: {out}");
    let ranks = [records(&fx.logs("two"), 0), records(&fx.logs("two"), 1)];
    let mut by_step: BTreeMap<u64, &Rec> = BTreeMap::new();
    for (r, recs) in ranks.iter().enumerate() {
        for rec in recs {
            assert_eq!(rec.step % 2, r as u64, "rank {r} trains the steps s mod 2 = {r}");
            assert!(by_step.insert(rec.step, rec).is_none(), "step {} trained twice", rec.step);
        }
    }
    assert_eq!(by_step.keys().copied().collect::<Vec<_>>(), (0..24).collect::<Vec<_>>(), "every step once");
    for (a, b) in ranks[0].iter().zip(&ranks[1]) {
        assert_eq!(a.params, b.params, "steps {} and {}: identical parameters on both ranks", a.step, b.step);
    }
    // One process training steps 2k and 2k+1 together (gradients averaged, as DDP does).
    let one = fx.spec("one", 24, 1, &example(), &format!("{TRAIN}accumulate = 2\n"));
    fx.launch(&one, "one", &[]);
    let single = records(&fx.logs("one"), 0);
    for rec in &single {
        assert_eq!(rec.ids, by_step[&rec.step].ids, "step {}: the tuple stream does not depend on the ranks", rec.step);
    }
    let diff = param_difference(&fx.logs("two").join("final-params.pt"), &fx.logs("one").join("final-params.pt"));
    assert!(diff < 1e-4, "DDP's parameters differ from one process's by {diff}");
}

/// The share of hard slots that fell back to random examples over the run's last 200 steps,
/// from the launcher's last metrics record.
fn last_fallback(logs: &Path) -> f64 {
    let t = std::fs::read_to_string(logs.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(t.lines().last().unwrap()).unwrap();
    last["hard_fallback"].as_f64().unwrap()
}

#[test]
fn the_python_example_finds_hard_examples_at_the_tch_trainers_rate() {
    let fx = Fixture::new();
    // Mining against the cache, which both trainers fill with the embeddings of their batches.
    let spec = |name: &str, trainer: &str, python: &str| {
        let text = format!(
            "[run]\nstore = \"{}\"\nsteps = 240\nseed = 1\n\n[mining]\nnegatives = 4\nhard_negatives = 2\n\n\
             [miners]\ncount = 1\n\n[decoders]\ncount = 2\nprefetch = 2\n\n[cache]\ndim = 16\n\n\
             [trainer]\n{trainer}threads = 1\ncheckpoint_every = 1000\n\n[supervise]\nbackoff_ms = 50\n{python}",
            fx.tmp.path().join("store").display()
        );
        let p = fx.tmp.path().join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    };
    let py = spec(
        "pyhard",
        &format!("kind = \"python\"\ncommand = [\"python\", \"{}\"]\nranks = 2\n", example().display()),
        &format!("\n[python]\n{TRAIN}"),
    );
    fx.launch(&py, "pyhard", &[]);
    let tch = spec(
        "tchhard",
        "kind = \"torch\"\narch = \"small\"\nloss = \"volume\"\nvolume_form = \"log\"\nlr = 1e-3\ndevice = \"cpu\"\nrefresh_per_step = 0\n",
        "",
    );
    fx.launch(&tch, "tchhard", &[]);
    let (p, t) = (last_fallback(&fx.logs("pyhard")), last_fallback(&fx.logs("tchhard")));
    assert!(p < 0.9, "the Python ranks' tuples got hard examples: {:.0} % fell back", 100.0 * p);
    // The share depends on how fresh the rows are when mined, so on timing: alone the two runs
    // were within 15 points; in the full suite, with another Python test on the other core,
    // 46 % against 30 %. The bug this guards against was 100 %.
    assert!(
        p <= t + 0.25,
        "Python {:.0} % against the tch trainer's {:.0} % of hard slots fallen back",
        100.0 * p,
        100.0 * t
    );
}

#[test]
fn two_hosts_on_one_machine_train_every_step_once_and_survive_a_killed_decoder() {
    let fx = Fixture::new();
    let spec = fx.spec("hosts", 40, 1, &example(), TRAIN);
    let port = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port();
    let master = format!("127.0.0.1:{port}");
    // Two launches, each a "host" in its own run namespace, one DDP group over loopback.
    let host = |h: usize| {
        let extra = ["--nodes", "2", "--node-rank", if h == 0 { "0" } else { "1" }, "--master", master.as_str()];
        fx.command(&spec, &format!("host{h}"), &extra)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (h0, mut h1) = (host(0), host(1));
    common::wait_for_step(&fx.logs("host1"), &mut h1, 12);
    common::kill9(&Fixture::run_id("host1"), "decoder", 1);
    let (o0, o1) = (h0.wait_with_output().unwrap(), h1.wait_with_output().unwrap());
    fx.succeeded(&o0, "host0");
    fx.succeeded(&o1, "host1");
    let t1 = String::from_utf8_lossy(&o1.stdout).to_string() + &String::from_utf8_lossy(&o1.stderr);
    assert!(t1.contains("decoder-1 died") && t1.contains("restarts: data plane 1"), "{t1}");
    let (r0, r1) = (records(&fx.logs("host0"), 0), records(&fx.logs("host1"), 1));
    assert!(r0.iter().all(|r| r.step % 2 == 0) && r1.iter().all(|r| r.step % 2 == 1), "rank r on host r");
    let mut steps: Vec<u64> = r0.iter().chain(&r1).map(|r| r.step).collect();
    steps.sort();
    assert_eq!(steps, (0..40).collect::<Vec<_>>(), "every global step once, across the hosts");
    for (a, b) in r0.iter().zip(&r1) {
        assert_eq!(a.params, b.params, "steps {} and {}: one DDP group, identical parameters", a.step, b.step);
    }
    // Each host's cache got every rank's rows (the client all-gathers them): 34 a step.
    for h in 0..2 {
        let cache = std::fs::read_to_string(fx.logs(&format!("host{h}")).join("feature-cache.log")).unwrap();
        let written: u64 = cache
            .split(" rows written")
            .next()
            .and_then(|head| head.rsplit(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no row count in the cache's log: {cache}"));
        assert!(written >= 40 * 34, "host {h}'s cache wrote {written} rows, not all 40 steps' 34: {cache}");
    }
}

#[test]
fn two_ranks_resume_from_rank_zeros_checkpoint_where_both_stopped() {
    let fx = Fixture::new();
    let whole = fx.spec("whole", 40, 2, &example(), TRAIN);
    fx.launch(&whole, "whole", &[]);
    let half = fx.spec("half", 20, 2, &example(), TRAIN);
    fx.launch(&half, "parts", &[]);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fx.logs("parts").join("checkpoints/step-00000020/state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!((&state["step"], &state["world_size"]), (&serde_json::json!(20), &serde_json::json!(2)), "{state}");
    fx.launch(&whole, "parts", &["--resume"]);
    for rank in 0..2 {
        let (a, b) = (records(&fx.logs("whole"), rank), records(&fx.logs("parts"), rank));
        let steps: Vec<u64> = b.iter().map(|r| r.step).collect();
        assert_eq!(
            steps,
            (0..40).filter(|s| s % 2 == rank as u64).collect::<Vec<_>>(),
            "rank {rank} resumed at its step"
        );
        for (a, b) in a.iter().zip(&b) {
            assert_eq!((&a.ids, &a.params), (&b.ids, &b.params), "rank {rank} step {}: tuples and parameters", a.step);
        }
    }
}

/// The python rank a launcher started (`python .../train_netvlad.py`, its parent `launcher`).
fn rank_of(launcher: u32) -> i32 {
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // pid (comm) state ppid ...: the fields after the last ')'.
        let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if ppid == Some(launcher) && String::from_utf8_lossy(&cmd).contains("train_netvlad.py") {
            return pid;
        }
    }
    panic!("no python rank under launcher {launcher}");
}

#[test]
fn a_lost_host_ends_the_other_hosts_run_with_one_message_and_a_resumable_checkpoint() {
    let fx = Fixture::new();
    // Both hosts read and write one checkpoint directory (a shared filesystem on a cluster).
    let ckpt = fx.tmp.path().join("shared-checkpoints");
    let with_hosts = |name: &str, steps: u64| {
        let spec = fx.spec(name, steps, 1, &example(), TRAIN);
        let text = std::fs::read_to_string(&spec).unwrap().replace(
            "checkpoint_every = 10\n",
            &format!("checkpoint_every = 10\nhost_timeout_s = 4\ncheckpoint_dir = \"{}\"\n", ckpt.display()),
        );
        std::fs::write(&spec, text).unwrap();
        spec
    };
    let (long, short) = (with_hosts("lost", 400), with_hosts("back", 70));
    let host = |spec: &Path, h: usize, master: &str, extra: &[&str]| {
        let mut args = vec!["--nodes", "2", "--node-rank", if h == 0 { "0" } else { "1" }, "--master", master];
        args.extend(extra);
        fx.command(spec, &format!("lost{h}"), &args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let master =
        || format!("127.0.0.1:{}", std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port());
    // Host 0's end: one message naming the lost host and the checkpoint to resume from.
    let ended = |h0: std::process::Child, how: &str| {
        let started = std::time::Instant::now();
        let o = h0.wait_with_output().unwrap();
        let said = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{how}: host 0's run ends: {said}");
        // Liveness, not speed: without the watch, host 0 waits for gloo's 30-minute timeout.
        assert!(
            started.elapsed() < std::time::Duration::from_secs(120),
            "{how}: host 0 ended {:?} after",
            started.elapsed()
        );
        assert!(
            said.contains("host 1 lost")
                && said.contains("--resume")
                && said.contains("shared-checkpoints/step-000000"),
            "{how}: one clear message naming the lost host and the checkpoint to resume from: {said}"
        );
        assert_eq!(said.matches("host 1 lost").count(), 1, "{how}: one message: {said}");
        eprintln!("{how}: host 0 said, {:?} after:\n{said}", started.elapsed());
        said
    };
    // A killed host: its launcher is killed, and every process it started with it (gloo's
    // connection to it fails at once; the watch says which host it was).
    let m = master();
    let (h0, mut h1) = (host(&long, 0, &m, &[]), host(&long, 1, &m, &[]));
    common::wait_for_step(&fx.logs("lost1"), &mut h1, 24);
    // SAFETY: kill(2) of the launcher this test started.
    unsafe { libc::kill(h1.id() as i32, libc::SIGKILL) };
    h1.wait().unwrap();
    ended(h0, "killed");
    // A frozen host (its rank stopped): the collective would wait; the watch ends it.
    let m = master();
    let (h0, mut h1) = (host(&long, 0, &m, &["--resume"]), host(&long, 1, &m, &["--resume"]));
    common::wait_for_step(&fx.logs("lost1"), &mut h1, 44);
    let rank1 = rank_of(h1.id());
    // SAFETY: kill(2) of a process of a launch this test started.
    unsafe { libc::kill(rank1, libc::SIGSTOP) };
    let said = ended(h0, "frozen");
    assert!(said.contains("rank 1 showed no sign of life for"), "{said}");
    // SAFETY: as above; the stopped rank dies with its launcher.
    unsafe { libc::kill(h1.id() as i32, libc::SIGKILL) };
    h1.wait().unwrap();
    // The checkpoint is resumable: both hosts go on from it to the end.
    let m = master();
    let (h0, h1) = (host(&short, 0, &m, &["--resume"]), host(&short, 1, &m, &["--resume"]));
    let (o0, o1) = (h0.wait_with_output().unwrap(), h1.wait_with_output().unwrap());
    fx.succeeded(&o0, "lost0");
    fx.succeeded(&o1, "lost1");
    let (r0, r1) = (records(&fx.logs("lost0"), 0), records(&fx.logs("lost1"), 1));
    assert_eq!((r0.last().map(|r| r.step), r1.last().map(|r| r.step)), (Some(68), Some(69)), "resumed to the end");
}
