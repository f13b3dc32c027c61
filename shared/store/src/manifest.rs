//! `manifest.toml`: the store's commit point, written last, naming everything a reader must check.

use serde::{Deserialize, Serialize};

use crate::format::Codec;

/// File name of the manifest inside a store directory.
pub const MANIFEST_FILE: &str = "manifest.toml";
/// File name of the record file inside a store directory.
pub const IMAGES_FILE: &str = "images.bin";
/// File name of the index file inside a store directory.
pub const INDEX_FILE: &str = "index.bin";
/// The one pixel layout decoded images come in.
pub const PIXEL_LAYOUT: &str = "HWC RGB u8";

/// Everything about a store that is not per image.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Binary layout version of `images.bin` / `index.bin` ([`crate::format::FORMAT_VERSION`]).
    pub format_version: u32,
    /// Number of index entries (images).
    pub image_count: u64,
    /// Committed length of `images.bin` in bytes; bytes after it belong to no record.
    pub images_len: u64,
    /// Length of `index.bin` in bytes (header plus entries).
    pub index_len: u64,
    /// CRC32C of the index entries (header excluded), checked on open.
    pub index_crc32c: u32,
    /// True when the store holds positions only, no pixels (for mining work at scale).
    pub metadata_only: bool,
    /// Layout of decoded pixels; always [`PIXEL_LAYOUT`].
    pub pixel_layout: String,
    /// Codec of the records (a store uses one codec).
    pub codec: Codec,
    /// Coordinate frame of easting/northing.
    pub frame: Frame,
    /// Condition names; an entry's `condition` indexes this list.
    pub conditions: Vec<String>,
    /// Traversals; an entry's `sequence` indexes this list.
    pub sequences: Vec<SequenceInfo>,
    /// Free-form provenance: the tool and options that built the store.
    pub source: String,
    /// Mining radii that suit this dataset's scale (e.g. COLD's metre-scale rooms), used
    /// when a run does not set its own; absent: the paper's outdoor radii.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mining: Option<MiningRadii>,
}

/// A dataset's default positive and negative radii and heading limit.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MiningRadii {
    /// Positives lie within this distance of the anchor, metres.
    pub r1_m: f64,
    /// Negatives lie beyond this distance, metres.
    pub r2_m: f64,
    /// Positives differ in heading by less than this, degrees.
    pub max_yaw_deg: f64,
}

/// The frame that positions are expressed in.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Frame {
    /// `utm`, `local` (synthetic or an arbitrary metric frame).
    pub kind: String,
    /// UTM zone such as `30U`, empty for local frames.
    pub zone: String,
}

/// The tag of the sequence that is a store's validation map (`quarry eval --split val`
/// matches the other sequences' `val` images against it), as importers of layouts with their
/// own validation split set it.
pub const VAL_REFERENCE: &str = "val-reference";

/// One traversal of the route.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SequenceInfo {
    /// Name, e.g. the RobotCar date folder `2014-12-02-15-30-08`.
    pub name: String,
    /// Condition tags (e.g. `night`, `rain`).
    pub conditions: Vec<String>,
    /// Capture date (ISO 8601) or empty when unknown.
    pub date: String,
}
