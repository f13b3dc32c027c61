//! The feature cache miners search: an N × d matrix of f16 embeddings, each row stamped with the
//! training step it was computed at, plus exact k-nearest / k-farthest search by blocked matrix
//! products (the `gemm` crate) with partial selection, never a full sort per query.
//!
//! # Layout
//! - [`FeatureCache`]: rows, versions, norms; in memory or memory-mapped from a file that other
//!   processes open read-only ([`FeatureCache::save`], [`FeatureCache::open`]).
//! - [`search`]: blocked GEMM + per-query heaps; the filter hook lets miners reject candidates
//!   (e.g. geographic positives) during selection.
//! - [`policy`]: which rows are cached: the paper's sliding window or the whole database.
//! - [`projection`]: random orthogonal projection of high-dimensional descriptors down to d.

pub mod policy;
pub mod projection;
pub mod search;
pub mod store;

pub use search::{Neighbour, SearchOrder};
pub use store::{FeatureCache, FeatureError, NEVER};
