//! The feature-cache process: owns the run's versioned feature matrix (one f16 row per train
//! image, stamped with the step it was computed at), applies the trainer's updates, and
//! publishes it as a snapshot file in the run's private shared-memory directory, which the
//! miners map read-only and search in place (no request round trip per query).
//!
//! # Layout
//! - [`CacheConfig`], [`run`]: receive updates on `features`, apply them, and every
//!   `publish_every` write a new snapshot (temporary file, rename: a miner's open map stays
//!   valid, the next look sees the new one). Heartbeats report the version and row ages.
//! - Snapshots instead of rows written in place: a miner never reads a half-written row, and
//!   a 1M × 256 f16 matrix (512 MiB) is written in well under a second to tmpfs, far below the
//!   paper's refresh period.

pub mod cli;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use quarry_features::FeatureCache;
use quarry_geo::GeoIndex;
use quarry_ipc::{features_qos, Heartbeat, SliceReceiver};
use quarry_proto::{check_version, control, features_service, process, FeatureUpdateHeader};
use quarry_store::{Split, Store};

/// File name of the snapshot inside the run directory.
pub const SNAPSHOT: &str = "features.bin";

/// Settings of the feature cache.
#[derive(Clone, Debug)]
pub struct CacheConfig {
    /// Store directory (the train split defines the rows).
    pub store: PathBuf,
    /// Run id.
    pub run_id: String,
    /// Descriptor dimension of the rows.
    pub dim: usize,
    /// Snapshot file the miners map.
    pub snapshot: PathBuf,
    /// How often a changed matrix is published.
    pub publish_every: Duration,
}

/// Why the cache stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// The train split is unusable.
    #[error(transparent)]
    Geo(#[from] quarry_geo::GeoError),
    /// Building or saving the matrix failed.
    #[error(transparent)]
    Features(#[from] quarry_features::FeatureError),
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// A peer speaks another layout.
    #[error(transparent)]
    Version(#[from] quarry_proto::VersionMismatch),
    /// An update does not fit the cache.
    #[error("feature update of step {step}: {detail}")]
    BadUpdate {
        /// Step of the update.
        step: u64,
        /// What is wrong.
        detail: String,
    },
}

/// What the cache did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct CacheReport {
    /// Updates applied.
    pub updates: u64,
    /// Rows written (an image can be written many times).
    pub rows: u64,
    /// Rows for images outside the train split, ignored.
    pub ignored: u64,
    /// Snapshots published.
    pub snapshots: u64,
    /// Newest step seen.
    pub version: u64,
}

/// The matrix and the map from store image id to row.
pub struct Cache {
    matrix: FeatureCache,
    row_of: HashMap<u64, usize>,
}

impl Cache {
    /// An empty cache for the train split of `store`.
    pub fn for_store(store: &Store, dim: usize) -> Result<Self, CacheError> {
        let geo = GeoIndex::from_store(store, Split::Train)?;
        let row_of = (0..geo.len()).map(|i| (geo.image_id(i as u32), i)).collect();
        Ok(Self { matrix: FeatureCache::new(geo.len(), dim)?, row_of })
    }

    /// The matrix.
    pub fn matrix(&self) -> &FeatureCache {
        &self.matrix
    }

    /// Applies one update (header + little-endian f16 rows); returns (rows written, ignored).
    pub fn apply(&mut self, h: &FeatureUpdateHeader, payload: &[u8]) -> Result<(u64, u64), CacheError> {
        let bad = |detail: String| CacheError::BadUpdate { step: h.step, detail };
        let (n, d) = (h.n_rows as usize, h.dim as usize);
        if d != self.matrix.dim() {
            return Err(bad(format!("rows of dimension {d}, the cache holds {}", self.matrix.dim())));
        }
        if n > h.ids.len() || payload.len() != n * d * 2 {
            return Err(bad(format!("{} payload bytes for {n} rows of {d} f16", payload.len())));
        }
        let (mut written, mut ignored) = (0, 0);
        let mut row = vec![0f32; d];
        for (k, &id) in h.ids[..n].iter().enumerate() {
            let Some(&r) = self.row_of.get(&id) else {
                ignored += 1;
                continue;
            };
            for (x, b) in row.iter_mut().zip(payload[k * d * 2..(k + 1) * d * 2].chunks_exact(2)) {
                *x = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
            }
            self.matrix.set_row(r, &row, h.step as i64)?;
            written += 1;
        }
        Ok((written, ignored))
    }
}

/// Serves the cache until `stop` is raised.
pub fn run(cfg: &CacheConfig, stop: &AtomicBool) -> Result<CacheReport, CacheError> {
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.store) }?;
    let mut cache = Cache::for_store(&store, cfg.dim)?;
    cache.matrix.save(&cfg.snapshot)?;
    let node = quarry_ipc::node("feature-cache")?;
    let rx: SliceReceiver<FeatureUpdateHeader> =
        SliceReceiver::open_slice(&node, &features_service(&cfg.run_id), features_qos())?;
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::CACHE, 0)?;
    let mut report = CacheReport { snapshots: 1, ..CacheReport::default() };
    let (mut dirty, mut published) = (false, Instant::now());
    while !stop.load(Ordering::Relaxed) {
        let got = rx.recv_with(Duration::from_millis(100), |h, px| {
            check_version("trainer", h.layout_version)?;
            let (w, i) = cache.apply(h, px)?;
            Ok::<_, CacheError>((h.step, w, i))
        })?;
        if let Some(r) = got {
            let (step, w, i) = r?;
            report.updates += 1;
            report.rows += w;
            report.ignored += i;
            report.version = report.version.max(step);
            dirty = true;
        }
        if dirty && published.elapsed() >= cfg.publish_every {
            cache.matrix.save(&cfg.snapshot)?;
            report.snapshots += 1;
            (dirty, published) = (false, Instant::now());
        }
        beat.maybe(|c| {
            let (computed, _, mean, max) = cache.matrix.age_stats(report.version as i64);
            c.step = report.version;
            c.count = computed as u64;
            c.figures[0] = mean as f32;
            c.figures[1] = max as f32;
            c.figures[2] = report.snapshots as f32;
        });
    }
    if dirty {
        cache.matrix.save(&cfg.snapshot)?;
        report.snapshots += 1;
    }
    beat.now(control::DONE, |c| c.step = report.version);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_proto::MAX_UPDATE_ROWS;
    use quarry_store::BuildOptions;
    use quarry_world::{World, WorldConfig};

    fn update(step: u64, ids: &[u64], d: usize, value: f32) -> (FeatureUpdateHeader, Vec<u8>) {
        let mut h = FeatureUpdateHeader { n_rows: ids.len() as u32, dim: d as u32, step, ..Default::default() };
        h.ids[..ids.len()].copy_from_slice(ids);
        let bytes = (0..ids.len() * d).flat_map(|_| half::f16::from_f32(value).to_le_bytes()).collect();
        (h, bytes)
    }

    #[test]
    fn updates_land_in_their_rows_with_their_step_and_bad_ones_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let world = World::generate(WorldConfig::new(2, 300));
        world
            .write_store(
                &dir,
                BuildOptions { encode: Default::default(), metadata_only: true, source: "test".into() },
                false,
                &|_, _| {},
            )
            .unwrap();
        // SAFETY: private test store.
        let store = unsafe { Store::open(&dir) }.unwrap();
        let mut cache = Cache::for_store(&store, 4).unwrap();
        let geo = GeoIndex::from_store(&store, Split::Train).unwrap();
        let (a, b) = (geo.image_id(3), geo.image_id(10));
        let not_train = (0..store.len() as u64).find(|id| !cache.row_of.contains_key(id)).unwrap();
        let (h, px) = update(7, &[a, b, not_train], 4, 0.5);
        assert_eq!(cache.apply(&h, &px).unwrap(), (2, 1));
        assert_eq!(cache.matrix().row_f32(3), vec![0.5; 4]);
        assert_eq!(cache.matrix().versions()[10], 7);
        assert_eq!(cache.matrix().versions()[0], quarry_features::NEVER);
        let (h, px) = update(8, &[a], 3, 0.5);
        assert!(cache.apply(&h, &px).unwrap_err().to_string().contains("dimension 3"));
        let (h, px) = update(8, &[a], 4, 0.5);
        assert!(cache.apply(&h, &px[..6]).unwrap_err().to_string().contains("payload"));
        const { assert!(MAX_UPDATE_ROWS >= 50, "a step of 2 × 25 images fits one update") };
        let snap = tmp.path().join(SNAPSHOT);
        cache.matrix().save(&snap).unwrap();
        // SAFETY: private test file.
        let m = unsafe { FeatureCache::open(&snap) }.unwrap();
        assert_eq!(m.row_f32(10), vec![0.5; 4]);
    }
}
