//! Channels between two threads, each with its own node (as two processes would have).

use std::time::Duration;

use quarry_proto::{
    pixel_checksum, service_name, BatchHeader, TuplePlan, LAYOUT_VERSION, MAX_NEGATIVES, MAX_POSITIVES, NO_IMAGE,
};

use super::*;

fn unique(test: &str) -> String {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    format!("test-{}-{test}-{t}", std::process::id())
}

fn plan(i: u64) -> TuplePlan {
    TuplePlan {
        layout_version: LAYOUT_VERSION,
        n_positives: 12,
        n_negatives: 12,
        has_other: 0,
        flags: 0,
        hard_wanted: 12,
        hard_found: 12,
        reserved: [0; 6],
        epoch: 0,
        index: i,
        batch: i / 8,
        oldest_row_step: 3,
        train_step_bound: 9,
        window: quarry_proto::NO_WINDOW,
        cache_version: 7,
        anchor: i * 3,
        positives: [i; MAX_POSITIVES],
        negatives: [NO_IMAGE; MAX_NEGATIVES],
        other_negative: NO_IMAGE,
        pos_dist_m: [1.5; MAX_POSITIVES],
    }
}

#[test]
fn a_slow_consumer_slows_the_producer_and_loses_nothing() {
    quiet_logs();
    let name = service_name(&unique("plans"), quarry_proto::SERVICE_PLANS);
    let qos = Qos { depth: 2, ..Qos::default() };
    let node = node("consumer").unwrap();
    let rx: Receiver<TuplePlan> = Receiver::open(&node, &name, qos).unwrap();
    let producer_name = name.clone();
    let producer = std::thread::spawn(move || {
        let node = super::node("producer").unwrap();
        let tx: Sender<TuplePlan> = Sender::open(&node, &producer_name, qos).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(10)).unwrap();
        for i in 0..300 {
            assert_eq!(tx.send(plan(i)).unwrap(), 1);
        }
    });
    for i in 0..300 {
        if i % 50 == 0 {
            std::thread::sleep(Duration::from_millis(20)); // the producer must wait, not drop
        }
        let p = rx.recv_timeout(Duration::from_secs(10)).unwrap().expect("a plan within the timeout");
        assert_eq!(p.index, i, "in order, none lost");
        assert_eq!(p.anchor, i * 3);
    }
    producer.join().unwrap();
    assert!(rx.recv_timeout(Duration::from_millis(50)).unwrap().is_none());
}

#[test]
fn a_consumer_opened_before_its_producer_loses_what_overflows_its_queue_one_opened_after_loses_nothing() {
    quiet_logs();
    let name = service_name(&unique("early"), quarry_proto::SERVICE_PLANS);
    let qos = Qos { depth: 4, max_subscribers: 2, ..Qos::default() };
    let node = node("decoders").unwrap();
    // Exists before the producer and does not receive while it sends (a decoder waiting for its
    // trainer while the miner mines).
    let early: Receiver<TuplePlan> = Receiver::open(&node, &name, qos).unwrap();
    let miner = super::node("miner").unwrap();
    let tx: Sender<TuplePlan> = Sender::open(&miner, &name, qos).unwrap();
    let late = Receiver::<TuplePlan>::open_after_producer(&node, &name, qos, Duration::from_secs(5)).unwrap();
    tx.wait_for_subscribers(2, Duration::from_secs(5)).unwrap();
    for i in 0..10 {
        assert_eq!(tx.send(plan(i)).unwrap(), if i < 4 { 2 } else { 1 }, "message {i}");
        assert_eq!(late.recv_timeout(Duration::from_secs(5)).unwrap().map(|p| p.index), Some(i));
    }
    // iceoryx2 connects a consumer to a newer producer on its next receive; until then a full
    // queue drops the producer's messages for it and counts them delivered to the other one.
    let got: Vec<u64> =
        std::iter::from_fn(|| early.recv_timeout(Duration::from_millis(50)).unwrap().map(|p| p.index)).collect();
    assert_eq!(got, vec![0, 1, 2, 3]);
}

#[test]
fn slices_are_written_in_place_and_arrive_intact() {
    quiet_logs();
    let name = service_name(&unique("batches"), quarry_proto::SERVICE_BATCHES);
    let len = 50 * 240 * 180 * 3;
    let qos = Qos { depth: 2, ..Qos::default() };
    let node = node("trainer").unwrap();
    let rx: SliceReceiver<BatchHeader> = SliceReceiver::open_slice(&node, &name, qos).unwrap();
    let producer_name = name.clone();
    let producer = std::thread::spawn(move || {
        let node = super::node("decoder").unwrap();
        let tx: SliceSender<BatchHeader> = SliceSender::open_slice(&node, &producer_name, qos, len).unwrap();
        tx.wait_for_subscribers(1, Duration::from_secs(10)).unwrap();
        for step in 0..4u64 {
            tx.send_with(len, |h, px| {
                for (k, b) in px.iter_mut().enumerate() {
                    *b = (k as u64 * 7 + step) as u8;
                }
                h.step = step;
                h.n_images = 50;
                h.pixel_checksum = pixel_checksum(px);
            })
            .unwrap();
        }
    });
    for step in 0..4u64 {
        let ok = rx
            .recv_with(Duration::from_secs(10), |h, px| {
                assert_eq!(h.layout_version, LAYOUT_VERSION);
                assert_eq!((h.step, h.n_images, px.len()), (step, 50, len));
                pixel_checksum(px) == h.pixel_checksum
            })
            .unwrap()
            .expect("a batch within the timeout");
        assert!(ok, "pixel checksum of batch {step}");
    }
    producer.join().unwrap();
}

#[test]
fn a_missing_peer_is_a_clear_error() {
    quiet_logs();
    let name = service_name(&unique("lonely"), quarry_proto::SERVICE_PLANS);
    let node = node("lonely").unwrap();
    let tx: Sender<TuplePlan> = Sender::open(&node, &name, Qos::default()).unwrap();
    let e = tx.wait_for_subscribers(1, Duration::from_millis(100)).unwrap_err().to_string();
    assert!(e.contains(&name) && e.contains("is the peer process running"), "{e}");
}

#[test]
fn a_wait_of_under_a_microsecond_ends_instead_of_blocking_until_the_next_message() {
    let name = service_name(&unique("sub-us"), quarry_proto::SERVICE_PLANS);
    // The receiver's port stays on its thread; a wait that never ends is told by the watchdog.
    let (done, took) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let node = node("waiter").unwrap();
        let rx: Receiver<TuplePlan> = Receiver::open(&node, &name, Qos::default()).unwrap();
        for left in [Duration::from_nanos(1), Duration::from_nanos(999), Duration::ZERO] {
            let t = std::time::Instant::now();
            wait_slice(&rx.listener, left).unwrap();
            let _ = done.send((left, t.elapsed()));
        }
    });
    for _ in 0..3 {
        let (left, t) =
            took.recv_timeout(Duration::from_secs(5)).expect("a sub-microsecond wait blocked (no timeout at all)");
        assert!(t >= MIN_WAIT && t < Duration::from_secs(1), "{left:?} waited {t:?}");
    }
}

/// Heartbeats of `pid` on run `run`'s control service received during `f`.
fn beats_during(run: &str, f: impl FnOnce()) -> usize {
    let node = node("launcher").unwrap();
    let rx: Receiver<Control> = Receiver::open(&node, &control_service(run), control_qos()).unwrap();
    f();
    std::iter::from_fn(|| rx.recv_timeout(Duration::ZERO).unwrap())
        .filter(|c| c.pid == std::process::id() && c.kind == control::HEARTBEAT)
        .count()
}

#[test]
fn long_work_beats_while_it_runs_and_a_pulse_beats_for_code_that_cannot() {
    quiet_logs();
    let run = unique("beats");
    let t = std::thread::spawn(move || {
        let node = node("worker").unwrap();
        let mut hb = Heartbeat::open(&node, &run, quarry_proto::process::MINER, 0).unwrap();
        hb.now(control::HEARTBEAT, |c| c.step = 7);
        // Without the helper a 1.2 s piece of work sends nothing: a launcher with hang_s = 1
        // would kill a busy miner.
        let silent = beats_during(&run, || std::thread::sleep(Duration::from_millis(1200)));
        let beating = beats_during(&run, || while_beating(|| std::thread::sleep(Duration::from_millis(1200))));
        assert_eq!(while_beating(|| 6 * 7), 42, "the work's result comes back");
        drop(hb);
        // A pulsed heartbeat resends the last one from its own thread, and stops when dropped.
        let mut hb = Heartbeat::open_pulsed(&node, &run, quarry_proto::process::TRAINER, 0).unwrap();
        hb.now(control::HEARTBEAT, |c| c.step = 9);
        let pulsed = beats_during(&run, || std::thread::sleep(Duration::from_millis(1200)));
        drop(hb);
        let after = beats_during(&run, || std::thread::sleep(Duration::from_millis(500)));
        (silent, beating, pulsed, after)
    });
    let (silent, beating, pulsed, after) = t.join().unwrap();
    assert_eq!(silent, 0);
    assert!(beating >= 3, "{beating} heartbeats in 1.2 s of work");
    assert!(pulsed >= 3, "{pulsed} heartbeats from the pulse");
    assert_eq!(after, 0, "a dropped pulse sends no more");
}
