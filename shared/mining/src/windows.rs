//! The paper's sliding cache over a run's stream of anchors ([`CachePolicy::PAPER`]): window
//! `w`, numbered across epochs, holds 1000 train images of its epoch's shuffled train order plus
//! the 250 anchors it serves, and is re-embedded once, just before those anchors are mined.
//! The feature cache (which asks refreshers for each window) and the miners (which mine each
//! anchor against its window only) compute the same windows from (store, seed).

use std::sync::{Arc, Mutex};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use quarry_features::policy::CachePolicy;
use quarry_geo::{epoch_anchors, EpochMode, GeoIndex};

/// The windows of one run.
pub struct PaperWindows<'a> {
    geo: &'a GeoIndex,
    track: Vec<[f64; 2]>,
    seed: u64,
    mode: EpochMode,
    window: usize,
    lookahead: usize,
    /// Anchors per epoch: every epoch has the same count (one per reference metre with a
    /// train image near it), only their order differs.
    per_epoch: usize,
    cache: Mutex<Vec<(u64, Arc<Vec<u32>>)>>,
}

impl<'a> PaperWindows<'a> {
    /// The windows of `policy` (a [`CachePolicy::PaperWindow`]) for the epochs of (`geo`, `track`,
    /// `seed`) with anchors chosen by `mode`.
    pub fn new(geo: &'a GeoIndex, track: &[[f64; 2]], seed: u64, mode: EpochMode, policy: CachePolicy) -> Self {
        let (window, lookahead) = match policy {
            CachePolicy::PaperWindow { window, lookahead, .. } => (window, lookahead.max(1)),
            CachePolicy::WholeDatabase => (geo.len(), usize::MAX),
        };
        let first = Arc::new(epoch_anchors(geo, track, mode, seed, 0));
        let per_epoch = first.len();
        let cache = Mutex::new(vec![(0, first)]);
        Self { geo, track: track.to_vec(), seed, mode, window, lookahead, per_epoch, cache }
    }

    /// The anchors of `epoch` (as the miners mine them).
    pub fn anchors(&self, epoch: u64) -> Arc<Vec<u32>> {
        let mut c = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, a)) = c.iter().find(|(e, _)| *e == epoch) {
            return a.clone();
        }
        let a = Arc::new(epoch_anchors(self.geo, &self.track, self.mode, self.seed, epoch));
        if c.len() >= 4 {
            c.remove(0);
        }
        c.push((epoch, a.clone()));
        a
    }

    /// Windows per epoch.
    pub fn per_epoch(&self) -> u64 {
        self.per_epoch.div_ceil(self.lookahead).max(1) as u64
    }

    /// Anchors of every epoch.
    pub fn anchors_per_epoch(&self) -> u64 {
        self.per_epoch as u64
    }

    /// Anchors each window serves.
    pub fn lookahead(&self) -> usize {
        self.lookahead
    }

    /// The window that serves anchor `index` of `epoch`.
    pub fn window_of(&self, epoch: u64, index: u64) -> u64 {
        epoch * self.per_epoch() + index / self.lookahead as u64
    }

    /// How many anchors of the run's stream come before window `w`'s first one.
    pub fn anchors_before(&self, w: u64) -> u64 {
        let (e, r) = (w / self.per_epoch(), w % self.per_epoch());
        e * self.per_epoch as u64 + r * self.lookahead as u64
    }

    /// Epoch `e`'s shuffled train order, which its windows slide along.
    pub fn order(&self, e: u64) -> Vec<u32> {
        let mut order: Vec<u32> = (0..self.geo.len() as u32).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(self.seed ^ 0x0DE2 ^ e.wrapping_mul(0xA24B_AED4_963E_E407)));
        order
    }

    /// The train rows cached in window `w` (sorted): `window` images of its epoch's shuffled
    /// train order, sliding by `window` per window, plus the anchors it serves.
    pub fn members(&self, w: u64) -> Vec<u32> {
        let (e, r) = (w / self.per_epoch(), (w % self.per_epoch()) as usize);
        let policy = CachePolicy::PaperWindow { window: self.window, lookahead: self.lookahead };
        policy.members(r, &self.order(e), &self.anchors(e))
    }
}
