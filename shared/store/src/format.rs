//! On-disk layout of a store: the fixed-size `#[repr(C)]` records that are used in place from the map.
//!
//! `images.bin` = [`FileHeader`] then records, each a [`RecordHeader`] followed by its payload and
//! padded to [`RECORD_ALIGN`] bytes. `index.bin` = [`FileHeader`] then `count` [`IndexEntry`]s.
//! All integers are little-endian (the only byte order quarry runs on; checked at compile time).

use bytemuck::{Pod, Zeroable};

#[cfg(not(target_endian = "little"))]
compile_error!("the quarry store format is little-endian and is used in place from memory maps");

/// Version of the binary layout of `images.bin` and `index.bin`; bumped on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;
/// Magic at the start of `images.bin`.
pub const IMAGES_MAGIC: [u8; 8] = *b"QRYIMGS\0";
/// Magic at the start of `index.bin`.
pub const INDEX_MAGIC: [u8; 8] = *b"QRYINDX\0";
/// Magic at the start of every record in `images.bin`, so a reader can tell a record from garbage.
pub const RECORD_MAGIC: u32 = u32::from_le_bytes(*b"QREC");
/// Every record starts at a multiple of this, so payloads are cache-line aligned in the map.
pub const RECORD_ALIGN: u64 = 64;

/// Header of `images.bin` and `index.bin`: 64 bytes so the first record/entry stays aligned.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct FileHeader {
    /// [`IMAGES_MAGIC`] or [`INDEX_MAGIC`].
    pub magic: [u8; 8],
    /// [`FORMAT_VERSION`] at write time.
    pub version: u32,
    /// Size of one index entry in bytes (index.bin) or [`RECORD_ALIGN`] (images.bin), so a reader
    /// built for another layout refuses the file instead of misreading it.
    pub unit_size: u32,
    /// Reserved for future use; zero.
    pub reserved: [u8; 48],
}

impl FileHeader {
    /// A header for a file of the current version.
    pub fn new(magic: [u8; 8], unit_size: u32) -> Self {
        Self { magic, version: FORMAT_VERSION, unit_size, reserved: [0; 48] }
    }
}

/// Size of [`FileHeader`] in bytes.
pub const FILE_HEADER_LEN: u64 = std::mem::size_of::<FileHeader>() as u64;

/// Header in front of every payload in `images.bin`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct RecordHeader {
    /// [`RECORD_MAGIC`].
    pub magic: u32,
    /// Payload length in bytes (the header and padding not included).
    pub len: u32,
    /// CRC32C of the payload, to detect bit rot and torn writes.
    pub crc32c: u32,
    /// [`Codec`] of the payload as its `u8` value.
    pub codec: u8,
    /// Reserved; zero.
    pub reserved: [u8; 3],
    /// Image id the record belongs to, so a misplaced offset is detected.
    pub image_id: u64,
}

/// Size of [`RecordHeader`] in bytes.
pub const RECORD_HEADER_LEN: u64 = std::mem::size_of::<RecordHeader>() as u64;

/// One image's metadata, 64 bytes, stored in `index.bin` and read in place from the map.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct IndexEntry {
    /// Easting in metres in the store's frame (see the manifest).
    pub easting: f64,
    /// Northing in metres in the store's frame.
    pub northing: f64,
    /// Heading in radians, counter-clockwise from the easting axis, in (-π, π].
    pub yaw: f64,
    /// Capture time in microseconds (Unix epoch for real data, from 0 for synthetic).
    pub timestamp_us: i64,
    /// Image id: equal to the entry's position in the index.
    pub image_id: u64,
    /// Byte offset of the record header in `images.bin` (0 when the store has no pixels).
    pub offset: u64,
    /// Payload length in bytes (0 when the store has no pixels).
    pub len: u32,
    /// Sequence (traversal) id, an index into the manifest's sequence list.
    pub sequence: u32,
    /// Decoded width in pixels.
    pub width: u16,
    /// Decoded height in pixels.
    pub height: u16,
    /// Condition id, an index into the manifest's condition list.
    pub condition: u8,
    /// [`Codec`] as its `u8` value.
    pub codec: u8,
    /// [`Split`] as its `u8` value.
    pub split: u8,
    /// Bit set of `FLAG_*` values.
    pub flags: u8,
}

/// Size of [`IndexEntry`] in bytes.
pub const INDEX_ENTRY_LEN: u64 = std::mem::size_of::<IndexEntry>() as u64;
const _: () = assert!(INDEX_ENTRY_LEN == 64);
const _: () = assert!(RECORD_HEADER_LEN == 24);
const _: () = assert!(FILE_HEADER_LEN == 64);

/// Entry flag: the image has no pixel record (metadata-only store).
pub const FLAG_NO_PIXELS: u8 = 1;

/// How a record's payload is encoded. Decoded pixels are always HWC RGB u8.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Codec {
    /// No pixels (metadata-only entry).
    None = 0,
    /// Baseline JPEG.
    Jpeg = 1,
    /// PNG (RGB8).
    Png = 2,
    /// Raw HWC RGB u8 bytes compressed with zstd.
    RawZstd = 3,
}

impl Codec {
    /// The codec for a stored byte, or `None` for an unknown value (a corrupt entry).
    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => Codec::None,
            1 => Codec::Jpeg,
            2 => Codec::Png,
            3 => Codec::RawZstd,
            _ => return None,
        })
    }

    /// Lower-case name used in the CLI and the manifest.
    pub fn name(self) -> &'static str {
        match self {
            Codec::None => "none",
            Codec::Jpeg => "jpeg",
            Codec::Png => "png",
            Codec::RawZstd => "raw-zstd",
        }
    }
}

/// The role of an image in training and evaluation (as in the paper: disjoint train/test regions).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Train region, training traversals: mined and trained on.
    Train = 0,
    /// Held out from both training and evaluation (buffer zone between regions, query traversals
    /// outside the test region).
    Val = 1,
    /// Test region, training traversals: never trained on; same-condition queries for evaluation.
    Test = 2,
    /// Test region, set-aside query traversals (one per condition).
    Query = 3,
    /// Test region, the reference traversal (overcast) that queries are matched against.
    Reference = 4,
}

impl Split {
    /// Every split, in id order.
    pub const ALL: [Split; 5] = [Split::Train, Split::Val, Split::Test, Split::Query, Split::Reference];

    /// The split for a stored byte, or `None` for an unknown value.
    pub fn from_u8(v: u8) -> Option<Self> {
        Split::ALL.get(v as usize).copied()
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::Query => "query",
            Split::Reference => "reference",
        }
    }
}

/// Rounds `x` up to the next multiple of [`RECORD_ALIGN`].
pub fn align_up(x: u64) -> u64 {
    x.div_ceil(RECORD_ALIGN) * RECORD_ALIGN
}
