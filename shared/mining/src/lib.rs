//! quarry-mining
