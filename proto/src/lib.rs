//! quarry-proto
