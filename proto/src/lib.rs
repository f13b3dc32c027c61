//! Wire types of quarry's processes: `#[repr(C)]`, fixed-size, ids not pointers, so a message is
//! the same bytes in every process. Service names are namespaced by a run id so two runs on one
//! host never collide. Nothing else lives here.
//!
//! # Layout
//! - [`LAYOUT_VERSION`]: bumped on any change of a message layout; peers compare it.
//! - [`TuplePlan`]: one mined tuple, from a miner to the decoders.
//! - [`service_name`] and the `SERVICE_*` constants.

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
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TuplePlan {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// Positives used in `positives`.
    pub n_positives: u8,
    /// Negatives used in `negatives`.
    pub n_negatives: u8,
    /// 1 when `other_negative` is set (quadruplet losses).
    pub has_other: u8,
    /// Padding; zero.
    pub reserved: u8,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_fixed_and_names_are_namespaced() {
        // 4 + 4×1 + 4×8 + 16×8 + 16×8 + 8 + 16×4 bytes, no hidden padding.
        assert_eq!(std::mem::size_of::<TuplePlan>(), 8 + 32 + 128 + 128 + 8 + 64);
        assert_eq!(service_name("r1", SERVICE_PLANS), "quarry/r1/plans");
        assert_ne!(service_name("r1", SERVICE_PLANS), service_name("r2", SERVICE_PLANS));
    }
}
