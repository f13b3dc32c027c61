//! Hostile messages in shared memory never crash a process: the test stands in for a process's
//! upstream peer (a miner before the decoder, a decoder before the trainer, a trainer before the
//! feature cache) and publishes malformed headers and payloads — random bytes, huge counts,
//! wrong lengths, ids outside the store — among valid ones. Every malformed message is refused
//! and counted, and the service goes on with the valid ones. The same stand-ins check the
//! decoder's step boundaries at paper windows.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use quarry_ipc::{batches_qos, control_qos, features_qos, plans_qos, Sender, SliceReceiver, SliceSender};
use quarry_proto::{
    batch_service, control_service, features_service, plan_service, role, BatchHeader, Control, FeatureUpdateHeader,
    TuplePlan, LAYOUT_VERSION, MAX_NEGATIVES, MAX_POSITIVES, MAX_UPDATE_ROWS, NO_IMAGE, PLAN_LAST_IN_BATCH,
    PLAN_LAST_IN_WINDOW,
};
use quarry_store::{BuildOptions, Codec, EncodeOptions, Store};
use quarry_world::{World, WorldConfig};
use rand::{Rng, SeedableRng};

fn store(dir: &std::path::Path) -> Store {
    World::generate(WorldConfig::new(3, 300))
        .write_store(
            dir,
            BuildOptions {
                encode: EncodeOptions { codec: Codec::Jpeg, ..Default::default() },
                metadata_only: false,
                source: "hostile test".into(),
            },
            false,
            &|_, _| {},
        )
        .unwrap();
    // SAFETY: the test's own store.
    unsafe { Store::open(dir) }.unwrap()
}

fn run_id(name: &str) -> String {
    format!("hostile-{}-{name}", std::process::id())
}

/// A valid plan of image ids below 10.
fn plan(index: u64, batch: u64, last: bool) -> TuplePlan {
    let mut p = TuplePlan::skip(0, index, batch);
    p.flags = if last { PLAN_LAST_IN_BATCH } else { 0 };
    (p.n_positives, p.n_negatives, p.anchor) = (2, 2, index % 10);
    p.positives[..2].copy_from_slice(&[1, 2]);
    p.negatives[..2].copy_from_slice(&[3, 4]);
    p
}

/// Malformed plans: counts beyond their arrays, ids outside the store, nonsense distances,
/// and plans of random bytes.
fn bad_plans(rng: &mut rand_chacha::ChaCha8Rng) -> Vec<TuplePlan> {
    let mut v = Vec::new();
    let mut p = plan(0, 0, false);
    p.n_positives = 255;
    v.push(p);
    let mut p = plan(0, 0, false);
    p.n_negatives = (MAX_NEGATIVES + 1) as u8;
    v.push(p);
    let mut p = plan(0, 0, false);
    p.negatives[1] = 1 << 40;
    v.push(p);
    let mut p = plan(0, 0, false);
    p.anchor = NO_IMAGE;
    v.push(p);
    let mut p = plan(0, 0, false);
    p.pos_dist_m[0] = f32::NAN;
    v.push(p);
    for _ in 0..20 {
        let mut p = plan(0, 0, false);
        (p.n_positives, p.n_negatives, p.has_other) = (rng.random(), rng.random(), rng.random());
        p.anchor = rng.random();
        p.positives = [rng.random(); MAX_POSITIVES];
        v.push(p);
    }
    // A plan of another message layout (a miner of another build): refused, not fatal.
    let mut p = plan(0, 0, false);
    p.layout_version = LAYOUT_VERSION + 1;
    v.push(p);
    v.retain(|p| p.check(300).is_err());
    v
}

/// One decoder of one miner, 1 tuple a step, 4 steps, over the store `dir/s`.
fn decoder_config(dir: &std::path::Path, run: &str) -> quarry_decoder::DecoderConfig {
    quarry_decoder::DecoderConfig {
        ranks: 1,
        nodes: 1,
        node: 0,
        done_ranks: Vec::new(),
        store: dir.join("s"),
        run_id: run.to_string(),
        worker: 0,
        workers: 1,
        miners: 1,
        tuples_per_step: 1,
        steps: 4,
        prefetch: 4,
        size: None,
        start: (0, 0),
        publish_from: 0,
        augment: 0.0,
        clutter: 0.0,
        fog: 0.0,
        fog_density: 1.0,
        read_ahead: true,
    }
}

#[test]
fn a_decoder_stops_at_a_gap_in_a_batch_s_plans_instead_of_shifting_its_steps() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let run = run_id("gap");
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        let decoder = s.spawn(|| quarry_decoder::run(&decoder_config(tmp.path(), &run), &stop));
        let node = quarry_ipc::node("gap-miner").unwrap();
        let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&run, 0), plans_qos(1)).unwrap();
        let rx: SliceReceiver<BatchHeader> =
            SliceReceiver::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4)).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        // Plan 2 lost on the way: the decoder must not make plan 3 the third step.
        for i in [0, 1, 3] {
            tx.send(plan(i, 0, i == 3)).unwrap();
        }
        let mut steps = Vec::new();
        while let Some(step) = rx.recv_with(Duration::from_secs(5), |h, _| h.step).unwrap() {
            steps.push(step);
        }
        drop(rx);
        let e = decoder.join().unwrap().expect_err("a gap is an error");
        assert_eq!(steps, vec![0, 1], "the steps before the gap went out");
        assert!(e.to_string().contains("gap") && e.to_string().contains("index 2 was due"), "{e}");
    });
    drop(st);
}

#[test]
fn a_decoder_waiting_for_its_trainer_loses_no_plan_of_a_miner_that_started_after_it() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let _st = store(&tmp.path().join("s"));
    let run = run_id("late-miner");
    let stop = AtomicBool::new(false);
    // Decoder 0 of 2 builds steps 0 and 2; the test stands in for decoder 1 (it drains its
    // copy of the plans), for the miner and, late, for the trainer.
    let cfg = quarry_decoder::DecoderConfig { workers: 2, ..decoder_config(tmp.path(), &run) };
    let per = quarry_proto::PLANS_PER_BATCH;
    let drained = AtomicBool::new(false);
    std::thread::scope(|s| {
        let decoder = s.spawn(|| quarry_decoder::run(&cfg, &stop));
        // The decoder is up before the miner, as when the launcher starts it first (the order in
        // which a decoder that subscribed at once lost plans; the fixed one waits for the miner).
        std::thread::sleep(Duration::from_millis(300));
        s.spawn(|| {
            let node = quarry_ipc::node("other-decoder").unwrap();
            let other: quarry_ipc::Receiver<TuplePlan> =
                quarry_ipc::Receiver::open(&node, &plan_service(&run, 0), plans_qos(2)).unwrap();
            while !drained.load(Ordering::Relaxed) {
                let _ = other.recv_timeout(Duration::from_millis(20));
            }
        });
        // Three batches of plans, more than a plan queue holds (1024), while the decoder still
        // waits for its trainer; the steps' tuples come last, in batch 2.
        let miner = s.spawn(|| {
            let node = quarry_ipc::node("late-miner").unwrap();
            let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&run, 0), plans_qos(2)).unwrap();
            tx.wait_for_subscribers(2, Duration::from_secs(30)).unwrap();
            for i in 0..3 * per {
                let mut p = if (2 * per..2 * per + 4).contains(&i) {
                    plan(i, i / per, false)
                } else {
                    TuplePlan::skip(0, i, i / per)
                };
                if (i + 1) % per == 0 {
                    p.flags |= PLAN_LAST_IN_BATCH;
                }
                if tx.send(p).unwrap() == 0 {
                    break;
                }
            }
        });
        std::thread::sleep(Duration::from_millis(500));
        let node = quarry_ipc::node("late-trainer").unwrap();
        let rx: SliceReceiver<BatchHeader> =
            SliceReceiver::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4)).unwrap();
        let mut steps = Vec::new();
        while steps.len() < 2 {
            match rx.recv_with(Duration::from_secs(5), |h, _| h.step).unwrap() {
                Some(step) => steps.push(step),
                None => break,
            }
        }
        // The decoder leaves once its trainer has gone; the miner's last plans then go to the
        // stand-in alone.
        drop(rx);
        stop.store(true, Ordering::Relaxed);
        miner.join().unwrap();
        drained.store(true, Ordering::Relaxed);
        let report = decoder.join().unwrap();
        assert_eq!(steps, vec![0, 2], "every plan reached the decoder");
        report.expect("the decoder ends well");
    });
}

#[test]
fn a_decoder_never_builds_a_step_across_paper_windows_and_says_where_each_window_starts() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let run = run_id("windows");
    let stop = AtomicBool::new(false);
    let cfg = quarry_decoder::DecoderConfig { tuples_per_step: 2, steps: 4, ..decoder_config(tmp.path(), &run) };
    std::thread::scope(|s| {
        let node = quarry_ipc::node("windows-miner").unwrap();
        let beats: quarry_ipc::Receiver<Control> =
            quarry_ipc::Receiver::open(&node, &control_service(&run), control_qos()).unwrap();
        let decoder = s.spawn(|| quarry_decoder::run(&cfg, &stop));
        let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&run, 0), plans_qos(1)).unwrap();
        let rx: SliceReceiver<BatchHeader> =
            SliceReceiver::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4)).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        // Window 0 has three tuples (its third cannot fill a step with the next window's
        // first), window 1 four.
        for i in 0..7u64 {
            let mut p = plan(i, 0, i == 6);
            p.window = u64::from(i >= 3);
            if i == 2 || i == 6 {
                p.flags |= PLAN_LAST_IN_WINDOW;
            }
            tx.send(p).unwrap();
        }
        let mut steps = Vec::new();
        while steps.len() < 3 {
            let got = rx.recv_with(Duration::from_secs(30), |h, _| (h.step, h.ids[0], h.ids[5])).unwrap();
            steps.push(got.expect("a batch"));
        }
        // Anchors are plan index % 10; a tuple is 5 images, so ids[5] is the second anchor.
        assert_eq!(steps, vec![(0, 0, 1), (1, 3, 4), (2, 5, 6)], "window 0's third tuple was dropped");
        // Read while the decoder is up (a sample lives in its sender's memory).
        let mut starts = Vec::new();
        let t = std::time::Instant::now();
        while starts.len() < 2 && t.elapsed() < Duration::from_secs(10) {
            if let Some(c) = beats.recv_timeout(Duration::from_millis(100)).unwrap() {
                if c.process == quarry_proto::process::DECODER && c.window != quarry_proto::NO_WINDOW {
                    starts.push((c.window, c.window_step));
                    starts.dedup();
                }
            }
        }
        assert_eq!(starts, vec![(1, 1), (2, 3)], "window 1's tuples start at step 1, window 2's at step 3");
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        decoder.join().unwrap().unwrap();
    });
    drop(st);
}

#[test]
fn a_decoder_refuses_malformed_plans_and_decodes_the_valid_ones() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let run = run_id("decoder");
    let stop = AtomicBool::new(false);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let bad = bad_plans(&mut rng);
    assert!(bad.len() > 20);
    std::thread::scope(|s| {
        let decoder = s.spawn(|| quarry_decoder::run(&decoder_config(tmp.path(), &run), &stop));
        let node = quarry_ipc::node("hostile-miner").unwrap();
        let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&run, 0), plans_qos(1)).unwrap();
        let rx: SliceReceiver<BatchHeader> =
            SliceReceiver::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4)).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        // Malformed plans interleaved with three valid ones; the fourth valid one comes last, so
        // the decoder reads every malformed plan before its last step.
        for (k, b) in bad.iter().enumerate() {
            tx.send(*b).unwrap();
            if k % 8 == 0 && k / 8 < 3 {
                tx.send(plan((k / 8) as u64, 0, false)).unwrap();
            }
        }
        tx.send(plan(3, 0, true)).unwrap();
        let mut steps = Vec::new();
        while steps.len() < 4 {
            let got = rx.recv_with(Duration::from_secs(30), |h, px| (h.step, h.n_images, px.len())).unwrap();
            steps.push(got.expect("a batch"));
        }
        assert_eq!(steps.iter().map(|s| s.0).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
        assert!(steps.iter().all(|s| s.1 == 5));
        // The decoder lingers until its consumer has gone.
        drop(rx);
        let r = decoder.join().unwrap().unwrap();
        assert_eq!(r.rejected, bad.len() as u64, "every malformed plan refused and counted");
        assert_eq!(r.batches, 4);
    });
    drop(st);
}

fn header(step: u64, n: u32, per: u32, (w, h): (u32, u32)) -> BatchHeader {
    let mut hd = BatchHeader {
        step,
        n_images: n,
        n_tuples: n / per.max(1),
        images_per_tuple: per,
        width: w,
        height: h,
        ..Default::default()
    };
    for k in 0..n as usize {
        hd.ids[k.min(63)] = k as u64 % 10;
        hd.roles[k.min(63)] = if k % per.max(1) as usize == 0 { role::ANCHOR } else { role::NEGATIVE };
    }
    hd
}

/// One null trainer of `steps` steps reading decoder 0 of run `run` over the store in `dir`/s.
fn null_trainer(dir: &std::path::Path, run: &str, steps: u64) -> quarry_null_trainer::TrainerConfig {
    quarry_null_trainer::TrainerConfig {
        input: quarry_ipc::StepInput {
            store: dir.join("s"),
            run_id: run.to_string(),
            decoders: 1,
            steps,
            prefetch: 4,
            timeout_s: 60,
            rank: 0,
            ranks: 1,
            nodes: 1,
        },
        step_time: Duration::ZERO,
        feature_dim: None,
    }
}

#[test]
fn a_trainer_refuses_malformed_batches_and_trains_on_the_valid_ones() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let e = st.entry(0).unwrap();
    let (w, h) = (e.width as u32, e.height as u32);
    let run = run_id("trainer");
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        let trainer = s.spawn(|| quarry_null_trainer::run(&null_trainer(tmp.path(), &run, 2), &stop));
        let node = quarry_ipc::node("hostile-decoder").unwrap();
        let tx: SliceSender<BatchHeader> =
            SliceSender::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4), 4 * (w * h * 3) as usize)
                .unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        let one = (w * h * 3) as usize;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        // (header, payload length): huge counts, wrong lengths, ids outside the store, tuples
        // without an anchor first, sizes whose product overflows, and random bytes.
        let mut bad: Vec<(BatchHeader, usize)> = vec![
            (header(0, 1000, 2, (w, h)), 2 * one),
            (header(0, 2, 2, (w, h)), 2 * one - 1),
            (header(0, 2, 0, (w, h)), 2 * one),
            (header(0, 2, 3, (w, h)), 2 * one),
            (
                {
                    let mut x = header(0, 2, 2, (w, h));
                    x.ids[1] = 1 << 50;
                    x
                },
                2 * one,
            ),
            (
                {
                    let mut x = header(0, 2, 2, (w, h));
                    x.roles[0] = role::POSITIVE;
                    x
                },
                2 * one,
            ),
            (header(0, 2, 2, (u32::MAX, u32::MAX)), 2 * one),
            // A decoder of another build: refused, the trainer waits on.
            (BatchHeader { layout_version: LAYOUT_VERSION + 1, ..header(0, 2, 2, (w, h)) }, 2 * one),
            (
                {
                    let mut x = header(0, 2, 2, (w, h));
                    x.n_tuples = 7;
                    x
                },
                2 * one,
            ),
        ];
        for _ in 0..20 {
            let mut x = header(0, rng.random_range(0..200), rng.random_range(0..70), (rng.random(), rng.random()));
            x.ids = [rng.random(); 64];
            bad.push((x, rng.random_range(0..4 * one)));
        }
        bad.retain(|(x, len)| x.check(*len, st.len() as u64).is_err());
        for (x, len) in &bad {
            tx.send_with(*len, |hd, px| {
                *hd = *x;
                px.iter_mut().for_each(|b| *b = 7);
            })
            .unwrap();
        }
        for step in 0..2 {
            tx.send_with(2 * one, |hd, px| {
                *hd = header(step, 2, 2, (w, h));
                hd.pixel_checksum = quarry_proto::pixel_checksum(px);
            })
            .unwrap();
        }
        let r = trainer.join().unwrap().unwrap();
        assert_eq!(r.steps, 2, "the valid batches were trained on");
        assert_eq!(r.rejected, bad.len() as u64, "every malformed batch refused and counted");
        tx.linger(&AtomicBool::new(true));
    });
}

#[test]
fn a_trainer_that_misses_a_step_asks_for_it_again_instead_of_failing() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let e = st.entry(0).unwrap();
    let (w, h) = (e.width as u32, e.height as u32);
    let run = run_id("lost-step");
    let stop = AtomicBool::new(false);
    // The launcher's side: the control service, where the trainer asks for the lost step.
    let launcher = quarry_ipc::node("hostile-launcher").unwrap();
    let control: quarry_ipc::Receiver<quarry_proto::Control> =
        quarry_ipc::Receiver::open(&launcher, &quarry_proto::control_service(&run), quarry_ipc::control_qos()).unwrap();
    std::thread::scope(|s| {
        let trainer = s.spawn(|| quarry_null_trainer::run(&null_trainer(tmp.path(), &run, 3), &stop));
        let node = quarry_ipc::node("hostile-decoder").unwrap();
        let one = (w * h * 3) as usize;
        let tx: SliceSender<BatchHeader> =
            SliceSender::open_slice(&node, &batch_service(&run, 0, 0), batches_qos(4), 4 * one).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        let send = |step: u64| {
            tx.send_with(2 * one, |hd, px| {
                *hd = header(step, 2, 2, (w, h));
                hd.pixel_checksum = quarry_proto::pixel_checksum(px);
            })
            .unwrap()
        };
        // Step 1 is lost on the way: 0, then 2.
        send(0);
        send(2);
        let t = std::time::Instant::now();
        let asked = loop {
            assert!(t.elapsed() < Duration::from_secs(30), "the trainer never asked for the lost step");
            match control.recv_timeout(Duration::from_millis(100)).unwrap() {
                Some(c) if c.kind == quarry_proto::control::RESYNC => break c,
                _ => {}
            }
        };
        assert_eq!((asked.process, asked.step), (quarry_proto::process::TRAINER, 1), "it asks for step 1");
        // What a restarted data plane does: everything from the trainer's position again.
        send(1);
        send(2);
        let r = trainer.join().unwrap().expect("the trainer finishes instead of failing on the gap");
        assert_eq!(r.trained, [0, 1, 2]);
        tx.linger(&AtomicBool::new(true));
    });
}

#[test]
fn ranks_ahead_of_a_data_plane_restart_drop_its_re_sent_steps_instead_of_waiting_on_each_other() {
    // Three decoders feed both ranks. A data plane restarted at an old position (the slowest
    // rank's heartbeat lags the steps it has trained) sends every step since then again: each
    // rank's duplicates must not fill its queue of a decoder it is not reading, or that decoder
    // blocks before the step the other rank waits for (rank 0 on decoder 0, held by rank 1's
    // full queue; rank 1 on decoder 1, held by rank 0's).
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let e = st.entry(0).unwrap();
    let (w, h) = (e.width as u32, e.height as u32);
    let one = (w * h * 3) as usize;
    let run = run_id("ranks-restart");
    let (decoders, ranks, steps, before_restart) = (3usize, 2usize, 72u64, 48u64);
    let stop = AtomicBool::new(false);
    let config = |rank: usize| {
        let mut c = null_trainer(tmp.path(), &run, steps);
        (c.input.decoders, c.input.ranks, c.input.rank, c.input.prefetch, c.input.timeout_s) =
            (decoders, ranks, rank, 2, 20);
        c
    };
    let routing = quarry_ipc::Routing::local(decoders, ranks);
    std::thread::scope(|s| {
        let trainers: Vec<_> = (0..ranks)
            .map(|r| {
                let (c, stop) = (config(r), &stop);
                s.spawn(move || quarry_null_trainer::run(&c, stop))
            })
            .collect();
        for j in 0..decoders {
            let run = &run;
            s.spawn(move || {
                let node = quarry_ipc::node(&format!("hostile-decoder-{j}")).unwrap();
                let txs: Vec<SliceSender<BatchHeader>> = (0..ranks)
                    .map(|r| {
                        SliceSender::open_slice(&node, &batch_service(run, j, r), batches_qos(2), 2 * one).unwrap()
                    })
                    .collect();
                for tx in &txs {
                    tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
                }
                // The steps up to the restart, then all of them again from step 0.
                for step in (0..before_restart).chain(0..steps).filter(|&s| routing.decoder(s) == j) {
                    txs[routing.rank(step)]
                        .send_with(2 * one, |hd, px| {
                            *hd = header(step, 2, 2, (w, h));
                            hd.pixel_checksum = quarry_proto::pixel_checksum(px);
                        })
                        .unwrap();
                }
            });
        }
        let reports: Vec<_> =
            trainers.into_iter().map(|t| t.join().unwrap().expect("every rank gets its steps")).collect();
        for (r, report) in reports.iter().enumerate() {
            let want: Vec<u64> = (0..steps).filter(|s| routing.rank(*s) == r).collect();
            assert_eq!(report.trained, want, "rank {r} trains its steps once, in order");
        }
        let dropped: u64 = reports.iter().map(|r| r.duplicates).sum();
        assert_eq!(dropped, before_restart, "every re-sent step a rank had was dropped");
    });
}

#[test]
fn a_feature_cache_refuses_malformed_updates_and_applies_the_valid_ones() {
    quarry_ipc::quiet_logs();
    let tmp = tempfile::tempdir().unwrap();
    let st = store(&tmp.path().join("s"));
    let geo = quarry_geo::GeoIndex::from_store(&st, quarry_store::Split::Train).unwrap();
    let run = run_id("cache");
    let stop = AtomicBool::new(false);
    let shared = tmp.path().join("f.shm");
    let d = 8usize;
    std::thread::scope(|s| {
        let cache = s.spawn(|| {
            let cfg = quarry_feature_cache::CacheConfig {
                store: tmp.path().join("s"),
                run_id: run.clone(),
                dim: d,
                shared: shared.clone(),
                snapshot: None,
                snapshot_every: Duration::from_secs(60),
                policy: quarry_feature_cache::Policy::Trainer,
                refreshers: 0,
                max_age: None,
                seed: 1,
                anchors: quarry_geo::EpochMode::ReferenceMetre,
                tuples_per_step: 2,
                paper_refresh_steps: 125,
                start: Default::default(),
                max_lead_steps: 512,
                refresh_margin: 2.0,
            };
            quarry_feature_cache::run(&cfg, &stop)
        });
        let node = quarry_ipc::node("hostile-trainer").unwrap();
        let tx: SliceSender<FeatureUpdateHeader> =
            SliceSender::open_slice(&node, &features_service(&run), features_qos(), 4 * MAX_UPDATE_ROWS * d * 2)
                .unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(30)).unwrap();
        let send = |h: FeatureUpdateHeader, len: usize, value: f32| {
            tx.send_with(len, |hd, px| {
                *hd = h;
                for b in px.chunks_exact_mut(2) {
                    b.copy_from_slice(&half::f16::from_f32(value).to_le_bytes());
                }
            })
            .unwrap();
        };
        let good = |step: u64| {
            let mut h = FeatureUpdateHeader { n_rows: 2, dim: d as u32, step, ..Default::default() };
            h.ids[..2].copy_from_slice(&[geo.image_id(0), geo.image_id(5)]);
            h
        };
        let bad = [
            (FeatureUpdateHeader { n_rows: u32::MAX, ..good(1) }, 2 * d * 2),
            (FeatureUpdateHeader { dim: 3, ..good(1) }, 2 * d * 2),
            (FeatureUpdateHeader { dim: u32::MAX, ..good(1) }, 2 * d * 2),
            (good(1), 2 * d * 2 - 2),
            (good(1), 4 * MAX_UPDATE_ROWS * d * 2),
            (FeatureUpdateHeader { step: u64::MAX, ..good(1) }, 2 * d * 2),
            // A far-future stamp (the trainer is at step 0, the allowed lead 512 steps).
            (FeatureUpdateHeader { step: 1_000_000, ..good(1) }, 2 * d * 2),
            // Another message layout (a peer of another build): refused, the cache goes on.
            (FeatureUpdateHeader { layout_version: LAYOUT_VERSION + 1, ..good(1) }, 2 * d * 2),
        ];
        for (h, len) in bad {
            send(h, len, 0.5);
        }
        send(good(7), 2 * d * 2, 0.25);
        let m = loop {
            // SAFETY: the cache's own file, opened read-only; it is never truncated.
            if let Ok(m) = unsafe { quarry_features::SharedCache::open(&shared, false) } {
                if m.step(5) == 7 {
                    break m;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut row = vec![half::f16::ZERO; d];
        assert_eq!(m.read_row(0, &mut row).unwrap().step, 7);
        assert!(row.iter().all(|v| v.to_f32() == 0.25), "only the valid update landed");
        stop.store(true, Ordering::SeqCst);
        let r = cache.join().unwrap().unwrap();
        assert_eq!((r.refused, r.future, r.updates), (8, 1, 1), "{r:?}");
        assert_eq!(m.newest_step(), 7, "the refused stamp left no trace");
    });
}
