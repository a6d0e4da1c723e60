//! The vocabulary every layer speaks: the eight phase classes and their grammar, seed
//! derivation and named random streams, the RGB-D image buffer, and atomic file writes.

pub mod fsio;
pub mod phase;
pub mod rgbd;
pub mod seed;
