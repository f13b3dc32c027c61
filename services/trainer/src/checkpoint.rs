//! Checkpoints: a directory `step-<N>/` per checkpoint holding `weights.safetensors` (the
//! network, torchvision naming), `adam.safetensors` (the optimizer's moments) and `state.json`
//! (step, epoch, learning rate, where the data stream resumes, seeds, settings). A checkpoint is
//! written to `step-<N>.tmp/`, fsynced and renamed into place, then `latest` (a file naming
//! it) is replaced atomically; the newest two are kept. A checkpoint that fails to load is an
//! error naming the file; nothing is deleted, so the older one stays usable.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::adam::Adam;
use crate::model::{Arch, Network};

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file operation failed.
    #[error("checkpoint {path}: {op}: {source}")]
    Io {
        /// File or directory.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// OS error.
        source: std::io::Error,
    },
    /// The checkpoint is damaged or belongs to another setup.
    #[error("checkpoint {path}: {detail}; older checkpoints in {dir} are kept: resume from one with --resume-from")]
    Bad {
        /// The file that failed.
        path: PathBuf,
        /// Its directory of checkpoints.
        dir: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// No checkpoint yet.
    #[error("no checkpoint in {0} (nothing to resume: start without --resume)")]
    None(PathBuf),
}

/// Where the training stream stands: what a resumed run needs besides the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Format of this file.
    pub format: u32,
    /// Steps done.
    pub step: u64,
    /// Epoch of the last step.
    pub epoch: u64,
    /// Mining batch of the last step and its first step: the pipeline resumes there.
    pub batch: u64,
    /// First step of that mining batch.
    pub batch_first_step: u64,
    /// Adam's step count.
    pub adam_t: i64,
    /// Learning rate of the last step.
    pub lr: f64,
    /// Seed of the initialisation and the tuple stream.
    pub seed: u64,
    /// Network.
    pub arch: Arch,
    /// Loss name.
    pub loss: String,
    /// Loss of the last step.
    pub last_loss: f64,
    /// Size `[width, height]` of the images trained on (None: not known, as in checkpoints
    /// written before it was recorded; readers then use the store's size).
    #[serde(default)]
    pub input_size: Option<[u32; 2]>,
}

const FORMAT: u32 = 1;
const LATEST: &str = "latest";

fn io(path: &Path, op: &'static str) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_path_buf();
    move |source| CheckpointError::Io { path, op, source }
}

fn fsync_dir(dir: &Path) -> Result<(), CheckpointError> {
    std::fs::File::open(dir).and_then(|f| f.sync_all()).map_err(io(dir, "fsync"))
}

fn fsync_file(p: &Path) -> Result<(), CheckpointError> {
    std::fs::File::open(p).and_then(|f| f.sync_all()).map_err(io(p, "fsync"))
}

/// Writes checkpoint `state.step` into `dir`; returns its directory.
pub fn save(dir: &Path, net: &Network, adam: &Adam, state: &TrainState) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io(dir, "create"))?;
    let name = format!("step-{:08}", state.step);
    let tmp = dir.join(format!("{name}.tmp"));
    let fin = dir.join(&name);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp, "create"))?;
    let bad = |path: &Path, e: tch::TchError| CheckpointError::Io {
        path: path.to_path_buf(),
        op: "write",
        source: std::io::Error::other(e.to_string()),
    };
    // A failed write (a full disk) leaves the previous checkpoint and `latest` as they were.
    let cleanup = |e: CheckpointError| {
        let _ = std::fs::remove_dir_all(&tmp);
        e
    };
    write_files(&tmp, net, adam, state, &bad).map_err(cleanup)?;
    let _ = std::fs::remove_dir_all(&fin);
    std::fs::rename(&tmp, &fin).map_err(io(&fin, "rename")).map_err(cleanup)?;
    let latest_tmp = dir.join("latest.tmp");
    std::fs::write(&latest_tmp, &name).map_err(io(&latest_tmp, "write"))?;
    fsync_file(&latest_tmp)?;
    std::fs::rename(&latest_tmp, dir.join(LATEST)).map_err(io(dir, "rename latest"))?;
    fsync_dir(dir)?;
    prune(dir, 2);
    Ok(fin)
}

fn write_files(
    tmp: &Path,
    net: &Network,
    adam: &Adam,
    state: &TrainState,
    bad: &dyn Fn(&Path, tch::TchError) -> CheckpointError,
) -> Result<(), CheckpointError> {
    let w = tmp.join("weights.safetensors");
    net.vs.save(&w).map_err(|e| bad(&w, e))?;
    let a = tmp.join("adam.safetensors");
    let moments = adam.named_moments();
    let refs: Vec<(&str, &tch::Tensor)> = moments.iter().map(|(k, t)| (k.as_str(), t)).collect();
    tch::Tensor::write_safetensors(&refs, &a).map_err(|e| bad(&a, e))?;
    let s = tmp.join("state.json");
    std::fs::write(&s, serde_json::to_vec_pretty(state).expect("serialisable")).map_err(io(&s, "write"))?;
    for f in [&w, &a, &s] {
        fsync_file(f)?;
    }
    fsync_dir(tmp)
}

/// Keeps the checkpoint `latest` names and the `keep - 1` most recently written others. By
/// write time, not by name: a directory may hold an older run's checkpoints of higher steps,
/// and `latest` is never removed.
fn prune(dir: &Path, keep: usize) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    let latest = std::fs::read_to_string(dir.join(LATEST)).map(|s| s.trim().to_string()).unwrap_or_default();
    let mut others: Vec<(std::time::SystemTime, String)> = rd
        .flatten()
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            let t = e.metadata().and_then(|m| m.modified()).ok()?;
            (n.starts_with("step-") && !n.ends_with(".tmp") && n != latest).then_some((t, n))
        })
        .collect();
    others.sort();
    let n = others.len();
    for (_, old) in others.into_iter().take(n.saturating_sub(keep.saturating_sub(1))) {
        let _ = std::fs::remove_dir_all(dir.join(old));
    }
}

/// The checkpoint `latest` names in `dir`.
pub fn latest(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let name = std::fs::read_to_string(dir.join(LATEST)).map_err(|_| CheckpointError::None(dir.to_path_buf()))?;
    Ok(dir.join(name.trim()))
}

/// Reads `state.json` of checkpoint `ckpt`.
pub fn read_state(ckpt: &Path) -> Result<TrainState, CheckpointError> {
    let dir = ckpt.parent().unwrap_or(ckpt).to_path_buf();
    let p = ckpt.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(io(&p, "read"))?;
    let s: TrainState = serde_json::from_str(&text).map_err(|e| CheckpointError::Bad {
        path: p.clone(),
        dir: dir.clone(),
        detail: e.to_string(),
    })?;
    if s.format != FORMAT {
        return Err(CheckpointError::Bad {
            path: p,
            dir,
            detail: format!("format {}, this quarry reads {FORMAT}", s.format),
        });
    }
    Ok(s)
}

/// Loads checkpoint `ckpt` into `net` and `adam`; returns its state.
pub fn load(ckpt: &Path, net: &mut Network, adam: &mut Adam) -> Result<TrainState, CheckpointError> {
    let dir = ckpt.parent().unwrap_or(ckpt).to_path_buf();
    let state = read_state(ckpt)?;
    let bad = |path: PathBuf, detail: String| CheckpointError::Bad { path, dir: dir.clone(), detail };
    if state.arch != net.arch {
        return Err(bad(
            ckpt.join("state.json"),
            format!("it is a {} network, this run trains {}", state.arch.name(), net.arch.name()),
        ));
    }
    let w = ckpt.join("weights.safetensors");
    net.vs.load(&w).map_err(|e| bad(w.clone(), e.to_string()))?;
    let a = ckpt.join("adam.safetensors");
    let moments = tch::Tensor::read_safetensors(&a).map_err(|e| bad(a.clone(), e.to_string()))?;
    adam.load_moments(state.adam_t, moments).map_err(|e| bad(a.clone(), e))?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pruning_keeps_latest_even_when_an_older_run_left_higher_steps() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        // An earlier run's checkpoints, written before this run's.
        for old in ["step-00000200", "step-00000400"] {
            std::fs::create_dir_all(dir.join(old)).unwrap();
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        for new in ["step-00000003", "step-00000006"] {
            std::fs::create_dir_all(dir.join(new)).unwrap();
        }
        std::fs::write(dir.join(LATEST), "step-00000006").unwrap();
        prune(dir, 2);
        assert!(dir.join("step-00000006").is_dir(), "latest is never pruned");
        assert!(dir.join("step-00000003").is_dir(), "the most recently written other one is kept");
        assert!(!dir.join("step-00000400").exists() && !dir.join("step-00000200").exists());
    }
}
