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
//! - [`FeatureUpdateHeader`]: trainer → feature cache; f16 rows follow as the slice payload.
//! - [`Control`]: start/stop/heartbeat between the launcher and its processes.
//! - [`service_name`] and the `SERVICE_*` constants.

use iceoryx2::prelude::ZeroCopySend;

/// Version of every message layout in this crate.
pub const LAYOUT_VERSION: u32 = 1;
/// Most positives a plan carries.
pub const MAX_POSITIVES: usize = 16;
/// Most negatives a plan carries.
pub const MAX_NEGATIVES: usize = 16;
/// Marks an unused id slot.
pub const NO_IMAGE: u64 = u64::MAX;

/// One mined tuple: everything a decoder needs to assemble the batch and the trainer needs for
/// the distance losses. Ids are store image ids.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::TuplePlan::v1")]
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
    /// Epoch the tuple belongs to.
    pub epoch: u64,
    /// Index of the anchor within the epoch.
    pub index: u64,
    /// Version of the feature cache the tuple was mined against.
    pub cache_version: u64,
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
    pub fn skip(epoch: u64, index: u64) -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_positives: 0,
            n_negatives: 0,
            has_other: 0,
            flags: PLAN_SKIP,
            epoch,
            index,
            cache_version: 0,
            anchor: NO_IMAGE,
            positives: [NO_IMAGE; MAX_POSITIVES],
            negatives: [NO_IMAGE; MAX_NEGATIVES],
            other_negative: NO_IMAGE,
            pos_dist_m: [0.0; MAX_POSITIVES],
        }
    }
}

/// Plan flag: no tuple for this anchor (no positive, or no room for the negatives); the plan
/// only keeps the stream complete so every consumer sees every (epoch, index).
pub const PLAN_SKIP: u8 = 1;
/// Plan flag: the last plan of its mining batch (consumers move on to the next miner).
pub const PLAN_LAST_IN_BATCH: u8 = 2;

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
#[type_name("quarry::BatchHeader::v1")]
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
    /// Cache version the tuples were mined against.
    pub cache_version: u64,
    /// [`pixel_checksum`] of the pixel payload, so a consumer can check what it received.
    pub pixel_checksum: u64,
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
            cache_version: 0,
            pixel_checksum: 0,
            ids: [NO_IMAGE; MAX_BATCH_IMAGES],
            roles: [0; MAX_BATCH_IMAGES],
            dist_m: [0.0; MAX_BATCH_IMAGES],
        }
    }
}

/// Most rows in one feature update.
pub const MAX_UPDATE_ROWS: usize = 64;

/// Header of a feature update; the slice payload holds `n_rows × dim` f16 values (row-major,
/// little-endian), row k belonging to `ids[k]`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("quarry::FeatureUpdateHeader::v1")]
pub struct FeatureUpdateHeader {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Rows in the update.
    pub n_rows: u32,
    /// Descriptor dimension.
    pub dim: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// Training step the rows were computed at.
    pub step: u64,
    /// Image ids of the rows, [`NO_IMAGE`] past `n_rows`.
    pub ids: [u64; MAX_UPDATE_ROWS],
}

impl Default for FeatureUpdateHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            n_rows: 0,
            dim: 0,
            reserved: 0,
            step: 0,
            ids: [NO_IMAGE; MAX_UPDATE_ROWS],
        }
    }
}

/// What a [`Control`] message says.
pub mod control {
    /// A process is alive (sent periodically).
    pub const HEARTBEAT: u32 = 0;
    /// Stop cleanly.
    pub const STOP: u32 = 1;
    /// A process finished its work.
    pub const DONE: u32 = 2;
}

/// Control and heartbeat message.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("quarry::Control::v1")]
pub struct Control {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// One of the [`control`] constants.
    pub kind: u32,
    /// Sender's process id.
    pub pid: u32,
    /// Sender's role index within its kind (e.g. miner 2 of 4).
    pub worker: u32,
    /// Monotonic progress counter of the sender (tuples, batches, ...).
    pub progress: u64,
    /// Sender's clock, µs since the Unix epoch.
    pub time_us: u64,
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

/// Checksum of a batch's pixels (8 bytes a step, multiply-rotate mixing): cheap next to
/// decoding, the same in every process, and sensitive to any changed or moved byte.
pub fn pixel_checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15 ^ bytes.len() as u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let v = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        h = (h ^ v).wrapping_mul(0x0000_0100_0000_01B3).rotate_left(23);
    }
    for &b in words.remainder() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

/// Service of tuple plans (miners → decoders).
pub const SERVICE_PLANS: &str = "plans";
/// Service of decoded batches (decoders → trainer).
pub const SERVICE_BATCHES: &str = "batches";
/// Service of feature updates (trainer → feature cache).
pub const SERVICE_FEATURES: &str = "features";
/// Control and heartbeat service.
pub const SERVICE_CONTROL: &str = "control";

/// The full name of `service` in run `run_id`: `quarry/<run_id>/<service>`.
pub fn service_name(run_id: &str, service: &str) -> String {
    format!("quarry/{run_id}/{service}")
}

/// Miner `k`'s plan service: `quarry/<run_id>/plans/<k>`.
pub fn plan_service(run_id: &str, miner: usize) -> String {
    service_name(run_id, &format!("{SERVICE_PLANS}/{miner}"))
}

/// Decoder `j`'s batch service: `quarry/<run_id>/batches/<j>`.
pub fn batch_service(run_id: &str, decoder: usize) -> String {
    service_name(run_id, &format!("{SERVICE_BATCHES}/{decoder}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_checked_and_headers_default_to_this_version() {
        assert!(check_version("miner 0", LAYOUT_VERSION).is_ok());
        let err = check_version("decoder 1", LAYOUT_VERSION + 1).unwrap_err().to_string();
        assert!(err.contains("decoder 1") && err.contains("layout version 2"), "{err}");
        assert_eq!(BatchHeader::default().layout_version, LAYOUT_VERSION);
        assert_eq!(FeatureUpdateHeader::default().ids[0], NO_IMAGE);
        assert_ne!(pixel_checksum(b"abcdefgh1"), pixel_checksum(b"abcdefgh2"));
        assert_ne!(pixel_checksum(&[1, 0, 0, 0, 0, 0, 0, 0, 0]), pixel_checksum(&[0, 1, 0, 0, 0, 0, 0, 0, 0]));
        assert_ne!(pixel_checksum(&[0; 16]), pixel_checksum(&[0; 17]));
        // SAFETY: type_name only returns the static string set by the derive.
        assert_eq!(unsafe { <TuplePlan as ZeroCopySend>::type_name() }, "quarry::TuplePlan::v1");
    }

    #[test]
    fn layout_is_fixed_and_names_are_namespaced() {
        // 4 + 4×1 + 4×8 + 16×8 + 16×8 + 8 + 16×4 bytes, no hidden padding.
        assert_eq!(std::mem::size_of::<TuplePlan>(), 8 + 32 + 128 + 128 + 8 + 64);
        assert_eq!(service_name("r1", SERVICE_PLANS), "quarry/r1/plans");
        assert_ne!(service_name("r1", SERVICE_PLANS), service_name("r2", SERVICE_PLANS));
    }
}
