//! quarry-import
