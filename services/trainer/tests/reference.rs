//! The trainer against independent computations in the project's python torch venv (the Python
//! client's losses module among them)
//! (`$HOME/.cache/quarry/venv`, made by `.ci/setup`): every loss and its gradient on random and
//! degenerate tuples, and a random torchvision VGG16 loaded by name and run on the same input.
//! Plus checkpoints: a resumed run equals an uninterrupted one; a damaged checkpoint is a clear
//! error and the older one stays.

use std::path::{Path, PathBuf};
use std::process::Command;

use tch::{Device, Kind, Tensor};

use quarry_trainer::{loss, Arch, Layout, LossConfig, LossKind, Network, TrainSetup, Trainer, Tuples, VolumeForm};

/// libtorch's random generator is process-global: tests that seed it and draw from it must not
/// interleave (the resume test would see another test's draws between its seed and its init).
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn python() -> PathBuf {
    let p = std::env::var_os("QUARRY_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(&std::env::var("HOME").expect("HOME")).join(".cache/quarry/venv/bin/python"));
    assert!(p.exists(), "{} not found: run `bash .ci/setup` (it installs the python torch venv)", p.display());
    p
}

fn script(name: &str) -> PathBuf {
    // The run-time variable: cargo hashes path packages relative to the workspace, so a clone
    // moved to another path can reuse a test binary whose compile-time value names the old one.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("tests/py")
        .join(name)
}

fn run_python(args: &[&Path]) {
    let out = Command::new(python()).args(args).output().expect("python runs");
    assert!(out.status.success(), "python {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

fn unit(x: Tensor) -> Tensor {
    &x / x.norm_scalaropt_dim(2, [-1i64], true)
}

/// Random unit descriptors for `t` tuples (f64); `degenerate` makes equal rows and a
/// rank-deficient P − a (all positives on two directions, one negative repeated).
fn tuples(t: i64, p: i64, n: i64, d: i64, seed: i64, degenerate: bool) -> [(String, Tensor); 5] {
    tch::manual_seed(seed);
    let o = |s: &[i64]| Tensor::randn(s, (Kind::Double, Device::Cpu));
    let a = unit(o(&[t, d]));
    let mut pp = unit(o(&[t, p, d]));
    let nn = unit(o(&[t, n, d]));
    if degenerate {
        // Positives alternate between two rows: rank(P − a) <= 2 < r = 10. Negatives 0 and 1
        // are equal, and positive 0 equals the anchor.
        let two = pp.narrow(1, 0, 2).repeat([1, p / 2, 1]);
        pp = two.copy();
        pp.select(1, 0).copy_(&a);
        let first = nn.select(1, 0).copy();
        nn.select(1, 1).copy_(&first);
    }
    let other = unit(o(&[t, d]));
    let dist = Tensor::rand([t, p], (Kind::Double, Device::Cpu)) * 10.0;
    [("a".into(), a), ("p".into(), pp), ("n".into(), nn), ("o".into(), other), ("dist".into(), dist)]
}

fn python_losses(inputs: &[(String, Tensor)]) -> std::collections::HashMap<String, Tensor> {
    let tmp = tempfile::tempdir().unwrap();
    let (i, o) = (tmp.path().join("in.safetensors"), tmp.path().join("out.safetensors"));
    let refs: Vec<(&str, &Tensor)> = inputs.iter().map(|(k, t)| (k.as_str(), t)).collect();
    Tensor::write_safetensors(&refs, &i).unwrap();
    // The Python client's losses module, run as a script on the same tuples.
    let losses = script("../../../../shared/python/python/quarry/losses.py");
    run_python(&[&losses, &i, &o]);
    Tensor::read_safetensors(&o).unwrap().into_iter().collect()
}

fn check_losses(inputs: [(String, Tensor); 5], what: &str) {
    let want = python_losses(&inputs);
    let get = |k: &str| inputs.iter().find(|(n, _)| n == k).unwrap().1.shallow_clone();
    let mut cases: Vec<(String, LossKind, LossConfig)> =
        LossKind::ALL.iter().map(|&k| (k.name().to_string(), k, LossConfig::default())).collect();
    for (name, form) in [("volume-log", VolumeForm::Log), ("volume-hinged", VolumeForm::Hinged)] {
        cases.push((name.into(), LossKind::Volume, LossConfig { volume_form: form, ..LossConfig::default() }));
    }
    let log = LossConfig { volume_form: VolumeForm::Log, ..LossConfig::default() };
    cases.push(("volume-triplet-log".into(), LossKind::VolumeTriplet, log));
    cases.push(("volume-ratio-log".into(), LossKind::VolumeRatio, log));
    for (name, kind, cfg) in cases {
        // Fresh leaves per case, so gradients do not accumulate across losses.
        let xs: Vec<Tensor> = ["a", "p", "n", "o"].iter().map(|k| get(k).copy().set_requires_grad(true)).collect();
        let dist = get("dist");
        let t = Tuples { a: &xs[0], p: &xs[1], n: &xs[2], o: Some(&xs[3]), dist_m: &dist, distinct_p: None };
        let l = loss::loss(kind, &t, &cfg);
        l.backward();
        let (got, exp) = (l.double_value(&[]), want[&format!("{name}.value")].double_value(&[0]));
        assert!((got - exp).abs() <= 1e-9 * exp.abs().max(1.0), "{what} {name}: loss {got} vs python {exp}");
        for (k, x) in ["a", "p", "n", "o"].iter().zip(&xs) {
            let g = x.grad();
            let g = if g.defined() { g } else { x.zeros_like() };
            let e = &want[&format!("{name}.grad_{k}")];
            let err = (&g - e).abs().max().double_value(&[]);
            let scale = e.abs().max().double_value(&[]).max(1.0);
            assert!(err <= 1e-7 * scale, "{what} {name}: gradient of {k} differs by {err} (scale {scale})");
        }
    }
}

#[test]
fn every_loss_and_gradient_matches_python_torch_on_random_tuples() {
    let _rng = rng_lock();
    check_losses(tuples(3, 12, 12, 32, 7, false), "random");
}

#[test]
fn every_loss_and_gradient_matches_python_torch_on_degenerate_tuples() {
    let _rng = rng_lock();
    check_losses(tuples(2, 12, 12, 16, 9, true), "degenerate");
}

#[test]
fn the_log_volume_loss_with_ratio_hinges_is_scale_free_and_with_plain_hinges_is_not() {
    // Features that shrink (the log volume loss lets them) must not silence the hinges.
    let _rng = rng_lock();
    let x = tuples(3, 12, 12, 32, 11, false);
    let log = LossConfig { volume_form: VolumeForm::Log, ..LossConfig::default() };
    let at = |kind: LossKind, s: f64| {
        let (a, p, n, dist) = (&x[0].1 * s, &x[1].1 * s, &x[2].1 * s, x[4].1.shallow_clone());
        let t = Tuples { a: &a, p: &p, n: &n, o: None, dist_m: &dist, distinct_p: None };
        loss::loss(kind, &t, &log).double_value(&[])
    };
    let (ratio, ratio_small) = (at(LossKind::VolumeRatio, 1.0), at(LossKind::VolumeRatio, 0.01));
    assert!(
        (ratio - ratio_small).abs() <= 1e-9 * ratio.abs().max(1.0),
        "volume-ratio: {ratio} vs {ratio_small} at 1/100 scale"
    );
    assert!(ratio > at(LossKind::Volume, 1.0) + 1e-3, "the ratio hinges are active on random tuples");
    let (plain, plain_small) = (at(LossKind::VolumeTriplet, 1.0), at(LossKind::VolumeTriplet, 0.01));
    assert!(
        (plain - plain_small).abs() > 1e-3,
        "volume-triplet's hinges scale with the features: {plain} vs {plain_small}"
    );
}

#[test]
fn a_torchvision_vgg16_loads_by_name_and_gives_the_same_conv5_3() {
    let _rng = rng_lock();
    let tmp = tempfile::tempdir().unwrap();
    run_python(&[&script("vgg16.py"), tmp.path()]);
    let mut net = Network::new(Arch::Vgg16Netvlad, Device::Cpu);
    let missing = net.load_weights(&tmp.path().join("vgg16.safetensors")).unwrap();
    assert!(
        missing.iter().all(|m| m.starts_with("netvlad.")),
        "only NetVLAD is not in torchvision's VGG16: {missing:?}"
    );
    let io: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(tmp.path().join("io.safetensors")).unwrap().into_iter().collect();
    let y = tch::no_grad(|| net.features(&io["input"]));
    assert_eq!(y.size(), io["conv5_3"].size());
    let err = (&y - &io["conv5_3"]).abs().max().double_value(&[]);
    let scale = io["conv5_3"].abs().max().double_value(&[]);
    assert!(err <= 1e-4 * scale.max(1.0), "conv5_3 differs by {err} (scale {scale})");
}

fn setup() -> TrainSetup {
    TrainSetup {
        arch: Arch::Small,
        loss: LossKind::Triplet,
        loss_cfg: LossConfig::default(),
        lr: 1e-3,
        lr_schedule: quarry_trainer::LrSchedule::Epoch { decay: 0.5, min: 0.0 },
        seed: 3,
        cache_dim: 32,
        weights: None,
        device: Device::Cpu,
    }
}

/// A deterministic batch for step `s`: 2 tuples of 1 + 3 + 3 random 36 × 48 images.
fn batch(s: u64) -> (Tensor, Layout, Tensor) {
    tch::manual_seed(1000 + s as i64);
    let images = Tensor::randint(256, [14, 36, 48, 3], (Kind::Uint8, Device::Cpu));
    let dist = Tensor::rand([2, 3], (Kind::Float, Device::Cpu)) * 10.0;
    (images, Layout { tuples: 2, positives: 3, negatives: 3, other: false }, dist)
}

fn train(tr: &mut Trainer, steps: std::ops::Range<u64>) -> Vec<f64> {
    steps
        .map(|s| {
            let (img, layout, dist) = batch(s);
            let x = tr.net.preprocess(&img);
            tr.step(&x, layout, &dist, None, s, s / 3).loss
        })
        .collect()
}

fn state(tr: &Trainer, step: u64) -> quarry_trainer::TrainState {
    quarry_trainer::TrainState {
        format: 1,
        step,
        epoch: step / 3,
        batch: 0,
        batch_first_step: 0,
        adam_t: tr.adam.t,
        lr: tr.lr_at(step, step / 3),
        seed: 3,
        arch: Arch::Small,
        loss: "triplet".into(),
        last_loss: 0.0,
        input_size: None,
    }
}

#[test]
fn a_resumed_run_gives_the_same_weights_as_an_uninterrupted_one() {
    let _rng = rng_lock();
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let mut straight = Trainer::new(setup()).unwrap();
    let l_straight = train(&mut straight, 0..6);

    let mut first = Trainer::new(setup()).unwrap();
    let mut l_resumed = train(&mut first, 0..3);
    let ckpt = quarry_trainer::checkpoint::save(tmp.path(), &first.net, &first.adam, &state(&first, 3)).unwrap();
    drop(first);
    // A different seed proves the weights come from the checkpoint, not the initialisation.
    let mut second = Trainer::new(TrainSetup { seed: 99, ..setup() }).unwrap();
    let s = quarry_trainer::checkpoint::load(
        &quarry_trainer::checkpoint::latest(tmp.path()).unwrap(),
        &mut second.net,
        &mut second.adam,
    )
    .unwrap();
    assert_eq!((s.step, ckpt.file_name().unwrap().to_str().unwrap()), (3, "step-00000003"));
    l_resumed.extend(train(&mut second, 3..6));
    assert_eq!(l_straight, l_resumed, "the same losses, step for step");
    for (name, w) in straight.net.vs.variables() {
        let v = &second.net.vs.variables()[&name];
        assert!(w.equal(v), "parameter {name} differs after resume");
    }
    assert!(l_straight.iter().all(|l| l.is_finite()));
}

#[test]
fn a_damaged_checkpoint_is_a_clear_error_and_the_older_one_stays() {
    let _rng = rng_lock();
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let mut tr = Trainer::new(setup()).unwrap();
    train(&mut tr, 0..1);
    let old = quarry_trainer::checkpoint::save(tmp.path(), &tr.net, &tr.adam, &state(&tr, 1)).unwrap();
    train(&mut tr, 1..2);
    let new = quarry_trainer::checkpoint::save(tmp.path(), &tr.net, &tr.adam, &state(&tr, 2)).unwrap();
    let w = new.join("weights.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let mut fresh = Trainer::new(setup()).unwrap();
    let err = quarry_trainer::checkpoint::load(&new, &mut fresh.net, &mut fresh.adam).unwrap_err().to_string();
    assert!(err.contains("weights.safetensors") && err.contains("older checkpoints"), "{err}");
    assert!(old.exists(), "the older checkpoint is kept");
    quarry_trainer::checkpoint::load(&old, &mut fresh.net, &mut fresh.adam).expect("the older one loads");
    let mut other = Network::new(Arch::Vgg16Flat, Device::Cpu);
    let mut adam = quarry_trainer::Adam::new(&other.vs);
    let err = quarry_trainer::checkpoint::load(&old, &mut other, &mut adam).unwrap_err().to_string();
    assert!(err.contains("small network"), "{err}");
}

#[test]
fn netvlad_descriptors_are_unit_length_and_sized_as_documented() {
    let _rng = rng_lock();
    tch::manual_seed(1);
    let net = Network::new(Arch::Small, Device::Cpu);
    let img = Tensor::randint(256, [3, 36, 48, 3], (Kind::Uint8, Device::Cpu));
    let d = tch::no_grad(|| net.forward(&img));
    assert_eq!(d.size(), vec![3, 64 * 64]);
    let norms = d.norm_scalaropt_dim(2, [1i64], false);
    assert!((norms - 1.0).abs().max().double_value(&[]) < 1e-5);
}

#[test]
fn a_diverged_network_reports_a_non_finite_loss_instead_of_aborting_in_the_svd() {
    let _rng = rng_lock();
    let mut tr = Trainer::new(TrainSetup { loss: LossKind::Volume, ..setup() }).unwrap();
    let (img, layout, dist) = batch(0);
    let x = tr.net.preprocess(&img);
    let before: Vec<f64> =
        tr.net.vs.trainable_variables().iter().map(|v| v.sum(Kind::Double).double_value(&[])).collect();
    let bad = x.fill(f64::NAN);
    let out = tr.step(&bad, layout, &dist, None, 0, 0);
    assert!(out.loss.is_nan(), "loss {}", out.loss);
    let after: Vec<f64> =
        tr.net.vs.trainable_variables().iter().map(|v| v.sum(Kind::Double).double_value(&[])).collect();
    assert_eq!(before, after, "no step is taken on a diverged batch");
    // A finite batch still trains.
    assert!(tr.step(&x, layout, &dist, None, 0, 0).loss.is_finite());
}

#[test]
fn the_volume_loss_stays_bounded_when_the_positives_are_copies_of_one_image() {
    // One true match per place (Nordland's frames): the miner repeats it in all 12 slots.
    tch::manual_seed(7);
    let opts = (Kind::Float, tch::Device::Cpu);
    let unit = |x: Tensor| &x / x.norm_scalaropt_dim(2, [-1i64], true);
    let a = unit(Tensor::randn([3, 32], opts));
    let one = unit(Tensor::randn([3, 1, 32], opts)).repeat([1, 12, 1]).set_requires_grad(true);
    let n = unit(Tensor::randn([3, 12, 32], opts));
    let dist = Tensor::zeros([3, 12], opts);
    let cfg = LossConfig { volume_form: VolumeForm::Log, ..LossConfig::default() };
    let distinct = Tensor::from_slice(&[1i64, 1, 1]);
    let with = Tuples { a: &a, p: &one, n: &n, o: None, dist_m: &dist, distinct_p: Some(&distinct) };
    let without = Tuples { distinct_p: None, ..with };
    let (bounded, unbounded) =
        (loss::loss(LossKind::Volume, &with, &cfg), loss::loss(LossKind::Volume, &without, &cfg).double_value(&[]));
    // With one distinct positive: log σ₁ of the 12 copies (√12 ‖p − a‖) − log σ₁(N − a) +
    // margin, a few units at most.
    let want = 0.5 * 12f64.ln() + {
        let dp = (&one.narrow(1, 0, 1).squeeze_dim(1) - &a).norm_scalaropt_dim(2, [-1i64], false).log();
        let (_, sv, _) = (&n - a.unsqueeze(1)).svd(true, true);
        (dp - sv.narrow(1, 0, 1).squeeze_dim(1).log() + cfg.volume_margin).mean(Kind::Float).double_value(&[])
    };
    assert!((bounded.double_value(&[]) - want).abs() < 1e-4, "{} vs {want}", bounded.double_value(&[]));
    assert!(unbounded < -50.0, "the zeros of the copies' spread count without it: {unbounded}");
    bounded.backward();
    assert!(one.grad().isfinite().all().int64_value(&[]) == 1, "finite gradients");
    // The trainer counts distinct ids per tuple: anchor, 3 positives (two the same), 2 negatives.
    let ids = [10, 4, 4, 5, 8, 9, 11, 6, 7, 8, 1, 2];
    assert_eq!(Vec::<i64>::try_from(quarry_trainer::distinct_positives(&ids, 6, 3)).unwrap(), vec![2, 3]);
}
