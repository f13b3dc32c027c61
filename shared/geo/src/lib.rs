//! quarry-geo
