//! A checkpoint of a randomly initialised network, for tests of what reads checkpoints
//! (`quarry localize`, `quarry export`): in the trainer's own format, without a training run.

use std::path::{Path, PathBuf};

use quarry_trainer::{Adam, Arch, Network, TrainState};

/// Writes a checkpoint of `arch` initialised with `seed` (its step is the seed) into `dir`;
/// returns the checkpoint's own directory.
pub fn random(dir: &Path, arch: Arch, seed: i64) -> PathBuf {
    tch::manual_seed(seed);
    let net = Network::new(arch, tch::Device::Cpu);
    let state = TrainState {
        format: 1,
        step: seed as u64,
        epoch: 0,
        batch: 0,
        batch_first_step: 0,
        adam_t: 0,
        lr: 0.0,
        seed: seed as u64,
        arch,
        loss: "volume".into(),
        last_loss: 0.0,
        // The synthetic stores' size: what a launch on them records.
        input_size: Some([240, 180]),
    };
    quarry_trainer::checkpoint::save(dir, &net, &Adam::new(&net.vs), &state).unwrap()
}
