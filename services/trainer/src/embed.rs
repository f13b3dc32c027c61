//! Embeddings for the feature cache without training: the network in inference mode and the
//! projection to the cache's d, shared by the trainer (its `refresh_per_step` extras) and the
//! refresher processes; and the trainer's published weights, which refreshers load.

use std::path::{Path, PathBuf};

use tch::{Device, Kind, Tensor};

use quarry_ipc::SliceSender;
use quarry_proto::FeatureUpdateHeader;
use quarry_store::{RgbImage, Store};

use crate::{Arch, Network, TrainerError};

/// The random orthogonal projection from the network's descriptor size to the cache's d, on
/// `device` (the same for every process of a run: seeded by the run's seed).
pub fn projection(net_dim: usize, cache_dim: usize, seed: u64, device: Device) -> Result<Tensor, TrainerError> {
    if cache_dim == 0 || cache_dim > net_dim {
        return Err(TrainerError::Config(format!("cache dimension {cache_dim} for {net_dim}-d descriptors")));
    }
    let p = quarry_features::projection::Projection::random(net_dim, cache_dim, seed ^ 0x5EED)
        .map_err(|e| TrainerError::Config(e.to_string()))?;
    Ok(Tensor::from_slice(p.matrix()).view([net_dim as i64, cache_dim as i64]).to_device(device))
}

/// Projects descriptors to the cache's embeddings (L2-normalised, CPU f32).
pub fn project(desc: &Tensor, projection: &Tensor) -> Tensor {
    let e = desc.matmul(projection);
    (&e / e.norm_scalaropt_dim(2, [1i64], true).clamp_min(1e-12)).to_device(Device::Cpu).to_kind(Kind::Float)
}

/// Embeddings of `ids` decoded from the store at its own size (a record that fails to decode
/// gives a zero image), forwarded without gradients.
pub fn embed_store_images(
    net: &Network,
    projection: &Tensor,
    store: &Store,
    ids: &[u64],
    img: &mut RgbImage,
) -> Result<Tensor, TrainerError> {
    let first = ids.first().ok_or_else(|| TrainerError::Config("no images to embed".into()))?;
    let e = store.entry(*first).map_err(|e| TrainerError::Config(e.to_string()))?;
    if (img.width, img.height) != (e.width as u32, e.height as u32) {
        *img = RgbImage::new(e.width as u32, e.height as u32);
    }
    let mut px = Vec::with_capacity(ids.len() * img.pixels.len());
    for &id in ids {
        let same_size = store.entry(id).is_ok_and(|e| (e.width as u32, e.height as u32) == (img.width, img.height));
        match store.decode_into(id, img) {
            Ok(()) if same_size => px.extend_from_slice(&img.pixels),
            _ => px.resize(px.len() + img.pixels.len(), 0),
        }
    }
    let t = Tensor::from_slice(&px).view([ids.len() as i64, img.height as i64, img.width as i64, 3]);
    Ok(tch::no_grad(|| project(&net.forward(&t), projection)))
}

/// Publishes embeddings (n × d, CPU f32) of `ids` computed with the weights of `step` to the
/// feature cache, answering refresh `request` of paper `window` (or none of either).
pub fn publish_rows(
    tx: &SliceSender<FeatureUpdateHeader>,
    step: u64,
    ids: &[u64],
    emb: &Tensor,
    request: u64,
    window: u64,
) -> Result<(), TrainerError> {
    let d = emb.size()[1] as usize;
    let rows: Vec<f32> = Vec::<f32>::try_from(emb.flatten(0, 1)).map_err(TrainerError::Torch)?;
    quarry_ipc::publish_rows(tx, step, ids, d, &rows, request, window)?;
    Ok(())
}

/// File name of the weights of `step` in a weights directory.
fn weights_name(step: u64) -> String {
    format!("weights-{step:010}.safetensors")
}

/// Writes `net`'s weights for `step` into `dir` atomically (temporary file, rename) and
/// removes all but the previous older ones (a refresher may be reading it).
pub fn publish_weights(dir: &Path, net: &Network, step: u64) -> Result<PathBuf, TrainerError> {
    let io = |what: String| move |e: std::io::Error| TrainerError::Config(format!("{what}: {e}"));
    std::fs::create_dir_all(dir).map_err(io(format!("creating {}", dir.display())))?;
    let tmp = dir.join(format!(".publishing-{step}.safetensors"));
    net.vs.save(&tmp)?;
    let path = dir.join(weights_name(step));
    std::fs::rename(&tmp, &path).map_err(io(format!("renaming {}", path.display())))?;
    let mut all = list_weights(dir);
    all.pop();
    all.pop();
    for (_, old) in all {
        let _ = std::fs::remove_file(old);
    }
    Ok(path)
}

/// The published weights in `dir`, oldest first: (step, file).
pub fn list_weights(dir: &Path) -> Vec<(u64, PathBuf)> {
    let mut v: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let step = name.strip_prefix("weights-")?.strip_suffix(".safetensors")?.parse().ok()?;
            Some((step, e.path()))
        })
        .collect();
    v.sort();
    v
}

/// Images per forward pass of a refresher.
const EMBED_CHUNK: usize = 16;

/// The network and projection of a run, for embedding only (refreshers).
pub struct Embedder {
    /// The network (weights from [`Embedder::load_newest`]).
    pub net: Network,
    projection: Tensor,
    /// Step of the weights loaded (None: none yet).
    pub step: Option<u64>,
}

impl Embedder {
    /// A network of `arch` with the run's projection to `cache_dim` (seeded by `seed`).
    pub fn new(arch: Arch, cache_dim: usize, seed: u64, device: Device) -> Result<Self, TrainerError> {
        tch::manual_seed(seed as i64);
        let net = Network::new(arch, device);
        let projection = projection(net.dim() as usize, cache_dim, seed, device)?;
        Ok(Self { net, projection, step: None })
    }

    /// Loads the newest weights in `dir` when newer than those loaded; returns whether it did.
    pub fn load_newest(&mut self, dir: &Path) -> Result<bool, TrainerError> {
        let Some((step, path)) = list_weights(dir).pop() else { return Ok(false) };
        if self.step.is_some_and(|s| s >= step) {
            return Ok(false);
        }
        match self.net.vs.load(&path) {
            Ok(()) => {
                self.step = Some(step);
                Ok(true)
            }
            // Removed between the listing and the load (a newer one replaced it): next time.
            Err(_) if !path.exists() => Ok(false),
            Err(e) => Err(TrainerError::Config(format!("weights {}: {e}", path.display()))),
        }
    }

    /// Embeddings of `ids` from the store, a few images per forward pass with a heartbeat in
    /// between (a large network on a CPU must not look hung to the launcher).
    pub fn embed(&self, store: &Store, ids: &[u64], img: &mut RgbImage) -> Result<Tensor, TrainerError> {
        let parts = ids
            .chunks(EMBED_CHUNK)
            .map(|c| {
                quarry_ipc::keepalive();
                embed_store_images(&self.net, &self.projection, store, c, img)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Tensor::cat(&parts, 0))
    }
}
