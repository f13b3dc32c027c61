//! Wire types of quarry's processes: `#[repr(C)]`, fixed-size, ids not pointers, so a message is
//! the same bytes in every process. Service names are namespaced by a run id so two runs on one
//! host never collide. Nothing else lives here.
//!
//! Every message derives iceoryx2's `ZeroCopySend` with an explicit, versioned type name, so a
//! peer built with another layout is refused when it opens the service (iceoryx2 compares type
//! name, size and alignment), and [`check_version`] refuses it with a clear error after that.
//!
//! # Layout
//! - [`LAYOUT_VERSION`]: bumped on any change of a message layout; peers compare it.
//! - [`TuplePlan`]: one mined tuple, from a miner to the decoders.
//! - [`BatchHeader`]: the header of a decoded batch; the u8 pixels follow as the slice payload.
//! - [`FeatureUpdateHeader`]: trainer or refresher → feature cache; f16 rows follow as the
//!   slice payload.
//! - [`RefreshRequest`]: feature cache → refresher: images to re-embed.
//! - [`Control`]: start/stop/heartbeat between the launcher and its processes.
//! - [`service_name`] and the `SERVICE_*` constants.

use iceoryx2::prelude::ZeroCopySend;

/// Version of every message layout in this crate.
pub const LAYOUT_VERSION: u32 = 6;
/// Most positives a plan carries.
pub const MAX_POSITIVES: usize = 16;
/// Most negatives a plan carries.
pub const MAX_NEGATIVES: usize = 16;
/// Marks an unused id slot.
pub const NO_IMAGE: u64 = u64::MAX;
/// Marks an unset step (no cache row was used).
pub const NO_STEP: u64 = u64::MAX;

/// One mined tuple: everything a decoder needs to assemble the batch and the trainer needs for
/// the distance losses. Ids are store image ids.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::TuplePlan::v6")]
pub struct TuplePlan {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Positives used in `positives`.
    pub n_positives: u8,
    /// Negatives used in `negatives`.
    pub n_negatives: u8,
    /// 1 when `other_negative` is set (quadruplet losses).
    pub has_other: u8,
    /// Bit set of `PLAN_*` flags.
    pub flags: u8,
    /// Hard slots the tuple asked for (hard positives + hard negatives).
    pub hard_wanted: u8,
    /// Of those, slots filled with a hard example; the rest fell back to random ones (rows
    /// absent or older than the staleness bound, or too few candidates).
    pub hard_found: u8,
    /// Padding; zero.
    pub reserved: [u8; 6],
    /// Epoch the tuple belongs to.
    pub epoch: u64,
    /// Index of the anchor within the epoch.
    pub index: u64,
    /// Mining batch the tuple belongs to, numbered across epochs (steps never span two, so a
    /// restarted pipeline can resume at a batch).
    pub batch: u64,
    /// Version of the feature cache the tuple was mined against.
    pub cache_version: u64,
    /// Step of the oldest cache row its hard examples came from, [`NO_STEP`] when none was used.
    pub oldest_row_step: u64,
    /// The miner's upper bound on the step that trains this tuple (from the trainer's position
    /// when it was mined; [`NO_STEP`] when mined without a trainer clock): the staleness bound
    /// holds for `train_step_bound − oldest_row_step`, so it holds at the step that trains it.
    pub train_step_bound: u64,
    /// The paper window whose refreshed rows it was mined against ([`NO_WINDOW`]: other
    /// policies). Steps never span two windows, so a window's rows train only its own steps.
    pub window: u64,
    /// Anchor image id.
    pub anchor: u64,
    /// Positive image ids (hard ones first), [`NO_IMAGE`] past `n_positives`.
    pub positives: [u64; MAX_POSITIVES],
    /// Negative image ids (hard ones first), [`NO_IMAGE`] past `n_negatives`.
    pub negatives: [u64; MAX_NEGATIVES],
    /// The quadruplet's other negative, or [`NO_IMAGE`].
    pub other_negative: u64,
    /// Anchor–positive metric distances, metres.
    pub pos_dist_m: [f32; MAX_POSITIVES],
}

impl TuplePlan {
    /// A plan with no tuple for anchor `index` of `epoch`: flagged [`PLAN_SKIP`], every id slot empty.
    pub fn skip(epoch: u64, index: u64, batch: u64) -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_positives: 0,
            n_negatives: 0,
            has_other: 0,
            flags: PLAN_SKIP,
            hard_wanted: 0,
            hard_found: 0,
            reserved: [0; 6],
            epoch,
            index,
            batch,
            cache_version: 0,
            oldest_row_step: NO_STEP,
            train_step_bound: NO_STEP,
            window: NO_WINDOW,
            anchor: NO_IMAGE,
            positives: [NO_IMAGE; MAX_POSITIVES],
            negatives: [NO_IMAGE; MAX_NEGATIVES],
            other_negative: NO_IMAGE,
            pos_dist_m: [0.0; MAX_POSITIVES],
        }
    }
}

impl TuplePlan {
    /// Checks a plan copied out of shared memory before any field is used: the layout version,
    /// counts within their arrays, and every image id below `n_images` (the store's size).
    pub fn check(&self, n_images: u64) -> Result<(), String> {
        if self.layout_version != LAYOUT_VERSION {
            return Err(format!("layout version {} (this build speaks {LAYOUT_VERSION})", self.layout_version));
        }
        if self.flags & PLAN_SKIP != 0 {
            return Ok(());
        }
        let (np, nn) = (self.n_positives as usize, self.n_negatives as usize);
        if np == 0 || np > MAX_POSITIVES || nn == 0 || nn > MAX_NEGATIVES || self.has_other > 1 {
            return Err(format!(
                "{np} positives, {nn} negatives, other flag {} (1..={MAX_POSITIVES} each)",
                self.has_other
            ));
        }
        let ids = std::iter::once(self.anchor)
            .chain(self.positives[..np].iter().copied())
            .chain(self.negatives[..nn].iter().copied())
            .chain((self.has_other == 1).then_some(self.other_negative));
        for id in ids {
            if id >= n_images {
                return Err(format!("image id {id} outside the store's {n_images}"));
            }
        }
        if self.pos_dist_m[..np].iter().any(|d| !d.is_finite() || *d < 0.0) {
            return Err("anchor-positive distances must be finite and non-negative".into());
        }
        Ok(())
    }

    /// Images of the tuple (anchor, positives, negatives, other).
    pub fn images(&self) -> usize {
        1 + self.n_positives as usize + self.n_negatives as usize + self.has_other as usize
    }
}

/// Plan flag: no tuple for this anchor (no positive, or no room for the negatives); the plan
/// only keeps the stream complete so every consumer sees every (epoch, index).
pub const PLAN_SKIP: u8 = 1;
/// Plan flag: the last plan of its mining batch (consumers move on to the next miner).
pub const PLAN_LAST_IN_BATCH: u8 = 2;
/// Plan flag: the last plan of its paper window (consumers drop the remainder of less than a
/// step, as at a batch's end, so no step spans two windows).
pub const PLAN_LAST_IN_WINDOW: u8 = 4;
/// Anchors of one mining batch: an epoch's anchors are cut into batches of this many (the last
/// one shorter), so plan `index` runs from a multiple of it, one by one, within a batch.
pub const PLANS_PER_BATCH: u64 = 512;

/// Most images in one decoded batch (2 tuples × 25 images in the paper; room for 2 × 32).
pub const MAX_BATCH_IMAGES: usize = 64;

/// Role of an image inside its tuple (the batch's per-image labels).
pub mod role {
    /// The anchor.
    pub const ANCHOR: u8 = 0;
    /// A positive.
    pub const POSITIVE: u8 = 1;
    /// A negative.
    pub const NEGATIVE: u8 = 2;
    /// The quadruplet's other negative.
    pub const OTHER: u8 = 3;
    /// Flag: the image's record was corrupt; its pixels are zero.
    pub const MISSING: u8 = 0x80;
}

/// Header of a decoded batch. The slice payload holds `n_images` images of `height × width × 3`
/// u8 (HWC RGB), image k at byte `k × height × width × 3`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::BatchHeader::v6")]
pub struct BatchHeader {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Images in the batch.
    pub n_images: u32,
    /// Tuples in the batch.
    pub n_tuples: u32,
    /// Images per tuple.
    pub images_per_tuple: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Training step this batch is for.
    pub step: u64,
    /// Epoch of its tuples.
    pub epoch: u64,
    /// Mining batch of its tuples ([`TuplePlan::batch`]).
    pub batch: u64,
    /// First training step made from that mining batch: with `batch`, where a restarted
    /// pipeline resumes.
    pub batch_first_step: u64,
    /// Cache version the tuples were mined against.
    pub cache_version: u64,
    /// Step of the oldest cache row used in mining them, [`NO_STEP`] when none was.
    pub oldest_row_step: u64,
    /// The smallest [`TuplePlan::train_step_bound`] of its tuples ([`NO_STEP`]: none had one):
    /// the miners promised this step would be trained no later.
    pub train_step_bound: u64,
    /// [`pixel_checksum`] of the pixel payload, so a consumer can check what it received.
    pub pixel_checksum: u64,
    /// Hard slots its tuples asked for ([`TuplePlan::hard_wanted`], summed).
    pub hard_wanted: u32,
    /// Of those, slots filled with a hard example.
    pub hard_found: u32,
    /// Image ids, [`NO_IMAGE`] past `n_images`.
    pub ids: [u64; MAX_BATCH_IMAGES],
    /// Role of each image ([`role`]); [`role::MISSING`] is or-ed in when its record was corrupt
    /// and the image was zero-filled.
    pub roles: [u8; MAX_BATCH_IMAGES],
    /// Anchor–image metric distance for positives, metres (0 for others).
    pub dist_m: [f32; MAX_BATCH_IMAGES],
}

impl Default for BatchHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_images: 0,
            n_tuples: 0,
            images_per_tuple: 0,
            height: 0,
            width: 0,
            step: 0,
            epoch: 0,
            batch: 0,
            batch_first_step: 0,
            cache_version: 0,
            oldest_row_step: NO_STEP,
            train_step_bound: NO_STEP,
            pixel_checksum: 0,
            hard_wanted: 0,
            hard_found: 0,
            ids: [NO_IMAGE; MAX_BATCH_IMAGES],
            roles: [0; MAX_BATCH_IMAGES],
            dist_m: [0.0; MAX_BATCH_IMAGES],
        }
    }
}

impl BatchHeader {
    /// Checks a batch header copied out of shared memory against its payload before any field is
    /// used: the layout version, image and tuple counts within the arrays, a payload of exactly
    /// `n_images × height × width × 3` bytes (checked arithmetic), every id below `n_store`, and
    /// tuples that each start with their anchor.
    pub fn check(&self, payload_len: usize, n_store: u64) -> Result<(), String> {
        if self.layout_version != LAYOUT_VERSION {
            return Err(format!("layout version {} (this build speaks {LAYOUT_VERSION})", self.layout_version));
        }
        let (n, per) = (self.n_images as usize, self.images_per_tuple as usize);
        if n == 0 || n > MAX_BATCH_IMAGES || per == 0 || per > n || !n.is_multiple_of(per) {
            return Err(format!("{n} images in tuples of {per} (1..={MAX_BATCH_IMAGES} images, whole tuples)"));
        }
        if self.n_tuples as usize != n / per {
            return Err(format!("{} tuples for {n} images of {per}", self.n_tuples));
        }
        let want = (self.height as usize)
            .checked_mul(self.width as usize)
            .and_then(|x| x.checked_mul(3))
            .and_then(|x| x.checked_mul(n))
            .filter(|&x| x > 0);
        if want != Some(payload_len) {
            return Err(format!("payload of {payload_len} bytes for {n} images of {}x{}", self.width, self.height));
        }
        if let Some(id) = self.ids[..n].iter().find(|&&id| id >= n_store) {
            return Err(format!("image id {id} outside the store's {n_store}"));
        }
        if (0..n / per).any(|t| self.roles[t * per] & !role::MISSING != role::ANCHOR) {
            return Err("every tuple must start with its anchor".into());
        }
        if self.dist_m[..n].iter().any(|d| !d.is_finite()) {
            return Err("non-finite distances".into());
        }
        Ok(())
    }
}

/// Most rows in one feature update.
pub const MAX_UPDATE_ROWS: usize = 64;

/// Largest descriptor dimension a feature update carries (the cache holds projected,
/// compact embeddings; the paper's 32,768-d NetVLAD is projected down first).
pub const MAX_FEATURE_DIM: usize = 4096;

/// Header of a feature update; the slice payload holds `n_rows × dim` f16 values (row-major,
/// little-endian), row k belonging to `ids[k]`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::FeatureUpdateHeader::v6")]
pub struct FeatureUpdateHeader {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Rows in the update.
    pub n_rows: u32,
    /// Descriptor dimension.
    pub dim: u32,
    /// Images of the update that could not be embedded (their records fail to decode), listed
    /// in `ids` after the rows: their rows are absent, never a zero image's embedding.
    pub n_failed: u32,
    /// Training step the rows were computed at.
    pub step: u64,
    /// The [`RefreshRequest::request`] these rows answer, [`NO_REQUEST`] for the trainer's own.
    pub request: u64,
    /// The paper window the rows refresh ([`RefreshRequest::window`]), [`NO_WINDOW`] otherwise.
    pub window: u64,
    /// Image ids of the rows, then of the failed images, [`NO_IMAGE`] past `n_rows + n_failed`.
    pub ids: [u64; MAX_UPDATE_ROWS],
}

/// Marks an update that answers no refresh request (the trainer's embeddings).
pub const NO_REQUEST: u64 = u64::MAX;
/// Marks a request or update that belongs to no paper window.
pub const NO_WINDOW: u64 = u64::MAX;

/// Feature cache → refresher k: embed these train images with the newest weights and send
/// the rows back as a feature update naming this request.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::RefreshRequest::v6")]
pub struct RefreshRequest {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Ids used in `ids`.
    pub n_ids: u32,
    /// Request number, unique within the cache's life.
    pub request: u64,
    /// The paper window these rows belong to, [`NO_WINDOW`] for the whole-database policy.
    pub window: u64,
    /// Embed with the weights the trainer published at this step, so a window's rows come
    /// from one network whichever refresher embeds them ([`NO_STEP`]: the newest).
    pub weights_step: u64,
    /// Store image ids, [`NO_IMAGE`] past `n_ids`.
    pub ids: [u64; MAX_UPDATE_ROWS],
}

impl Default for RefreshRequest {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_ids: 0,
            request: 0,
            window: NO_WINDOW,
            weights_step: NO_STEP,
            ids: [NO_IMAGE; MAX_UPDATE_ROWS],
        }
    }
}

impl Default for FeatureUpdateHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_rows: 0,
            dim: 0,
            n_failed: 0,
            step: 0,
            request: NO_REQUEST,
            window: NO_WINDOW,
            ids: [NO_IMAGE; MAX_UPDATE_ROWS],
        }
    }
}

/// What a [`Control`] message says.
pub mod control {
    /// A process is alive and reports its progress (sent about every 200 ms).
    pub const HEARTBEAT: u32 = 0;
    /// A process finished its work.
    pub const DONE: u32 = 2;
    /// A trainer received a later step than the one it waits for (`step`): that batch was lost
    /// in transit, so the launcher restarts the data plane at the trainer's position.
    pub const RESYNC: u32 = 3;
}

/// Which kind of process sent a [`Control`] message.
pub mod process {
    /// A miner.
    pub const MINER: u32 = 0;
    /// A decoder.
    pub const DECODER: u32 = 1;
    /// The feature cache.
    pub const CACHE: u32 = 2;
    /// The trainer (null or real).
    pub const TRAINER: u32 = 3;
    /// A refresher.
    pub const REFRESHER: u32 = 4;
}

/// Steps over which a trainer reports the age of the rows it trained on and the hard slots
/// that fell back to random examples.
pub const TRAINED_AGE_WINDOW: usize = 200;

/// Number of role-specific figures a [`Control`] message carries.
pub const CONTROL_FIGURES: usize = 8;

/// Heartbeat from a process to the launcher: progress counters for the progress line and the
/// metrics file, and the trainer's position, from which the launcher restarts the data plane.
///
/// Field meaning by sender (`figures` indices in brackets):
/// - miner: `step` = mining batches published, `count` = tuples; [0] skipped anchors,
///   [1] anchors with no room for their negatives, [2] its lead when it last mined: the bound on
///   the trained step of its newest plans minus the trainer's step (−1: no trainer clock).
/// - decoder: `step` = last step it published + 1, `count` = images, `batch` = the mining
///   batch it is reading plans of, `batch_first_step` = plans of that batch it has; `window`
///   = the paper window whose plans come next once it has every plan of the one before, and
///   `window_step` = the step that window's first tuples make; [0] corrupt records, [1]
///   tuples replaced, [2] plans refused.
/// - cache: `step` = cache version (newest row's step), `count` = rows present, `batch` = rows
///   of the matrix, `batch_first_step` = updates refused (malformed, or stamped ahead of the
///   trainer's clock); [0] mean row age (on the trainer's clock), [1] max row age, [2] snapshots written, [3] p50 and [4] p99 row age
///   (steps), [5] rows within the staleness bound, [6] rows/s refreshed by the refreshers,
///   [7] paper windows refreshed.
/// - refresher: `step` = step of the weights it embeds with, `count` = rows embedded;
///   [0] rows/s.
/// - trainer: `step` = steps done, `count` = images; `batch`/`batch_first_step` of its last
///   step; `window_step` = the step of the newest weights it published ([`NO_STEP`]: none); [0] input stall fraction, [1] loss, [2] learning rate, [3] the largest age, over
///   the last [`TRAINED_AGE_WINDOW`] steps' oldest hard rows at the step that trained them (steps, −1:
///   none), [4] steps/s since its first batch, [5] share of the hard slots of those steps'
///   tuples that fell back to random examples, [6] and [7] the median and 99th percentile of
///   those ages.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("quarry::Control::v6")]
pub struct Control {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// One of the [`control`] constants.
    pub kind: u32,
    /// One of the [`process`] constants.
    pub process: u32,
    /// Sender's index within its kind (e.g. miner 2 of 4).
    pub worker: u32,
    /// Sender's process id.
    pub pid: u32,
    /// Keeps the u64 fields aligned without hidden padding.
    pub reserved: u32,
    /// Sender's clock, µs since the Unix epoch.
    pub time_us: u64,
    /// Main progress counter (see above).
    pub step: u64,
    /// Secondary counter (tuples, images, rows).
    pub count: u64,
    /// Trainer: mining batch of its last step.
    pub batch: u64,
    /// Trainer: first step of that mining batch.
    pub batch_first_step: u64,
    /// Decoder: the paper window it reached ([`NO_WINDOW`]: none).
    pub window: u64,
    /// Decoder: the first step of `window`; trainer: the step of its newest published weights
    /// ([`NO_STEP`]: none).
    pub window_step: u64,
    /// Role-specific figures (see above).
    pub figures: [f32; CONTROL_FIGURES],
}

impl Control {
    /// A heartbeat of this process, stamped now.
    pub fn heartbeat(process: u32, worker: usize) -> Self {
        let time_us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0);
        Self {
            layout_version: LAYOUT_VERSION,
            kind: control::HEARTBEAT,
            process,
            worker: worker as u32,
            pid: std::process::id(),
            time_us,
            window: NO_WINDOW,
            window_step: NO_STEP,
            ..Self::default()
        }
    }
}

/// A peer speaks another message layout.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("peer `{peer}` speaks message layout version {found}, this process speaks {LAYOUT_VERSION}: run one quarry build for every process of a run")]
pub struct VersionMismatch {
    /// Who sent the message.
    pub peer: String,
    /// Its layout version.
    pub found: u32,
}

/// Refuses a message whose layout version differs from this build's.
pub fn check_version(peer: &str, found: u32) -> Result<(), VersionMismatch> {
    if found == LAYOUT_VERSION {
        Ok(())
    } else {
        Err(VersionMismatch { peer: peer.to_string(), found })
    }
}

/// Checksum of a batch's pixels: CRC32C (hardware-accelerated, tens of GB/s, so checking a
/// 6.5 MB batch costs well under a millisecond) in the low 32 bits and the length in the high
/// 32: the same in every process, and sensitive to any changed or moved byte.
pub fn pixel_checksum(bytes: &[u8]) -> u64 {
    ((bytes.len() as u64 & 0xFFFF_FFFF) << 32) | crc32c::crc32c(bytes) as u64
}

/// Service of tuple plans (miners → decoders).
pub const SERVICE_PLANS: &str = "plans";
/// Service of decoded batches (decoders → trainer).
pub const SERVICE_BATCHES: &str = "batches";
/// Service of feature updates (trainer → feature cache).
pub const SERVICE_FEATURES: &str = "features";
/// Control and heartbeat service.
pub const SERVICE_CONTROL: &str = "control";
/// Service of refresh requests (feature cache → refreshers).
pub const SERVICE_REFRESH: &str = "refresh";

/// The full name of `service` in run `run_id`: `quarry/<run_id>/<service>`.
pub fn service_name(run_id: &str, service: &str) -> String {
    format!("quarry/{run_id}/{service}")
}

/// Miner `k`'s plan service: `quarry/<run_id>/plans/<k>`.
pub fn plan_service(run_id: &str, miner: usize) -> String {
    service_name(run_id, &format!("{SERVICE_PLANS}/{miner}"))
}

/// The batch service from decoder `j` to trainer rank `r`: `quarry/<run_id>/batches/<j>/<r>`.
pub fn batch_service(run_id: &str, decoder: usize, rank: usize) -> String {
    service_name(run_id, &format!("{SERVICE_BATCHES}/{decoder}/{rank}"))
}

/// The service of feature updates (trainer → feature cache) of run `run_id`.
pub fn features_service(run_id: &str) -> String {
    service_name(run_id, SERVICE_FEATURES)
}

/// Refresher `k`'s request service: `quarry/<run_id>/refresh/<k>`.
pub fn refresh_service(run_id: &str, refresher: usize) -> String {
    service_name(run_id, &format!("{SERVICE_REFRESH}/{refresher}"))
}

/// The heartbeat service (every process → launcher) of run `run_id`.
pub fn control_service(run_id: &str) -> String {
    service_name(run_id, SERVICE_CONTROL)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_checked_and_headers_default_to_this_version() {
        assert!(check_version("miner 0", LAYOUT_VERSION).is_ok());
        let err = check_version("decoder 1", LAYOUT_VERSION + 1).unwrap_err().to_string();
        assert!(err.contains("decoder 1") && err.contains(&format!("layout version {}", LAYOUT_VERSION + 1)), "{err}");
        assert_eq!(BatchHeader::default().layout_version, LAYOUT_VERSION);
        assert_eq!(FeatureUpdateHeader::default().ids[0], NO_IMAGE);
        assert_ne!(pixel_checksum(b"abcdefgh1"), pixel_checksum(b"abcdefgh2"));
        assert_ne!(pixel_checksum(&[1, 0, 0, 0, 0, 0, 0, 0, 0]), pixel_checksum(&[0, 1, 0, 0, 0, 0, 0, 0, 0]));
        assert_ne!(pixel_checksum(&[0; 16]), pixel_checksum(&[0; 17]));
        // Moved bytes: two 32-byte blocks swapped, two words of one block swapped.
        let a: Vec<u8> = (0..64u8).collect();
        let mut b = a.clone();
        b.rotate_left(32);
        assert_ne!(pixel_checksum(&a), pixel_checksum(&b));
        let mut c = a.clone();
        c[..16].rotate_left(8);
        assert_ne!(pixel_checksum(&a), pixel_checksum(&c));
        // SAFETY: type_name only returns the static string set by the derive.
        assert_eq!(unsafe { <TuplePlan as ZeroCopySend>::type_name() }, "quarry::TuplePlan::v6");
    }

    #[test]
    fn layout_is_fixed_and_names_are_namespaced() {
        // 4 + 4×1 + 2 + 6 + 8×8 + 16×8 + 16×8 + 8 + 16×4 bytes, no hidden padding.
        assert_eq!(std::mem::size_of::<TuplePlan>(), 16 + 64 + 128 + 128 + 8 + 64);
        assert_eq!(service_name("r1", SERVICE_PLANS), "quarry/r1/plans");
        assert_ne!(service_name("r1", SERVICE_PLANS), service_name("r2", SERVICE_PLANS));
    }
}
