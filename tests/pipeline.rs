//! The process backbone across real OS processes: miners and decoders run as child processes
//! (this test binary re-executed in a service role, calling the services' `run`), the null
//! trainer consumes in the test process. Checks that every step arrives once, in order, intact,
//! that the tuple stream is the same for any number of miners and decoders, and that a tuple
//! with a corrupt record is replaced by the next plan instead of crashing a decoder.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use quarry_store::{BuildOptions, Codec, EncodeOptions};
use quarry_world::{World, WorldConfig};

const ROLE: &str = "QUARRY_PIPELINE_ROLE";

/// When this process was started as a service, runs it and exits.
fn serve_if_child() {
    let Ok(role) = std::env::var(ROLE) else { return };
    let var = |k: &str| std::env::var(k).unwrap_or_else(|_| panic!("{k} not set"));
    let num = |k: &str| var(k).parse::<usize>().unwrap();
    quarry_ipc::quiet_logs();
    let stop = quarry_ipc::stop_flag();
    let code = match role.as_str() {
        "miner" => {
            let mut mining = quarry_mining::MiningConfig::triplet();
            mining.negatives = 4;
            mining.hard_negatives = 2;
            let cfg = quarry_miner::MinerConfig {
                store: PathBuf::from(var("STORE")),
                run_id: var("RUN"),
                worker: num("WORKER"),
                workers: num("WORKERS"),
                decoders: num("DECODERS"),
                seed: 5,
                anchors: quarry_geo::EpochMode::ReferenceMetre,
                epochs: None,
                mining,
                radii: Default::default(),
                search: quarry_features::search::Route::F32,
                features: None,
                max_age: None,
                max_lead_steps: 512,
                tuples_per_step: 2,
                paper: false,
                start_batch: 0,
            };
            quarry_miner::run(&cfg, stop).map(|_| ()).map_err(|e| e.to_string())
        }
        "decoder" => {
            let cfg = quarry_decoder::DecoderConfig {
                store: PathBuf::from(var("STORE")),
                ranks: std::env::var("RANKS").map_or(1, |r| r.parse().unwrap()),
                nodes: 1,
                node: 0,
                done_ranks: std::env::var("DONE_RANKS")
                    .map_or(Vec::new(), |d| d.split(',').map(|r| r.parse().unwrap()).collect()),
                run_id: var("RUN"),
                worker: num("WORKER"),
                workers: num("WORKERS"),
                miners: num("MINERS"),
                tuples_per_step: 2,
                steps: num("STEPS") as u64,
                prefetch: 2,
                size: None,
                start: (0, 0),
                publish_from: 0,
                augment: 0.0,
                clutter: 0.0,
                fog: 0.0,
                fog_density: 1.0,
                read_ahead: true,
            };
            quarry_decoder::run(&cfg, stop).map(|_| ()).map_err(|e| e.to_string())
        }
        other => Err(format!("unknown role {other}")),
    };
    if let Err(e) = &code {
        eprintln!("{role} failed: {e}");
    }
    std::process::exit(code.is_err() as i32);
}

fn spawn(test: &str, role: &str, env: &[(&str, String)]) -> Child {
    let mut c = Command::new(std::env::current_exe().unwrap());
    c.args(["--exact", test, "--nocapture", "--test-threads=1"]).env(ROLE, role);
    for (k, v) in env {
        c.env(k, v);
    }
    c.spawn().unwrap()
}

fn build_store(dir: &Path, codec: Codec) {
    let world = World::generate(WorldConfig::new(3, 700));
    let opts = BuildOptions {
        encode: EncodeOptions { codec, ..Default::default() },
        metadata_only: false,
        source: "pipeline test".into(),
    };
    world.write_store(dir, opts, false, &|_, _| {}).unwrap();
}

/// Runs K miners and J decoders as processes and the null trainer here; returns its report.
fn run_pipeline(
    test: &str,
    store: &Path,
    miners: usize,
    decoders: usize,
    steps: u64,
) -> quarry_null_trainer::TrainerReport {
    let run = format!("t{}-{test}-{miners}-{decoders}", std::process::id());
    let common = |w: usize, n: usize| {
        vec![
            ("STORE", store.display().to_string()),
            ("RUN", run.clone()),
            ("WORKER", w.to_string()),
            ("WORKERS", n.to_string()),
            ("MINERS", miners.to_string()),
            ("DECODERS", decoders.to_string()),
            ("STEPS", steps.to_string()),
        ]
    };
    let mut children: Vec<Child> = (0..miners).map(|k| spawn(test, "miner", &common(k, miners))).collect();
    children.extend((0..decoders).map(|j| spawn(test, "decoder", &common(j, decoders))));
    quarry_ipc::quiet_logs();
    let cfg = quarry_null_trainer::TrainerConfig {
        input: quarry_ipc::StepInput {
            store: store.to_path_buf(),
            run_id: run,
            decoders,
            steps,
            prefetch: 2,
            timeout_s: 60,
            rank: 0,
            ranks: 1,
            nodes: 1,
        },
        step_time: Duration::ZERO,
        feature_dim: None,
    };
    let report = quarry_null_trainer::run(&cfg, &AtomicBool::new(false)).expect("the trainer gets every step");
    // Once the trainer has gone, decoders and then miners see no consumer and exit by themselves.
    wait_all(children);
    report
}

/// One miner and `decoders` decoder processes feeding `ranks` null-trainer ranks run here.
struct Ranked {
    store: PathBuf,
    run: String,
    decoders: usize,
    ranks: usize,
    steps: u64,
    /// `--done-ranks` of the decoders (what the launcher passes one it restarts).
    done: &'static str,
}

impl Ranked {
    fn start(&self, test: &str) -> Vec<Child> {
        let env = |w: usize, n: usize| {
            let mut v = vec![
                ("STORE", self.store.display().to_string()),
                ("RUN", self.run.clone()),
                ("WORKER", w.to_string()),
                ("WORKERS", n.to_string()),
                ("MINERS", "1".into()),
                ("DECODERS", self.decoders.to_string()),
                ("STEPS", self.steps.to_string()),
                ("RANKS", self.ranks.to_string()),
            ];
            if !self.done.is_empty() {
                v.push(("DONE_RANKS", self.done.to_string()));
            }
            v
        };
        let mut children = vec![spawn(test, "miner", &env(0, 1))];
        children.extend((0..self.decoders).map(|j| spawn(test, "decoder", &env(j, self.decoders))));
        quarry_ipc::quiet_logs();
        children
    }

    /// Rank `r`, which leaves once the run's steps below `steps` that are its own are trained.
    fn rank(&self, r: usize, steps: u64) -> quarry_null_trainer::TrainerConfig {
        quarry_null_trainer::TrainerConfig {
            input: quarry_ipc::StepInput {
                store: self.store.clone(),
                run_id: self.run.clone(),
                decoders: self.decoders,
                steps,
                prefetch: 2,
                timeout_s: 20,
                rank: r,
                ranks: self.ranks,
                nodes: 1,
            },
            step_time: Duration::ZERO,
            feature_dim: None,
        }
    }

    /// Trains ranks `a` and `b` (to `steps_a` and `steps_b`) at once; their steps, in order.
    fn train(&self, (a, steps_a): (usize, u64), (b, steps_b): (usize, u64)) -> (Vec<u64>, Vec<u64>) {
        let stop = AtomicBool::new(false);
        let (ra, rb) = std::thread::scope(|s| {
            let ra = s.spawn(|| quarry_null_trainer::run(&self.rank(a, steps_a), &stop));
            let rb = s.spawn(|| quarry_null_trainer::run(&self.rank(b, steps_b), &stop));
            (ra.join().unwrap(), rb.join().unwrap())
        });
        let ra = ra.unwrap_or_else(|e| panic!("rank {a} gets its steps: {e}"));
        let rb = rb.unwrap_or_else(|e| panic!("rank {b} gets its steps: {e}"));
        (ra.trained, rb.trained)
    }
}

fn wait_all(children: Vec<Child>) {
    for mut c in children {
        let status = c.wait().unwrap();
        assert!(status.success(), "a service process failed: {status}");
    }
}

#[test]
fn a_rank_that_finishes_early_leaves_the_other_ranks_fed() {
    serve_if_child();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s");
    build_store(&store, Codec::Jpeg);
    // 3 decoders for 2 ranks: every decoder feeds both.
    let p = Ranked { store, run: format!("t{}-early", std::process::id()), decoders: 3, ranks: 2, steps: 60, done: "" };
    let children = p.start("a_rank_that_finishes_early_leaves_the_other_ranks_fed");
    // Rank 1 leaves after its steps below 20 (as a finished rank does); rank 0 needs all 30 of its.
    let (r0, r1) = p.train((0, 60), (1, 20));
    assert_eq!(r1, (1..20).step_by(2).collect::<Vec<_>>());
    assert_eq!(r0, (0..60).step_by(2).collect::<Vec<_>>(), "the decoders went on without rank 1");
    wait_all(children);
}

#[test]
fn a_decoder_restarted_after_a_rank_finished_feeds_the_others_without_waiting_for_it() {
    serve_if_child();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s");
    build_store(&store, Codec::Jpeg);
    // Decoders started as the launcher restarts them once rank 1 has exited successfully.
    let p = Ranked { store, run: format!("t{}-done", std::process::id()), decoders: 2, ranks: 3, steps: 40, done: "1" };
    let children = p.start("a_decoder_restarted_after_a_rank_finished_feeds_the_others_without_waiting_for_it");
    // Rank 1 never comes back: a decoder that waited for its consumer would fail after 60 s.
    let (r0, r2) = p.train((0, 40), (2, 40));
    assert_eq!(r0, (0..40).step_by(3).collect::<Vec<_>>());
    assert_eq!(r2, (2..40).step_by(3).collect::<Vec<_>>());
    wait_all(children);
}

#[test]
fn every_step_arrives_once_and_the_stream_does_not_depend_on_worker_counts() {
    serve_if_child();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s");
    build_store(&store, Codec::Jpeg);
    let name = "every_step_arrives_once_and_the_stream_does_not_depend_on_worker_counts";
    let one = run_pipeline(name, &store, 1, 1, 60);
    assert_eq!(one.steps, 60);
    assert_eq!(one.missing, 0);
    assert_eq!(one.images, 60 * 2 * (1 + 12 + 4));
    let many = run_pipeline(name, &store, 2, 2, 60);
    assert_eq!(one.digests, many.digests, "the tuple stream must not depend on the number of miners and decoders");
    assert_eq!(one.digests.iter().collect::<std::collections::HashSet<_>>().len(), 60, "no step delivered twice");
}

#[test]
fn a_tuple_with_a_corrupt_record_is_replaced_by_the_next_plan_not_a_crash() {
    serve_if_child();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s");
    build_store(&store, Codec::Png);
    let name = "a_tuple_with_a_corrupt_record_is_replaced_by_the_next_plan_not_a_crash";
    let clean = run_pipeline(name, &store, 1, 1, 40);
    // Damage every 40th record's payload.
    // SAFETY: the store is private to this test and closed again before it is modified.
    let offsets: Vec<u64> = unsafe { quarry_store::Store::open(&store) }
        .unwrap()
        .entries()
        .iter()
        .step_by(40)
        .map(|e| e.offset + 40)
        .collect();
    let path = store.join("images.bin");
    let mut bytes = std::fs::read(&path).unwrap();
    for o in offsets {
        bytes[o as usize] ^= 0xA5;
    }
    std::fs::write(&path, bytes).unwrap();
    let report = run_pipeline(name, &store, 1, 1, 40);
    assert_eq!(report.steps, 40, "every step still arrives");
    assert_eq!(report.missing, 0, "no image of a damaged record reaches the trainer");
    assert_ne!(report.digests, clean.digests, "tuples that hit a damaged record were replaced by later plans");
}

#[test]
fn two_runs_at_once_do_not_interfere() {
    serve_if_child();
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s");
    build_store(&store, Codec::Jpeg);
    let name = "two_runs_at_once_do_not_interfere";
    // Run ids differ by worker counts in run_pipeline; two threads drive two runs concurrently.
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| run_pipeline(name, &store, 1, 1, 30));
        let b = s.spawn(|| run_pipeline(name, &store, 2, 1, 30));
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_eq!((a.steps, b.steps), (30, 30));
    assert_eq!(a.digests, b.digests, "both runs see their own, complete streams");
}
