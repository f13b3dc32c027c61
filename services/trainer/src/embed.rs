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

/// Embeddings of store images, and the images that could not be embedded.
pub struct Embedded {
    /// Images embedded, in order.
    pub ids: Vec<u64>,
    /// Their embeddings (ids.len() × d, CPU f32).
    pub emb: Tensor,
    /// Images whose records failed to decode (or differ in size), with why: no row, never a
    /// zero image's embedding that mining would trust.
    pub failed: Vec<(u64, String)>,
}

impl Embedded {
    /// The failed images' ids.
    pub fn failed_ids(&self) -> Vec<u64> {
        self.failed.iter().map(|f| f.0).collect()
    }
}

/// Embeddings of `ids` decoded from the store and resized to `size` (None: the store's own),
/// forwarded without gradients; a record that fails to decode is left out and listed. The size
/// is the one the network trains at: rows embedded at another scale would mislead mining.
pub fn embed_store_images(
    net: &Network,
    projection: &Tensor,
    store: &Store,
    ids: &[u64],
    size: Option<(u32, u32)>,
    img: &mut RgbImage,
) -> Result<Embedded, TrainerError> {
    let first = ids.first().ok_or_else(|| TrainerError::Config("no images to embed".into()))?;
    let e = store.entry(*first).map_err(|e| TrainerError::Config(e.to_string()))?;
    if (img.width, img.height) != (e.width as u32, e.height as u32) {
        *img = RgbImage::new(e.width as u32, e.height as u32);
    }
    let (w, h) = size.unwrap_or((img.width, img.height));
    let mut px = Vec::with_capacity(ids.len() * (w * h * 3) as usize);
    let (mut ok, mut failed) = (Vec::with_capacity(ids.len()), Vec::new());
    for &id in ids {
        let stored = store.entry(id).map(|e| (e.width as u32, e.height as u32));
        match (stored, store.decode_into(id, img)) {
            (Ok(s), Ok(())) if s == (img.width, img.height) => {
                if (w, h) == (img.width, img.height) {
                    px.extend_from_slice(&img.pixels);
                } else {
                    px.extend_from_slice(&quarry_store::codec::resize(img, w, h).pixels);
                }
                ok.push(id);
            }
            (Ok(s), Ok(())) => failed.push((id, format!("{}x{} among {}x{} images", s.0, s.1, img.width, img.height))),
            (Err(e), _) => failed.push((id, e.to_string())),
            (_, Err(e)) => failed.push((id, e.to_string())),
        }
    }
    let emb = if ok.is_empty() {
        Tensor::zeros([0, projection.size()[1]], (Kind::Float, Device::Cpu))
    } else {
        let t = Tensor::from_slice(&px).view([ok.len() as i64, h as i64, w as i64, 3]);
        tch::no_grad(|| project(&net.forward(&t), projection))
    };
    Ok(Embedded { ids: ok, emb, failed })
}

/// Publishes embeddings (n × d, CPU f32) of `ids` computed with the weights of `step` to the
/// feature cache, with the images that `failed` to embed (their rows become absent),
/// answering refresh `request` of paper `window` (or none of either).
pub fn publish_rows(
    tx: &SliceSender<FeatureUpdateHeader>,
    step: u64,
    ids: &[u64],
    emb: &Tensor,
    failed: &[u64],
    request: u64,
    window: u64,
) -> Result<(), TrainerError> {
    let d = emb.size()[1] as usize;
    let rows: Vec<f32> = if ids.is_empty() {
        Vec::new()
    } else {
        Vec::<f32>::try_from(emb.flatten(0, 1)).map_err(TrainerError::Torch)?
    };
    quarry_ipc::publish_rows(tx, step, ids, d, &rows, failed, request, window)?;
    Ok(())
}

/// Published weights kept in a weights directory.
pub const WEIGHTS_KEPT: usize = 4;

/// File name of the weights of `step` in a weights directory.
fn weights_name(step: u64) -> String {
    format!("weights-{step:010}.safetensors")
}

/// Writes `net`'s weights for `step` into `dir` atomically (temporary file, rename) and
/// removes all but the newest [`WEIGHTS_KEPT`] (a refresher may be reading an older one, or
/// be asked for one a paper window is pinned to).
pub fn publish_weights(dir: &Path, net: &Network, step: u64) -> Result<PathBuf, TrainerError> {
    let io = |what: String| move |e: std::io::Error| TrainerError::Config(format!("{what}: {e}"));
    std::fs::create_dir_all(dir).map_err(io(format!("creating {}", dir.display())))?;
    let tmp = dir.join(format!(".publishing-{step}.safetensors"));
    net.vs.save(&tmp)?;
    let path = dir.join(weights_name(step));
    std::fs::rename(&tmp, &path).map_err(io(format!("renaming {}", path.display())))?;
    let mut all = list_weights(dir);
    all.truncate(all.len().saturating_sub(WEIGHTS_KEPT));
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
    /// Size the images are resized to before embedding (None: the store's): the training size.
    pub size: Option<(u32, u32)>,
}

impl Embedder {
    /// A network of `arch` with the run's projection to `cache_dim` (seeded by `seed`).
    pub fn new(arch: Arch, cache_dim: usize, seed: u64, device: Device) -> Result<Self, TrainerError> {
        tch::manual_seed(seed as i64);
        let net = Network::new(arch, device);
        let projection = projection(net.dim() as usize, cache_dim, seed, device)?;
        Ok(Self { net, projection, step: None, size: None })
    }

    /// Loads the newest weights in `dir` when newer than those loaded; returns whether it did.
    pub fn load_newest(&mut self, dir: &Path) -> Result<bool, TrainerError> {
        let Some((step, path)) = list_weights(dir).pop() else { return Ok(false) };
        if self.step.is_some_and(|s| s >= step) {
            return Ok(false);
        }
        // Removed between the listing and the load (a newer one replaced it): next time.
        self.load(&path, step)
    }

    /// Loads the weights file `path` of `step`; false when it is not there (any more).
    fn load(&mut self, path: &Path, step: u64) -> Result<bool, TrainerError> {
        match self.net.vs.load(path) {
            Ok(()) => {
                self.step = Some(step);
                Ok(true)
            }
            Err(_) if !path.exists() => Ok(false),
            Err(e) => Err(TrainerError::Config(format!("weights {}: {e}", path.display()))),
        }
    }

    /// Loads the weights published at `step` unless they are the ones loaded; returns whether
    /// they are loaded now (false: no such file, say removed as older than the newest kept).
    pub fn load_step(&mut self, dir: &Path, step: u64) -> Result<bool, TrainerError> {
        if self.step == Some(step) {
            return Ok(true);
        }
        self.load(&dir.join(weights_name(step)), step)
    }

    /// Embeddings of `ids` from the store, a few images per forward pass with a heartbeat in
    /// between (a large network on a CPU must not look hung to the launcher).
    pub fn embed(&self, store: &Store, ids: &[u64], img: &mut RgbImage) -> Result<Embedded, TrainerError> {
        let parts = ids
            .chunks(EMBED_CHUNK)
            .map(|c| {
                quarry_ipc::keepalive();
                embed_store_images(&self.net, &self.projection, store, c, self.size, img)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let emb = Tensor::cat(&parts.iter().map(|p| &p.emb).collect::<Vec<_>>(), 0);
        let mut all = Embedded { ids: Vec::new(), emb, failed: Vec::new() };
        for p in parts {
            all.ids.extend(p.ids);
            all.failed.extend(p.failed);
        }
        Ok(all)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_store::{BuildOptions, EncodeOptions};

    /// A store of 60 images (240 x 180) in `tmp`.
    fn store_in(tmp: &tempfile::TempDir) -> PathBuf {
        let dir = tmp.path().join("s");
        let world = quarry_world::World::generate(quarry_world::WorldConfig::new(5, 60));
        let opts = BuildOptions { encode: EncodeOptions::default(), metadata_only: false, source: "embed test".into() };
        world.write_store(&dir, opts, false, &|_, _| {}).unwrap();
        dir
    }

    #[test]
    fn rows_and_descriptors_are_computed_at_the_training_size() {
        let tmp = tempfile::tempdir().unwrap();
        // SAFETY: the store is private to this test and never modified.
        let store = unsafe { Store::open(&store_in(&tmp)) }.unwrap();
        let mut e = Embedder::new(Arch::Small, 8, 1, Device::Cpu).unwrap();
        let mut img = RgbImage::new(1, 1);
        let full = e.embed(&store, &[0, 2], &mut img).unwrap();
        e.size = Some((96, 72));
        let small = e.embed(&store, &[0, 2], &mut img).unwrap();
        // By hand: decoded, resized, forwarded, projected.
        let px: Vec<u8> = [0, 2]
            .iter()
            .flat_map(|&id| quarry_store::codec::resize(&store.decode(id).unwrap(), 96, 72).pixels)
            .collect();
        let desc = tch::no_grad(|| e.net.forward(&Tensor::from_slice(&px).view([2, 72, 96, 3])));
        let want = project(&desc, &e.projection);
        let diff = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap();
        assert!(diff(&small.emb, &want) < 1e-5, "the rows are the resized images' embeddings");
        assert!(diff(&small.emb, &full.emb) > 1e-3, "and not the full-size images'");
        // Evaluation's descriptors at the same size are the same network's on the same pixels.
        let got = crate::extract::extract(&e.net, &store, &[0, 2], Some((96, 72)), 1, &|_| {}).unwrap();
        let want: Vec<f32> = Vec::try_from(desc.flatten(0, 1)).unwrap();
        assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5) && got.len() == want.len());
    }

    #[test]
    fn a_record_that_fails_to_decode_is_listed_as_failed_and_gets_no_embedding() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = store_in(&tmp);
        // Damage record 1's payload.
        // SAFETY: the store is private to this test and closed again before it is modified.
        let offset = unsafe { Store::open(&dir) }.unwrap().entries()[1].offset;
        let path = dir.join("images.bin");
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[offset as usize + 40] ^= 0xA5;
        std::fs::write(&path, bytes).unwrap();
        // SAFETY: as above; not modified from here on.
        let store = unsafe { Store::open(&dir) }.unwrap();
        assert!(store.decode_into(1, &mut RgbImage::new(1, 1)).is_err(), "the damage is seen");
        let e = Embedder::new(Arch::Small, 8, 1, Device::Cpu).unwrap();
        let got = e.embed(&store, &[0, 1, 2], &mut RgbImage::new(1, 1)).unwrap();
        assert_eq!(got.ids, vec![0, 2], "only the images that decoded have rows");
        assert_eq!(got.failed_ids(), vec![1]);
        assert_eq!(got.emb.size(), vec![2, 8]);
        let all_bad = e.embed(&store, &[1], &mut RgbImage::new(1, 1)).unwrap();
        assert_eq!((all_bad.ids.len(), all_bad.emb.size()), (0, vec![0, 8]));
    }
}
