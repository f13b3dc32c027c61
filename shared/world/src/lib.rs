//! quarry-world
