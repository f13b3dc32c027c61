//! quarry-features
