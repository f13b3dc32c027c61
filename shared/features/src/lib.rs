//! The feature cache miners search: an N × d matrix of f16 embeddings, each row stamped with the
//! training step it was computed at, plus exact k-nearest / k-farthest search by blocked matrix
//! products (the `gemm` crate) with partial selection, never a full sort per query.
//!
//! # Layout
//! - [`FeatureCache`]: rows, versions, norms; in memory or memory-mapped from a snapshot file
//!   ([`FeatureCache::save`], [`FeatureCache::open`]).
//! - [`SharedCache`]: the run's cache in shared memory, written in place by the feature-cache
//!   service (a seqlock per row: no torn rows) and searched in place by miners.
//! - [`RowSource`]: what a search reads (either of the two).
//! - [`search`]: blocked GEMM + per-query heaps; the filter hook lets miners reject candidates
//!   (e.g. geographic positives) during selection.
//! - [`policy`]: which rows are cached: the paper's sliding window or the whole database.
//! - [`projection`]: random orthogonal projection of high-dimensional descriptors down to d.

pub mod policy;
pub mod projection;
pub mod search;
pub mod shared;
pub mod store;

pub use search::{Neighbour, RowSource, SearchOrder};
pub use shared::{read_snapshot, Clock, Fresh, RowRead, SharedCache};
pub use store::{FeatureCache, FeatureError, NEVER};
